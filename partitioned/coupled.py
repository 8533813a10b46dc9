"""One coupled step, solved monolithically or partitioned, from the same blocks.

Every subsolver ``i`` provides (``subsolvers/base.py``) its matrix ``A_i``,
its input blocks ``B_ik``, its output maps ``z = O_ij x_i + o_ij`` and its
right-hand side ``b_i(t)``. A :class:`Link` joins one output to one input
through an exact 0/1 :class:`~partitioned.interface.Transfer` ``T``. Then

* the **monolithic** system has diagonal blocks ``A_i`` and off-diagonal
  blocks ``B_ik T O_kj`` with right-hand side ``b_i - B_ik T o_kj``;
* the **partitioned** coupler iterates ``x_i = A_i^{-1}(b_i - B_ik y_k)``
  with ``y_k = T (O x + o)`` of the sender.

A converged partitioned step is therefore the monolithic solution of the
very same discrete system. The absorption valve (0D) is treated identically:
an active-set choice (open: ``Q = beta (p_mean - p_th)``, closed: ``Q = 0``)
in the monolithic solve, a participant ``Q = max(beta (p_mean - p_th), 0)``
in the coupling iteration.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from couplers import Participant
from partitioned import compat
from partitioned import parameters as P
from partitioned.interface import Transfer
from subsolvers.linear_solver import DirectSolver

SIGMA_NAMES = ("sigma_ventricles", "sigma_cranial", "sigma_brain_stem", "sigma_spinal",
               "sigma_truncation")

#: (field, sender, sender's output, receiver, receiver's input, interface
#: facets on the sender's mesh, on the receiver's mesh; None = every node)
LINKS = (
    ("porous_pressure", "poroelastic", "porous_pressure", "fluid", "porous_pressure", SIGMA_NAMES, SIGMA_NAMES),
    ("porous_velocity", "poroelastic", "porous_velocity", "fluid", "porous_velocity", SIGMA_NAMES, SIGMA_NAMES),
    ("fluid_velocity", "fluid", "fluid_velocity", "poroelastic", "fluid_velocity", SIGMA_NAMES, SIGMA_NAMES),
    ("dura_velocity", "dura", "dura_velocity", "fluid", "dura_velocity", None, ("dura",)),
    ("dura_reaction", "fluid", "dura_reaction", "dura", "fluid_reaction", ("dura",), None),
)
#: Robin transmission per interface: (field, the fluid's output fed back to
#: it, its Robin input, interface facets). The data are the fluid's own trace
#: of the previous iterate (on Sigma exactly the velocity the tissue takes,
#: on Gamma^d the reaction the dura takes), so the coupler iterates and
#: accelerates them with the rest of the interface vector.
ROBIN_LINKS = {
    "sigma": ("robin_sigma_velocity", "fluid_velocity", "robin_sigma_velocity", SIGMA_NAMES),
    "dura": ("robin_dura_reaction", "dura_reaction", "robin_dura_reaction", ("dura",)),
}
TRANSMISSIONS = ("dirichlet-neumann", "robin")
#: field kinds, for the absolute convergence floors of the config
FIELD_KIND = {"porous_pressure": "pressure", "porous_velocity": "velocity",
              "fluid_velocity": "velocity", "dura_velocity": "velocity",
              "dura_reaction": "force", "absorption_pressure": "pressure",
              "absorption_rate": "flow_rate", "robin_sigma_velocity": "velocity",
              "robin_dura_reaction": "force"}


@dataclass
class Link:
    """One datum from a sender's output to a receiver's input. ``robin``:
    Robin data of the partitioned fluid (its terms cancel in the monolithic
    system, which leaves such links out)."""
    field: str
    sender: str
    output: str
    receiver: str
    input: str
    transfer: Transfer
    robin: bool = False


@dataclass
class MonolithicStep:
    iterations: int


class AbsorptionValve:
    """The one-way absorption valve Q = max(beta (p_mean - p_th), 0) [m^3/s].

    ``p_mean`` is the fluid's ``absorption_pressure`` output and the
    threshold ``p_th`` the opening pressure on the same (absolute) scale
    [Pa]; ``beta`` [m^3/(s Pa)] the absorption coefficient. With
    ``threshold=None`` the seed's rule applies: p_th is the maximum of
    p_mean over the last physiological cycle, ``[measure_until - period,
    measure_until]`` [s]; the valve stays shut until then.
    """

    def __init__(self, beta: float, threshold: float | None, measure_until: float = 0.0,
                 period: float = 1.0):
        self.beta = beta
        self.threshold = math.inf if threshold is None else threshold
        self.measuring = threshold is None
        self.measure_until = measure_until
        self.period = period
        self._max = -math.inf
        self.open = False

    def rate(self, p_mean: float) -> float:
        return max(self.beta * (p_mean - self.threshold), 0.0)

    def observe(self, t: float, p_mean: float):
        """Record an accepted step's mean pressure (for the measured threshold)."""
        if not self.measuring:
            return
        eps = 1e-9 * max(self.period, 1.0)
        if t > self.measure_until - self.period - eps:
            self._max = max(self._max, p_mean)
        if t >= self.measure_until - eps:
            self.threshold, self.measuring = self._max, False


