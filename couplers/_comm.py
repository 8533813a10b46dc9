"""Reductions over an mpi4py communicator (``None``: serial, no communication).

All norms and dot products in :mod:`couplers` go through :class:`Reducer`, so
that each rank only ever holds its *owned* entries of the interface data and
every rank sees the same reduced numbers.
"""
from __future__ import annotations

import numpy as np

from mpi4py import MPI as _MPI


def default_comm():
    """``MPI.COMM_WORLD``: every rank of the run takes part in the coupling."""
    return _MPI.COMM_WORLD


class Reducer:
    """Sum reductions over ``comm`` (``None`` or a size-1 communicator: no-op)."""

    def __init__(self, comm=None):
        self.comm = comm
        self.size = 1 if comm is None else comm.Get_size()
        self.rank = 0 if comm is None else comm.Get_rank()

    def _allreduce(self, local, dtype, op) -> np.ndarray:
        local = np.ascontiguousarray(local, dtype=dtype)
        if self.size == 1 or local.size == 0:
            return local.copy()
        out = np.empty_like(local)
        self.comm.Allreduce(local, out, op=op)
        return out

    def sum(self, local) -> np.ndarray:
        """Element-wise global sum of a float array (same shape on every rank)."""
        return self._allreduce(local, np.float64, _MPI.SUM)

    def max_int(self, local) -> np.ndarray:
        """Element-wise global maximum of an int array (used for flags)."""
        return self._allreduce(local, np.int64, _MPI.MAX)

    def norm(self, a) -> float:
        return float(np.sqrt(self.sum(np.array([np.dot(a, a)]))[0]))
