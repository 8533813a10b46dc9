"""What every subsolver shares: the block protocol and the step machinery.

The coupled system of one backward-Euler step is, per subsolver ``i``,

    A_i x_i + sum_k B_ik y_k = b_i(t, state_i)                         (1)

where ``y_k`` are the interface data it *receives* (inputs), each living in
an auxiliary space on the subsolver's own mesh, and every datum it *sends*
(outputs) is affine in its solution,

    z_j = O_ij x_i + o_ij(state_i, t).                                  (2)

The monolithic reference couples (1) and (2) through exact 0/1 transfer maps
between the auxiliary spaces of different submeshes; the partitioned coupler
solves (1) with ``y`` from the other subsolvers' (2). Nothing is discretised
twice: both use ``A_i``, ``B_ik``, ``O_ij``, ``o_ij`` and ``b_i`` from here.

Scalar (0D) data, e.g. the absorption-valve flow rate, have ``space=None``;
``B`` is then a PETSc Vec (a column) and ``O`` a Vec (a row).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import ufl
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc

from partitioned import compat
from subsolvers.linear_solver import DirectSolver


class MissingTagError(ValueError):
    """A mesh lacks a tag a subsolver needs (message names the tag)."""


@dataclass
class CouplingInput:
    """Interface data received: contributes ``B @ y`` to the left side of (1).

    ``space``: auxiliary dolfinx space on this mesh holding ``y`` (None: 0D);
    ``dofs``: owned local dofs of ``space`` on the interface (``y`` is only
    read there); ``units``: physical units of ``y``.
    """
    name: str
    space: object
    dofs: np.ndarray
    B: object
    units: str


@dataclass
class CouplingOutput:
    """Interface data sent: ``z = O @ x + offset()`` (offset may be None)."""
    name: str
    space: object
    dofs: np.ndarray
    O: object
    units: str
    offset: Callable[[], object] | None = None


@dataclass
class SubmeshData:
    """A subsolver's own mesh with its tags (what ``partitioned.geometry``
    hands over; tests may build one directly)."""
    mesh: object
    cell_tags: object
    facet_tags: object
    extra: dict = field(default_factory=dict)


# ------------------------------------------------------------------ helpers
def tag_present(tags, value: int) -> bool:
    """Whether any process holds an entity with this tag value."""
    local = int(np.any(tags.values == value)) if tags is not None else 0
    comm = compat.meshtags_comm(tags) if tags is not None else MPI.COMM_WORLD
    return comm.allreduce(local, op=MPI.MAX) > 0


def require_tags(subsolver: str, tags, names, kind: str):
    """Raise :class:`MissingTagError` naming the first absent tag."""
    from partitioned import tags as T
    table = T.CELL if kind == "cell" else T.FACET
    for name in names:
        if not tag_present(tags, table[name]):
            raise MissingTagError(f"{subsolver}: the mesh has no {kind} tag {name!r} "
                                  f"(value {table[name]}), which this scene needs")


def assemble_matrix(a, bcs=()):
    A = dolfinx.fem.petsc.assemble_matrix(dolfinx.fem.form(a), bcs=list(bcs))
    A.assemble()
    return A


def assemble_vector(L):
    b = dolfinx.fem.petsc.assemble_vector(dolfinx.fem.form(L))
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    return b


def zero_rows(M, rows, diag: float = 0.0):
    """Zero the given local rows of a Mat (e.g. Dirichlet rows of a B block)."""
    start = M.getOwnershipRange()[0]
    M.zeroRows(np.asarray(rows, dtype=np.int32) + start, diag=diag)
    return M


class Subsolver:
    """Base of the fluid, poroelastic and dura subsolvers.

    A subclass builds, once per ``dt``: ``self.W`` (its space),
    ``self.A`` (assembled, Dirichlet rows set), ``self.inputs``,
    ``self.outputs``, and implements :meth:`rhs` from precomputed operators.
    This base factorises ``A`` once and turns each :meth:`solve` into a
    right-hand side update plus one back-substitution.
    """

    name = "subsolver"

    def __init__(self, petsc_options: dict | None = None):
        self.petsc_options = petsc_options or {}
        self.inputs: dict[str, CouplingInput] = {}
        self.outputs: dict[str, CouplingOutput] = {}
        self._solver = None

    # to be provided by subclasses ------------------------------------------
    def rhs(self, t: float):
        """b_i of (1) at time t from the stored previous-step state."""
        raise NotImplementedError

    def advance(self):
        """Accept the current solution as the previous-step state."""
        raise NotImplementedError

    # shared machinery --------------------------------------------------------
    def factorize(self):
        if self._solver is None:
            self._solver = DirectSolver(self.A, self.name, self.petsc_options)
        return self._solver

    def solve(self, t: float, inputs: dict | None = None):
        """Solve (1) for x at time t given input data (PETSc Vecs in the
        inputs' spaces, or floats for 0D inputs); returns the outputs (2)."""
        solver = self.factorize()
        b = self.rhs(t).copy()
        for name, y in (inputs or {}).items():
            inp = self.inputs[name]
            if inp.space is None:
                b.axpy(-float(y), inp.B)
            else:
                By = inp.B * y
                b.axpy(-1.0, By)
                By.destroy()
        x = compat.petsc_vec(self.solution)
        solver.solve(b, x)
        self.solution.x.scatter_forward()
        b.destroy()
        return self.output_values()

    def fields(self) -> list:
        """The solution's fields as separate functions, for output (VTK keeps
        P2 exactly); names come from the solution's sub-elements."""
        W = self.solution.function_space
        n = W.num_sub_spaces
        if n == 0 or W.dofmap.index_map_bs > 1:  # scalar or plain vector space
            return [self.solution]
        names = getattr(self, "field_names", [f"{self.name}_{i}" for i in range(n)])
        out = []
        for i, name in enumerate(names):
            f = self.solution.sub(i).collapse()
            f.name = name
            out.append(f)
        return out

    def output_values(self) -> dict:
        out = {}
        x = compat.petsc_vec(self.solution)
        for name, o in self.outputs.items():
            if o.space is None:
                z = o.O.dot(x) + (float(o.offset()) if o.offset else 0.0)
            else:
                z = o.O * x
                if o.offset is not None:
                    z.axpy(1.0, o.offset())
            out[name] = z
        return out
