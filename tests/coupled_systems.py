"""Small algebraic coupled systems and coupler settings shared by the coupler
tests (test_scheme.py, test_log.py, test_acceleration.py, test_newton.py, and
the MPI scripts they launch).

Every system is linear and affine per participant, so its fixed point is the
solution of one assembled linear system, computed here with a dense direct
solve.  Systems are built non-dimensionally (``ẑ = M̂ ẑ + b̂``) and then
mapped to physical units with per-field scales ``z_f = D_f ẑ_f`` (e.g.
1e3 Pa against 1e-6 m/s), so the coupling sees badly mixed magnitudes while
the conditioning of the problem stays under control.

The couplers' constructors have no defaults for what the config schema
declares; :func:`convergence` and :func:`schema_acceleration` fill what a
test does not set from the schema itself (``partitioned/config.py``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from mpi4py import MPI

from couplers import (IQNILS, IQNIMVJ, Aitken, Convergence, CouplingScheme, Participant,
                      make_acceleration)
from partitioned.config import ACCELERATION_SCHEMA, SCHEMA

SELF = MPI.COMM_SELF
REPO = Path(__file__).resolve().parents[1]

#: Convergence keyword -> [solver] key of the config schema
CONVERGENCE_KEYS = {"relative": "relative_tolerance", "min_iterations": "min_iterations",
                    "max_iterations": "max_iterations", "on_max_iterations": "on_max_iterations",
                    "divergence_factor": "divergence_factor",
                    "divergence_window": "divergence_window"}


def convergence(relative, absolute=0.0, **settings):
    """A :class:`Convergence` with ``relative``/``absolute`` (per field: the
    schema's floors are per kind of field, which these systems do not have)
    and the schema's ``[solver]`` defaults for every setting not given."""
    solver = SCHEMA["solver"]
    args = {k: solver[key].default for k, key in CONVERGENCE_KEYS.items() if k != "relative"}
    return Convergence(**{**args, **settings, "relative": relative, "absolute": absolute})


def schema_acceleration(kind, **settings):
    """The acceleration ``kind`` with the schema's defaults for what is not given."""
    defaults = {k: key.default for k, key in ACCELERATION_SCHEMA[kind].items()}
    return make_acceleration({"type": kind, **defaults, **settings})


# --------------------------------------------------------------------------- systems
class LinearSystem:
    """Participants ``z_w = Σ_r A_wr z_r + b_w(t)`` for each written field w.

    ``spec``: list of (name, reads, writes).  ``blocks``: non-dimensional
    ``Â[(w, r)]``; ``bhat``/``chat``: non-dimensional RHS, ``b̂ + sin(t) ĉ``.
    ``scales``: physical scale ``D_f`` of every field.
    """

    def __init__(self, spec, sizes, scales, blocks, bhat, chat=None):
        self.spec, self.sizes, self.scales = spec, sizes, scales
        self.blocks, self.bhat = blocks, bhat
        self.chat = chat or {f: np.zeros_like(v) for f, v in bhat.items()}
        self.t = 0.0
        self.fields = [f for _, _, ws in spec for f in ws]

    def rhs(self, w, t):
        return self.scales[w] * (self.bhat[w] + np.sin(t) * self.chat[w])

    def apply_blocks(self, z, w, reads, data):
        """z += the (scaled) blocks of output w applied to the read fields."""
        for r in reads:
            if (w, r) in self.blocks:
                z += (self.scales[w] / self.scales[r]) * (self.blocks[(w, r)] @ data[r])
        return z

    def solve_fn(self, reads, writes):
        def solve(data):
            return {w: self.apply_blocks(self.rhs(w, self.t).copy(), w, reads, data)
                    for w in writes}
        return solve

    def participants(self, overrides=None):
        overrides = overrides or {}

        def begin(step, time):
            self.t = time
        return [Participant(name, reads, writes, overrides.get(name, self.solve_fn(reads, writes)),
                            on_step_begin=begin if i == 0 else None)
                for i, (name, reads, writes) in enumerate(self.spec)]

    def mhat(self):
        off = np.cumsum([0] + [self.sizes[f] for f in self.fields])
        idx = {f: slice(off[i], off[i + 1]) for i, f in enumerate(self.fields)}
        M = np.zeros((off[-1], off[-1]))
        for (w, r), B in self.blocks.items():
            M[idx[w], idx[r]] = B
        return M, idx

    def exact(self, t=0.0):
        M, idx = self.mhat()
        b = np.concatenate([self.bhat[f] + np.sin(t) * self.chat[f] for f in self.fields])
        z = np.linalg.solve(np.eye(len(b)) - M, b)
        return {f: self.scales[f] * z[idx[f]] for f in self.fields}

    def initial(self):
        return {f: np.zeros(self.sizes[f]) for f in self.fields}


SPEC3 = [("fluid", ["p", "ud"], ["vf", "t"]), ("porous", ["vf"], ["p"]), ("dura", ["t"], ["ud"])]
SIZES3 = {"vf": 40, "t": 25, "p": 30, "ud": 20}
SCALES3 = {"vf": 1e-6, "t": 1e2, "p": 1e3, "ud": 1e-5}   # m/s, Pa, Pa, m/s
# a 0D participant (valve: one outflow rate 'q', owned by rank 0 only under MPI)
SPEC4 = [("fluid", ["p", "ud", "q"], ["vf", "t"]), ("porous", ["vf"], ["p"]),
         ("dura", ["t"], ["ud"]), ("valve", ["vf"], ["q"])]
SIZES4 = dict(SIZES3, q=1)
SCALES4 = dict(SCALES3, q=1e-8)                          # m^3/s
SPEC2 = [("fluid", ["p"], ["vf"]), ("porous", ["vf"], ["p"])]
SIZES2 = {"vf": 40, "p": 30}
SCALES2 = {"vf": 1e-6, "p": 1e3}


def random_system(spec, sizes, scales, strength=0.5, seed=0, time_varying=False):
    """Random blocks for every (written, read) pair, scaled so that the
    assembled non-dimensional operator has spectral norm ``strength``; then
    Jacobi and Gauss–Seidel both contract (rate <= strength)."""
    rng = np.random.default_rng(seed)
    blocks = {}
    for _, reads, writes in spec:
        for w in writes:
            for r in reads:
                blocks[(w, r)] = rng.standard_normal((sizes[w], sizes[r]))
    fields = [f for _, _, ws in spec for f in ws]
    bhat = {f: rng.standard_normal(sizes[f]) for f in fields}
    chat = {f: rng.standard_normal(sizes[f]) for f in fields} if time_varying else None
    sys_ = LinearSystem(spec, sizes, scales, blocks, bhat, chat)
    M, _ = sys_.mhat()
    s = strength / np.linalg.norm(M, 2)
    for k in blocks:
        blocks[k] *= s
    return sys_


def added_mass_system(n=30, lam=(0.3, 3.0), seed=1, scales=SCALES2):
    """Two participants whose serial (Gauss–Seidel) operator is
    ``G = -U diag(λ) U^T`` with λ in ``lam``: spectral radius max(λ) > 1, so
    plain fixed-point iteration diverges (like the added-mass instability),
    while relaxation with ω < 2/(1+max λ) converges."""
    rng = np.random.default_rng(seed)
    Q1, _ = np.linalg.qr(rng.standard_normal((n, n)))
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    S = -U @ np.diag(np.linspace(lam[0], lam[1], n)) @ U.T
    blocks = {("vf", "p"): Q1, ("p", "vf"): S @ Q1.T}
    bhat = {"vf": rng.standard_normal(n), "p": rng.standard_normal(n)}
    return LinearSystem(SPEC2, {"vf": n, "p": n}, scales, blocks, bhat)


def rel_err(values, exact):
    return {f: np.linalg.norm(values[f] - exact[f]) / np.linalg.norm(exact[f]) for f in exact}


def scheme_for(system, kind, acc, conv=None, log=None, **kw):
    conv = conv or convergence(1e-10, max_iterations=200)
    return CouplingScheme(system.participants(kw.pop("overrides", None)), kind=kind,
                          acceleration=acc, convergence=conv, comm=SELF, log=log,
                          initial=system.initial(), **kw)


# settings of these tests (the constructors take every setting explicitly)
QN = dict(omega=0.5, reuse=0, max_columns=50, filter="QR3", filter_threshold=1e-2,
          scaling="residual")


def iqn(**kw):
    return IQNILS(**{**QN, **kw})


def imvj(restart="none", chunk_size=4, **kw):
    return IQNIMVJ(**{**QN, **kw}, restart=restart, chunk_size=chunk_size)


def aitken(omega, max_omega, scaling="residual"):
    return Aitken(omega=omega, max_omega=max_omega, scaling=scaling)