class CoupledProblem:
    """The subsolvers of a scene and the links between them."""

    def __init__(self, subsolvers: dict, valve: AbsorptionValve | None = None):
        self.subsolvers = dict(subsolvers)
        self.valve = valve
        self.time = 0.0  # end of the last accepted step [s]
        self.links = []
        for field, snd, out, rcv, inp, f_snd, f_rcv in LINKS:
            if snd in self.subsolvers and rcv in self.subsolvers:
                s, r = self.subsolvers[snd], self.subsolvers[rcv]
                o, i = s.outputs[out], r.inputs[inp]
                T = Transfer(o.space, s.submesh.facet_tags, f_snd,
                             i.space, r.submesh.facet_tags, f_rcv, what=field)
                self.links.append(Link(field, snd, out, rcv, inp, T))
        self.transmission = {"sigma": None, "dura": None}  # Robin weight [Pa s/m] or None (DN)
        self._robin_rows = {}   # (alpha_sigma, alpha_dura) -> FluidRobinRows
        self._fluid_rows = None

    @property
    def monolithic_links(self) -> list:
        """The links of the monolithic system: every link but Robin data."""
        return [l for l in self.links if not l.robin]

    def set_transmission(self, sigma: float | None = None, dura: float | None = None):
        """Robin transmission with weight ``sigma`` on Sigma / ``dura`` on
        Gamma^d [Pa s/m] for partitioned solvers built from now on; None:
        Dirichlet-Neumann there. An interface the scene lacks is left alone."""
        fluid = self.subsolvers.get("fluid")
        present = {"sigma": fluid is not None and "poroelastic" in self.subsolvers,
                   "dura": fluid is not None and "dura" in self.subsolvers}
        alpha = {"sigma": sigma if present["sigma"] else None,
                 "dura": dura if present["dura"] else None}
        self.links = self.monolithic_links
        for where, (field, out, inp, facets) in ROBIN_LINKS.items():
            if alpha[where] is not None:
                V = fluid.outputs[out].space
                T = Transfer(V, fluid.submesh.facet_tags, facets, V, fluid.submesh.facet_tags,
                             facets, what=field)
                self.links.append(Link(field, "fluid", out, "fluid", inp, T, robin=True))
        self.transmission = alpha
        key = (alpha["sigma"], alpha["dura"])
        if key == (None, None):
            self._fluid_rows = None
        else:
            if key not in self._robin_rows:
                self._robin_rows[key] = fluid.robin_rows(*key)
            self._fluid_rows = self._robin_rows[key]

    def participant_subsolver(self, name: str):
        """What a partitioned participant solves: the subsolver, or for the
        fluid under Robin transmission its Robin rows."""
        if name == "fluid" and self._fluid_rows is not None:
            return self._fluid_rows
        return self.subsolvers[name]

    @property
    def comm(self):
        return next(iter(self.subsolvers.values())).W.mesh.comm

    def advance(self, t: float):
        """Accept the step that ended at time t [s]."""
        self.time = t
        for s in self.subsolvers.values():
            s.advance()
        if self.valve is not None:
            p = self._absorption_pressure()
            self.valve.observe(self.time, p)
            self.valve.open = self.valve.rate(p) > 0

    def quantities(self, t: float) -> dict:
        """Every subsolver's quantities of interest, as ``subsolver.name``."""
        q = {}
        for name, sub in self.subsolvers.items():
            q.update({f"{name}.{k}": v for k, v in sub.quantities().items()})
        fluid = self.subsolvers.get("fluid")
        if fluid is not None and fluid.terms.get("injection"):
            q["fluid.injection_rate_ml_per_s"] = 1e6 * P.injection_rate(fluid.params, t)
        if self.valve is not None:
            q["valve.absorption_rate_ml_per_s"] = 1e6 * self.valve.rate(self._absorption_pressure())
        return q

    def _absorption_pressure(self) -> float:
        return float(self.subsolvers["fluid"].output_values()["absorption_pressure"])


