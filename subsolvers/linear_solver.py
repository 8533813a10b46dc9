"""One factorisation, many back-substitutions, every failure caught.

MUMPS through PETSc can fail silently (docs/platform.md: INFOG(1) < 0 and a
solution full of inf/nan with no exception), so every factorisation and every
solve is checked here and turned into a :class:`LinearSolverError` that names
the subsolver.
"""
from __future__ import annotations

import numpy as np
from petsc4py import PETSc

DEFAULT_OPTIONS = {"ksp_type": "preonly", "pc_type": "lu",
                   "pc_factor_mat_solver_type": "mumps"}


class LinearSolverError(RuntimeError):
    """A factorisation or solve failed (message names the solver)."""


class DirectSolver:
    """A PETSc KSP that factorises ``A`` once and then only back-substitutes.

    Parameters
    ----------
    A : PETSc.Mat, assembled.
    name : used as options prefix (``<name>_``) and in error messages.
    options : extra PETSc options (merged over :data:`DEFAULT_OPTIONS`),
        e.g. ``{"mat_mumps_icntl_14": 80}``; set through the options database
        because MUMPS ICNTLs set on the factor before ``setUp`` are lost.
    """

    def __init__(self, A, name: str, options: dict | None = None):
        self.name = name
        self.A = A
        prefix = f"{name}_"
        opts = PETSc.Options()
        self._option_keys = []
        for key, value in {**DEFAULT_OPTIONS, **(options or {})}.items():
            opts[prefix + key] = value
            self._option_keys.append(prefix + key)
        self.ksp = PETSc.KSP().create(A.getComm())
        self.ksp.setOptionsPrefix(prefix)
        self.ksp.setOperators(A)
        self.ksp.setFromOptions()
        self.ksp.getPC().setReusePreconditioner(True)
        self.uses_mumps = (self.ksp.getPC().getType() == "lu"
                           and self.ksp.getPC().getFactorSolverType() == "mumps")
        # a solve is one back-substitution with the factor (see solve)
        self._direct = (self.ksp.getType() == "preonly"
                        and self.ksp.getPC().getType() in ("lu", "cholesky"))
        self.factorize()

    def factorize(self):
        """(Re)factorise the current operator; raises on any MUMPS error."""
        try:
            self.ksp.setUp()
        except PETSc.Error as exc:
            raise LinearSolverError(f"{self.name}: factorisation failed ({exc})") from exc
        self._check_mumps("factorisation")

    def _check_mumps(self, what: str):
        if not self.uses_mumps:
            return
        info = self.ksp.getPC().getFactorMatrix().getMumpsInfog(1)
        if info < 0:
            raise LinearSolverError(f"{self.name}: MUMPS {what} failed with INFOG(1) = {info}"
                                    " (e.g. -9/-8: workspace, raise mat_mumps_icntl_14;"
                                    " -10: singular matrix)")

    def solve(self, b, x):
        """Solve A x = b into x; raises if the result is unusable.

        With a direct factorisation the factor's MatSolve is called itself:
        the same back-substitution (bit for bit) as KSPSolve with ``preonly``,
        without the KSP's per-call option queries and checks (about 1.5 ms a
        call on the default cns fluid, 6 calls per partitioned step;
        docs/step_cost.md)."""
        if self._direct:
            try:
                self.ksp.getPC().getFactorMatrix().solve(b, x)
            except PETSc.Error as exc:
                raise LinearSolverError(f"{self.name}: solve failed ({exc})") from exc
        else:
            self.ksp.solve(b, x)
            reason = self.ksp.getConvergedReason()
            if reason < 0:
                raise LinearSolverError(f"{self.name}: solve failed, KSP converged reason {reason}")
        self._check_mumps("solve")
        norm = x.norm()
        if norm != norm or norm == float("inf"):
            raise LinearSolverError(f"{self.name}: solve returned inf/nan")
        return x

    def solve_block(self, B, X):
        """Solve A X = B for a block of right-hand sides in one call (MUMPS
        multi-RHS: far cheaper per column than separate solves).

        B, X: dense PETSc Mats (``createDense``) with A's row layout; X is
        overwritten. Raises if the solver is not a factorisation or the
        result is unusable."""
        if self.ksp.getPC().getType() not in ("lu", "cholesky"):
            raise LinearSolverError(f"{self.name}: a block solve needs a direct factorisation "
                                    f"(pc_type lu/cholesky), not {self.ksp.getPC().getType()!r}")
        try:
            self.ksp.getPC().getFactorMatrix().matSolve(B, X)
        except PETSc.Error as exc:
            raise LinearSolverError(f"{self.name}: block solve failed ({exc})") from exc
        self._check_mumps("block solve")
        bad = int(not np.all(np.isfinite(X.getDenseArray())))
        if X.getComm().tompi4py().allreduce(bad):   # collective, like solve
            raise LinearSolverError(f"{self.name}: block solve returned inf/nan")
        return X

    def destroy(self):
        self.ksp.destroy()
        opts = PETSc.Options()
        for key in self._option_keys:
            opts.delValue(key)
