"""The interface vector: named data fields packed into one local array, and
its rows over the ranks."""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from ._comm import Reducer


class FieldLayout:
    """Ordered named fields, each a block of this rank's owned entries.

    ``pack`` concatenates the fields (flattened) in order into one vector,
    ``unpack`` splits such a vector back into a dict of arrays with the
    original shapes.  ``field_norms`` gives the global 2-norm of every field
    with a single reduction.
    """

    def __init__(self, fields: Sequence[str], shapes: Mapping[str, tuple]):
        self.fields = list(fields)
        self.shapes = {f: tuple(shapes[f]) for f in self.fields}
        self.sizes = {f: int(np.prod(self.shapes[f], dtype=np.int64)) for f in self.fields}
        self.slices = {}
        offset = 0
        for f in self.fields:
            self.slices[f] = slice(offset, offset + self.sizes[f])
            offset += self.sizes[f]
        self.size = offset  # local length of the packed vector

    def pack(self, data: Mapping[str, np.ndarray]) -> np.ndarray:
        out = np.empty(self.size, dtype=np.float64)
        for f in self.fields:
            a = np.asarray(data[f], dtype=np.float64)
            if a.size != self.sizes[f]:
                raise ValueError(
                    f"field {f!r}: got {a.size} local entries, expected {self.sizes[f]}")
            out[self.slices[f]] = a.ravel()
        return out

    def unpack(self, vec: np.ndarray) -> dict:
        return {f: vec[self.slices[f]].reshape(self.shapes[f]).copy() for f in self.fields}

    def field_sq(self, vec: np.ndarray) -> np.ndarray:
        """Local sums of squares per field (in field order)."""
        return np.array([np.dot(vec[self.slices[f]], vec[self.slices[f]])
                         for f in self.fields], dtype=np.float64)

    def field_norms(self, vec: np.ndarray, reducer: Reducer) -> dict:
        sq = reducer.sum(self.field_sq(vec))
        return {f: float(np.sqrt(s)) for f, s in zip(self.fields, sq)}

    def field_norms_many(self, vecs: Sequence[np.ndarray], reducer: Reducer) -> list:
        """Norms per field of several vectors with one reduction."""
        sq = reducer.sum(np.concatenate([self.field_sq(v) for v in vecs]))
        n = len(self.fields)
        return [{f: float(np.sqrt(sq[i * n + j])) for j, f in enumerate(self.fields)}
                for i in range(len(vecs))]

    def expand(self, per_field: Mapping[str, float]) -> np.ndarray:
        """A vector holding ``per_field[f]`` on every entry of field ``f``."""
        out = np.empty(self.size, dtype=np.float64)
        for f in self.fields:
            out[self.slices[f]] = per_field[f]
        return out


class RowDistribution:
    """The packed interface vector's rows over the ranks: rank k owns the k-th
    slice of the global vector (concatenation in rank order)."""

    def __init__(self, reducer: Reducer, n_local: int):
        self.reducer = reducer
        self.comm = reducer.comm if reducer.size > 1 else None
        self.counts = [n_local] if self.comm is None else self.comm.allgather(n_local)
        self.rank = 0 if self.comm is None else self.comm.rank
        self.start = int(sum(self.counts[:self.rank]))
        self.total = int(sum(self.counts))

    def allgather(self, a):
        """Local rows -> global rows on every rank (zero-padded blocks summed
        in one reduction)."""
        full = np.zeros((self.total,) + a.shape[1:])
        full[self.start:self.start + a.shape[0]] = a
        return self.reducer.sum(full)

    def gather(self, a):
        """Local rows -> global rows on rank 0 (None elsewhere)."""
        if self.comm is None:
            return a
        parts = self.comm.gather(a, root=0)
        return np.concatenate(parts, axis=0) if self.rank == 0 else None

    def scatter(self, a):
        """Global rows on rank 0 -> this rank's rows."""
        if self.comm is None:
            return a
        if self.rank == 0:
            bounds = np.cumsum([0] + self.counts)
            a = [a[b0:b1] for b0, b1 in zip(bounds[:-1], bounds[1:])]
        return self.comm.scatter(a, root=0)

    def bcast(self, obj):
        return obj if self.comm is None else self.comm.bcast(obj, root=0)