# ------------------------------------------------------------- monolithic
class MonolithicSolver:
    """The global block system of a step from the subsolvers' own blocks,
    factorised once per dt (and once more for the other valve state)."""

    def __init__(self, problem: CoupledProblem, petsc_options: dict | None = None):
        self.problem = problem
        self.names = list(problem.subsolvers)
        self.petsc_options = petsc_options or {}
        subs = problem.subsolvers
        blocks = {(i, i): subs[i].A for i in self.names}
        for link in problem.monolithic_links:
            B = subs[link.receiver].inputs[link.input].B
            O = subs[link.sender].outputs[link.output].O
            C = B.matMult(link.transfer.M).matMult(O)
            key = (link.receiver, link.sender)
            blocks[key] = blocks[key] + C if key in blocks else C
        self._blocks = blocks
        self._solvers = {}  # valve state -> DirectSolver
        self.time_factorize = 0.0
        sizes = [subs[n].A.getLocalSize()[0] for n in self.names]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)])

    def _operator(self, valve_open: bool):
        rows = []
        for i in self.names:
            row = []
            for j in self.names:
                M = self._blocks.get((i, j))
                if i == j == "fluid" and valve_open:
                    M = M + self._valve_block()
                row.append(M)
            rows.append(row)
        if len(rows) == 1:
            return rows[0][0]
        # (destroying the nest after convert crashes petsc4py 3.18: leave it to GC)
        return PETSc.Mat().createNest(rows, comm=self.problem.comm).convert("aij")

    def _valve_block(self):
        """beta * (column B_Q) (row O_p): the open valve's rank-one coupling."""
        f = self.problem.subsolvers["fluid"]
        col = f.inputs["absorption_rate"].B
        row = f.outputs["absorption_pressure"].O
        beta = self.problem.valve.beta
        comm = self.problem.comm
        r0, r1 = col.getOwnershipRange()
        ci = np.flatnonzero(col.getArray(readonly=True)) + r0
        cv = col.getArray(readonly=True)[ci - r0]
        ri = np.flatnonzero(row.getArray(readonly=True)) + row.getOwnershipRange()[0]
        rv = row.getArray(readonly=True)[ri - row.getOwnershipRange()[0]]
        ri_all = np.concatenate(comm.allgather(ri)).astype(PETSc.IntType)
        rv_all = np.concatenate(comm.allgather(rv))
        n = col.getLocalSize()
        M = PETSc.Mat().createAIJ(((n, None), (n, None)), nnz=(len(ri_all), len(ri_all)), comm=comm)
        for i, v in zip(ci, cv):
            M.setValues([i], ri_all, beta * v * rv_all)
        M.assemble()
        return M

    def _solver(self, valve_open: bool):
        if valve_open not in self._solvers:
            t0 = _time.perf_counter()
            A = self._operator(valve_open)
            self._solvers[valve_open] = DirectSolver(A, "monolithic", self.petsc_options)
            self.time_factorize += _time.perf_counter() - t0
        return self._solvers[valve_open]

    def _rhs(self, t: float, valve_open: bool):
        subs = self.problem.subsolvers
        parts = {n: subs[n].rhs(t).copy() for n in self.names}
        for link in self.problem.monolithic_links:
            off = subs[link.sender].outputs[link.output].offset
            if off is None:
                continue
            B = subs[link.receiver].inputs[link.input].B
            y = link.transfer.apply(off())
            By = B.createVecLeft()
            B.mult(y, By)
            parts[link.receiver].axpy(-1.0, By)
        if valve_open:
            f = subs["fluid"]
            o = f.outputs["absorption_pressure"]
            shift = (float(o.offset()) if o.offset else 0.0) - self.problem.valve.threshold
            parts["fluid"].axpy(-self.problem.valve.beta * shift, f.inputs["absorption_rate"].B)
        b = self._solver(valve_open).A.createVecLeft()
        for k, n in enumerate(self.names):
            b.array[self._offsets[k]:self._offsets[k + 1]] = parts[n].array_r
            parts[n].destroy()
        return b

    def step(self, step: int, t: float) -> "MonolithicStep":
        """Solve the step at time t; leaves each subsolver's solution set.
        ``iterations`` counts the valve's active-set passes (1 without valve)."""
        valve = self.problem.valve
        state = valve.open if valve is not None else False
        for attempt in range(3):
            solver = self._solver(state)
            b = self._rhs(t, state)
            x = b.duplicate()
            solver.solve(b, x)
            self._scatter(x)
            b.destroy()
            x.destroy()
            PETSc.garbage_cleanup(solver.A.getComm())  # see Subsolver.solve
            if valve is None:
                return MonolithicStep(1)
            rate = valve.beta * (self.problem._absorption_pressure() - valve.threshold)
            if (rate > 0) == state or rate == 0:
                valve.open = state
                return MonolithicStep(attempt + 1)
            state = not state
        raise RuntimeError(f"absorption valve active set did not settle at t = {t} s")

    def _scatter(self, x):
        for k, n in enumerate(self.names):
            sol = self.problem.subsolvers[n].solution
            compat.petsc_vec(sol).array[:] = x.array_r[self._offsets[k]:self._offsets[k + 1]]
            sol.x.scatter_forward()


