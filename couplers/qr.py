"""Economic QR factorisation of a distributed tall matrix, updated by columns.

``V = Q R`` with ``Q`` (local rows × m) having orthonormal columns over all
ranks and ``R`` (m × m, upper triangular) replicated on every rank.  The
columns are kept in the quasi-Newton order of preCICE's ``QRFactorization``:
column 0 is the *newest* secant pair, column m-1 the oldest.  So ``R_ii``
measures how much of column i is not already explained by the newer columns
0..i-1 — the quantity the QR2/QR3 filters test — and dropping the oldest
column is a plain truncation.

* :meth:`insert_front` orthogonalises a new column against Q by classical
  Gram–Schmidt, with a second pass when the first one cancelled much of the
  column (CGS2, "twice is enough"; each pass is one reduction of m numbers,
  so the result does not depend on how the rows are split over ranks, up to
  round-off in the reductions, and every rank takes the same branch), puts
  it behind the last column and moves it to the front with m Givens
  rotations (Q stays orthonormal, R triangular).
* :meth:`append` inserts at the back (used to rebuild newest-first).
* :meth:`delete` removes any column with Givens rotations; rotations act on
  ``R`` (replicated) and on pairs of columns of ``Q`` (local), so deletion
  needs no communication.

Storage is preallocated and grows by doubling; Q is column-major so every
rotation is an in-place BLAS ``drot`` on two contiguous columns, and no update
copies the whole of Q.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.blas import drot

from ._comm import Reducer

#: below this ratio ||v_orth|| / ||v|| a column is numerically dependent on
#: the others (its part orthogonal to them is round-off): a new column is then
#: not inserted incrementally, and the filter "none" deletes old columns below it.
HARD_DEPENDENCE = 1e-13


#: a second Gram–Schmidt pass when ||v_orth|| < 0.7 ||v|| ("twice is enough")
_REORTHOGONALISE = 0.7


def _rotation(a: float, b: float):
    """(c, s, r) with [[c, s], [-s, c]] @ [a, b] = [r, 0]."""
    r = math.hypot(a, b)
    if r == 0.0:
        return 1.0, 0.0, 0.0
    return a / r, b / r, r


class DistributedQR:
    """R lives in a buffer twice as wide as the capacity, at a column offset:
    inserting a column at the front moves the offset instead of R (rows keep
    their place), so no update shifts the whole of R either."""

    def __init__(self, n_local: int, reducer: Reducer, capacity: int = 8, limit=None):
        self.reducer = reducer
        self.limit = limit      # most columns ever held (caps the doubling)
        self.m = 0
        self._alloc(n_local, max(1, capacity))

    def _alloc(self, n_local, capacity):
        self._Q = np.zeros((n_local, capacity), order="F")
        self._R = np.zeros((capacity, 2 * capacity))
        self._off = capacity    # buffer column of logical column 0
        # ||v_i|| = ||R[:, i]||, kept because rotations do not change it
        self._norms = np.zeros(capacity)

    def _reserve(self, cols: int):
        cap = self._Q.shape[1]
        if cols <= cap:
            return
        new = max(cols, 2 * cap)
        if self.limit is not None:
            new = max(cols, min(new, self.limit))
        Q, R, norms = self._Q, self.R, self._norms
        self._alloc(Q.shape[0], new)
        m = self.m
        self._Q[:, :m] = Q[:, :m]
        self._R[:m, self._off:self._off + m] = R
        self._norms[:m] = norms[:m]

    def _recentre(self, front: bool):
        """Move R's block so that a column fits in front of it (``front``) or
        behind it; amortised O(m) per insertion."""
        m, width = self.m, self._R.shape[1]
        off = width - m - 1 if front else 0
        block = self.R.copy()
        self._R[:m, :] = 0.0
        self._R[:m, off:off + m] = block
        self._off = off

    @property
    def cols(self) -> int:
        return self.m

    @property
    def Q(self) -> np.ndarray:
        """Local rows of Q (a view, m columns)."""
        return self._Q[:, :self.m]

    @property
    def R(self) -> np.ndarray:
        """R (a view, m × m)."""
        return self._R[:self.m, self._off:self._off + self.m]

    def set_factors(self, Q, R):
        """Load factors (restart state)."""
        Q, R = np.asarray(Q, dtype=np.float64), np.asarray(R, dtype=np.float64)
        m = R.shape[0]
        self._alloc(Q.shape[0], max(self._Q.shape[1], m, 1))
        self.m = m
        self._Q[:, :m] = Q
        self.R[...] = R
        self._norms[:m] = np.linalg.norm(R, axis=0)

    def reset(self, n_local=None):
        n = self._Q.shape[0] if n_local is None else n_local
        if n != self._Q.shape[0]:
            self._alloc(n, self._Q.shape[1])
        self.m = 0
        self._off = self._Q.shape[1]

    def project(self, v) -> np.ndarray:
        """``Q^T v`` (globally reduced)."""
        if self.m == 0:
            return np.zeros(0)
        return self.reducer.sum(self.Q.T @ v)

    # ------------------------------------------------------------ insertion
    def _orthogonalise(self, v):
        """Classical Gram–Schmidt, repeated once when the first pass lost more
        than 30 % of the norm (the Daniel–Gragg–Kaufman–Stewart test,
        preCICE's θ = 1/0.7): (h, ||v||, w, ||w||) with v = Q h + w, w ⟂ Q."""
        m = self.m
        if m == 0:
            nv = self.reducer.norm(v)
            return np.zeros(0), nv, v.copy(), nv
        Q = self.Q
        # one reduction gives Q^T v and ||v||^2 together
        s = self.reducer.sum(np.concatenate([Q.T @ v, [np.dot(v, v)]]))
        h, nv = s[:m], float(np.sqrt(s[m]))
        w = v - Q @ h
        rho = self.reducer.norm(w)
        if rho < _REORTHOGONALISE * nv:
            s2 = self.reducer.sum(np.concatenate([Q.T @ w, [np.dot(w, w)]]))
            w -= Q @ s2[:m]
            h = h + s2[:m]
            rho = self.reducer.norm(w)
        return h, nv, w, rho

    def _accept(self, nv, rho, threshold) -> bool:
        return (np.isfinite(nv) and nv > 0.0 and np.isfinite(rho)
                and rho >= max(threshold, HARD_DEPENDENCE) * nv)

    def append(self, v, threshold: float = 0.0) -> bool:
        """Insert ``v`` as the last (oldest) column; False (Q, R unchanged) if
        ``||v_orth|| < max(threshold, HARD_DEPENDENCE) · ||v||``."""
        h, nv, w, rho = self._orthogonalise(np.asarray(v, dtype=np.float64))
        if not self._accept(nv, rho, threshold):
            return False
        m = self.m
        self._reserve(m + 1)
        if self._off + m + 1 > self._R.shape[1]:
            self._recentre(front=False)
        off = self._off
        self._R[:m, off + m] = h
        self._R[m, off:off + m + 1] = 0.0
        self._R[m, off + m] = rho
        self._Q[:, m] = w / rho
        self._norms[m] = nv
        self.m = m + 1
        return True

    def insert_front(self, v) -> bool:
        """Insert ``v`` as column 0 (the newest); False (Q, R unchanged) if
        ``v`` is numerically in the span of the columns (ratio below
        :data:`HARD_DEPENDENCE`), which the caller must then resolve by
        deleting an old column (see ``BaseQNAcceleration``)."""
        h, nv, w, rho = self._orthogonalise(np.asarray(v, dtype=np.float64))
        if not self._accept(nv, rho, 0.0):
            return False
        m = self.m
        self._reserve(m + 1)
        if self._off == 0:
            self._recentre(front=True)
        Q, R = self._Q, self._R
        Q[:, m] = w / rho
        # [v, V] = [Q, q] [[h, R], [rho, 0]]: R keeps its place, (h, rho)
        # becomes the column in front of it and a new bottom row; rotating
        # rows bottom-up zeroes that column below its first entry, and the
        # same rotations act on Q's columns.
        off = self._off - 1
        R[m, off:off + m + 1] = 0.0
        R[:m, off] = h
        R[m, off] = rho
        for l in range(m - 1, -1, -1):
            c, s, r = _rotation(R[l, off], R[l + 1, off])
            R[l, off], R[l + 1, off] = r, 0.0
            drot(R[l, off + l + 1:off + m + 1], R[l + 1, off + l + 1:off + m + 1], c, s,
                 overwrite_x=1, overwrite_y=1)
            drot(Q[:, l], Q[:, l + 1], c, s, overwrite_x=1, overwrite_y=1)
        self._off = off
        self._norms[1:m + 1] = self._norms[:m].copy()
        self._norms[0] = nv
        self.m = m + 1
        return True

    # ------------------------------------------------------------- deletion
    def delete(self, k: int):
        """Delete column ``k`` and restore the triangular form by Givens rotations."""
        m = self.m
        if not 0 <= k < m:
            raise IndexError(k)
        Q, R = self._Q, self._R
        off = self._off
        if k < m // 2:     # move the k columns in front of it one place back
            R[:m, off + 1:off + k + 1] = R[:m, off:off + k].copy()
            R[:m, off] = 0.0
            off = self._off = off + 1
        else:              # move the columns behind it one place forward
            R[:m, off + k:off + m - 1] = R[:m, off + k + 1:off + m].copy()
        R[:m, off + m - 1] = 0.0
        for j in range(k, m - 1):
            c, s, r = _rotation(R[j, off + j], R[j + 1, off + j])
            R[j, off + j], R[j + 1, off + j] = r, 0.0
            if j + 1 < m - 1:
                drot(R[j, off + j + 1:off + m - 1], R[j + 1, off + j + 1:off + m - 1], c, s,
                     overwrite_x=1, overwrite_y=1)
            drot(Q[:, j], Q[:, j + 1], c, s, overwrite_x=1, overwrite_y=1)
        self._norms[k:m - 1] = self._norms[k + 1:m].copy()
        self.m = m - 1

    def pop_back(self):
        """Delete the last (oldest) column: a truncation."""
        if self.m == 0:
            raise IndexError("empty factorisation")
        self.m -= 1

    # -------------------------------------------------------------- queries
    def first_dependent(self, threshold: float, start: int = 1, relative_to="column"):
        """Smallest ``i >= start`` with ``|R_ii| < threshold · ||v_i||``
        (``relative_to="column"``: QR2/QR3, ``||v_i|| = ||R[:, i]||``) or
        ``< threshold · ||R||_F`` (``"matrix"``: QR1); None if there is none."""
        if self.m <= start:
            return None
        d = np.abs(np.diag(self.R))[start:]
        norms = self._norms[start:self.m]
        if relative_to == "column":
            bound = threshold * norms
        else:
            bound = threshold * np.linalg.norm(self._norms[:self.m])   # ||R||_F
        small = np.nonzero(d < bound)[0]
        return int(small[0]) + start if small.size else None

    def solve(self, b) -> np.ndarray:
        """``R^{-1} b``."""
        return solve_triangular(self.R, b, lower=False, check_finite=False)