# ------------------------------------------------------------ partitioned
class PartitionedSolver:
    """The subsolvers as coupling participants of a Dirichlet-Neumann scheme."""

    def __init__(self, problem: CoupledProblem, scheme_factory):
        self.problem = problem
        self.time = 0.0
        participants = []
        for name in problem.subsolvers:
            reads = [l for l in problem.links if l.receiver == name]
            writes = [l for l in problem.links if l.sender == name]
            read_fields = [l.field for l in reads]
            write_fields = [l.field for l in writes]
            if problem.valve is not None and name == "fluid":
                read_fields.append("absorption_rate")
                write_fields.append("absorption_pressure")
            participants.append(Participant(name, read_fields, write_fields,
                                            self._solve_function(name, reads, writes),
                                            homogeneous=self._homogeneous_function(name, reads, writes)))
        if problem.valve is not None:
            participants.append(Participant("absorption_valve", ["absorption_pressure"],
                                            ["absorption_rate"], self._valve_solve,
                                            homogeneous=self._valve_homogeneous,
                                            linearization_key=self._valve_open_at))
        self.participants = participants
        self.scheme = scheme_factory(participants, self.initial_values())

    def _root(self):
        return self.problem.comm.rank == 0

    def _zero_field(self, field):
        if field in ("absorption_rate", "absorption_pressure"):
            return np.zeros(1 if self._root() else 0)
        link = next(l for l in self.problem.links if l.field == field)
        return np.zeros(len(link.transfer.rows))

    def initial_values(self) -> dict:
        """Zero deviations: the seed's rest state."""
        fields = [l.field for l in self.problem.links]
        if self.problem.valve is not None:
            fields += ["absorption_rate", "absorption_pressure"]
        return {f: self._zero_field(f) for f in fields}

    def _solve_function(self, name, reads, writes):
        sub = self.problem.participant_subsolver(name)
        comm = self.problem.comm

        def solve(data):
            inputs = {}
            for link in reads:
                y = sub.inputs[link.input].B.createVecRight()
                y.array[link.transfer.rows] = data[link.field]
                inputs[link.input] = y
            if "absorption_rate" in data:
                inputs["absorption_rate"] = comm.bcast(
                    float(data["absorption_rate"][0]) if self._root() else None, root=0)
            outputs = sub.solve(self.time, inputs)
            result = {}
            for link in writes:
                z = link.transfer.apply(outputs[link.output])
                result[link.field] = z.array_r[link.transfer.rows].copy()
            if "absorption_pressure" in sub.outputs and self.problem.valve is not None:
                p = float(outputs["absorption_pressure"])
                result["absorption_pressure"] = np.array([p] if self._root() else [])
            return result
        return solve

    def _homogeneous_function(self, name, reads, writes):
        """The subsolver's linear part on a block of m directions: A X = -sum B Y
        (no sources, no previous-step terms: b and every output offset left
        out), all m right-hand sides in one MUMPS multi-RHS call; outputs O X
        through the same transfers as :meth:`_solve_function`."""
        sub = self.problem.participant_subsolver(name)   # the Robin rows under Robin
        comm = self.problem.comm

        def dense(rows, m):
            M = PETSc.Mat().createDense(((rows, None), (None, m)), comm=comm)
            M.setUp()
            return M

        def stride(M, which):   # this rank's owned rows (0) or columns (1) of M
            r0, r1 = M.getOwnershipRange() if which == 0 else M.getOwnershipRangeColumn()
            return PETSc.IS().createStride(r1 - r0, first=r0, step=1, comm=comm)

        def interface_is(M, which, rows):
            r0 = (M.getOwnershipRange() if which == 0 else M.getOwnershipRangeColumn())[0]
            return PETSc.IS().createGeneral(np.asarray(rows, dtype=PETSc.IntType) + r0, comm=comm)

        # the blocks restricted to the interface entries the fields carry (built
        # once): B_k's columns at the received entries, T O's rows at the sent ones,
        # so no product ever touches a full-size auxiliary vector
        B_sub = {l.field: sub.inputs[l.input].B.createSubMatrix(
            stride(sub.inputs[l.input].B, 0),
            interface_is(sub.inputs[l.input].B, 1, l.transfer.rows)) for l in reads}
        C_sub = {}
        for l in writes:
            C = l.transfer.M.matMult(sub.outputs[l.output].O)
            C_sub[l.field] = C.createSubMatrix(interface_is(C, 0, l.transfer.rows), stride(C, 1))
            C.destroy()

        def homogeneous(data, at):
            m = next(iter(data.values())).shape[1]
            n = sub.A.getLocalSize()[0]
            R = None
            for link in reads:
                Yd = data[link.field]
                if comm.allreduce(int(np.any(Yd != 0.0)), op=MPI.MAX) == 0:
                    continue  # a zero block of directions: nothing to solve for
                Y = dense(Yd.shape[0], m)
                Y.getDenseArray()[:] = Yd
                Y.assemble()
                BY = B_sub[link.field].matMult(Y)
                Y.destroy()
                if R is None:
                    R = BY
                    R.scale(-1.0)
                else:
                    R.axpy(-1.0, BY)
                    BY.destroy()
            if R is None:
                R = dense(n, m)
                R.getDenseArray()[:] = 0.0
                R.assemble()
            if "absorption_rate" in data:
                q = comm.bcast(data["absorption_rate"][0].copy() if self._root() else None, root=0)
                b = sub.inputs["absorption_rate"].B.getArray(readonly=True)
                R.getDenseArray()[:] -= np.outer(b, q)
                R.assemble()
            X = dense(n, m)
            sub.factorize().solve_block(R, X)
            result = {}
            for link in writes:
                CX = C_sub[link.field].matMult(X)
                result[link.field] = CX.getDenseArray().copy()
                CX.destroy()
            if "absorption_pressure" in sub.outputs and self.problem.valve is not None:
                o = sub.outputs["absorption_pressure"].O.getArray(readonly=True)
                p = comm.allreduce(o @ X.getDenseArray(), op=MPI.SUM)
                result["absorption_pressure"] = p[None, :] if self._root() else np.zeros((0, m))
            for o in (R, X):
                o.destroy()
            PETSc.garbage_cleanup(comm)  # see Subsolver.solve
            return result
        return homogeneous

    def _valve_open_at(self, at):
        """Whether the valve is open at the iterate ``at`` (same on every rank)."""
        p = float(at["absorption_pressure"][0]) if self._root() else None
        return bool(self.problem.comm.bcast(
            self.problem.valve.rate(p) > 0 if self._root() else None, root=0))

    def _valve_homogeneous(self, data, at):
        """dQ = beta dp where the valve is open at ``at``, 0 where shut."""
        slope = self.problem.valve.beta if self._valve_open_at(at) else 0.0
        return {"absorption_rate": slope * data["absorption_pressure"]}

    def _valve_solve(self, data):
        p = data["absorption_pressure"]
        rate = [self.problem.valve.rate(float(p[0]))] if self._root() else []
        return {"absorption_rate": np.array(rate)}

    def step(self, step: int, t: float):
        self.time = t
        return self.scheme.advance(step, t)
