"""Economic QR factorisation of a distributed tall matrix, updated by columns.

``V = Q R`` with ``Q`` (local rows × m) having orthonormal columns over all
ranks and ``R`` (m × m, upper triangular) replicated on every rank.  The
columns are kept in the quasi-Newton order of preCICE's ``QRFactorization``:
column 0 is the *newest* secant pair, column m-1 the oldest.  So ``R_ii``
measures how much of column i is not already explained by the newer columns
0..i-1 — the quantity the QR2/QR3 filters test — and dropping the oldest
column is a plain truncation.

* :meth:`insert_front` orthogonalises a new column against Q by classical
  Gram–Schmidt with one re-orthogonalisation pass (CGS2, "twice is enough";
  each pass is one reduction of m numbers, so the result does not depend on
  how the rows are split over ranks, up to round-off in the reductions), puts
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

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.blas import drot

from ._comm import Reducer

#: below this ratio ||v_orth|| / ||v|| a column is numerically dependent on
#: the others (its part orthogonal to them is round-off): a new column is then
#: not inserted incrementally, and the filter "none" deletes old columns below it.
HARD_DEPENDENCE = 1e-13


def _rotation(a: float, b: float):
    """(c, s, r) with [[c, s], [-s, c]] @ [a, b] = [r, 0]."""
    r = float(np.hypot(a, b))
    if r == 0.0:
        return 1.0, 0.0, 0.0
    return a / r, b / r, r


class DistributedQR:
    def __init__(self, n_local: int, reducer: Reducer, capacity: int = 8):
        self.reducer = reducer
        self.m = 0
        self._alloc(n_local, max(1, capacity))

    def _alloc(self, n_local, capacity):
        self._Q = np.zeros((n_local, capacity), order="F")
        self._R = np.zeros((capacity, capacity))

    def _reserve(self, cols: int):
        cap = self._R.shape[0]
        if cols <= cap:
            return
        new = max(cols, 2 * cap)
        Q, R = self._Q, self._R
        self._alloc(Q.shape[0], new)
        self._Q[:, :self.m] = Q[:, :self.m]
        self._R[:self.m, :self.m] = R[:self.m, :self.m]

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
        return self._R[:self.m, :self.m]

    def set_factors(self, Q, R):
        """Load factors (restart state)."""
        Q, R = np.asarray(Q, dtype=np.float64), np.asarray(R, dtype=np.float64)
        m = R.shape[0]
        self._alloc(Q.shape[0], max(self._R.shape[0], m, 1))
        self.m = m
        self._Q[:, :m] = Q
        self._R[:m, :m] = R

    def reset(self, n_local=None):
        n = self._Q.shape[0] if n_local is None else n_local
        if n != self._Q.shape[0]:
            self._alloc(n, self._R.shape[0])
        self.m = 0

    def project(self, v) -> np.ndarray:
        """``Q^T v`` (globally reduced)."""
        if self.m == 0:
            return np.zeros(0)
        return self.reducer.sum(self.Q.T @ v)

    # ------------------------------------------------------------ insertion
    def _orthogonalise(self, v):
        """CGS2: (h, ||v||, w, ||w||) with v = Q h + w, w ⟂ Q."""
        m = self.m
        if m == 0:
            nv = self.reducer.norm(v)
            return np.zeros(0), nv, v.copy(), nv
        Q = self.Q
        # one reduction gives Q^T v and ||v||^2 together
        s = self.reducer.sum(np.concatenate([Q.T @ v, [np.dot(v, v)]]))
        h, nv = s[:m], float(np.sqrt(s[m]))
        w = v - Q @ h
        s2 = self.reducer.sum(np.concatenate([Q.T @ w, [np.dot(w, w)]]))
        w -= Q @ s2[:m]
        h = h + s2[:m]
        return h, nv, w, self.reducer.norm(w)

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
        self._R[:m, m] = h
        self._R[m, :m + 1] = 0.0
        self._R[m, m] = rho
        self._Q[:, m] = w / rho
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
        Q, R = self._Q, self._R
        Q[:, m] = w / rho
        # [v, V] = [Q, q] [[h, R], [rho, 0]]: shift R one column right, put
        # (h, rho) in column 0, then rotate rows bottom-up to zero column 0
        # below its first entry; the same rotations act on Q's columns.
        R[:m, 1:m + 1] = R[:m, :m].copy()
        R[m, :m + 1] = 0.0
        R[:m, 0] = h
        R[m, 0] = rho
        for l in range(m - 1, -1, -1):
            c, s, r = _rotation(R[l, 0], R[l + 1, 0])
            R[l, 0], R[l + 1, 0] = r, 0.0
            drot(R[l, l + 1:m + 1], R[l + 1, l + 1:m + 1], c, s, overwrite_x=1, overwrite_y=1)
            drot(Q[:, l], Q[:, l + 1], c, s, overwrite_x=1, overwrite_y=1)
        self.m = m + 1
        return True

    # ------------------------------------------------------------- deletion
    def delete(self, k: int):
        """Delete column ``k`` and restore the triangular form by Givens rotations."""
        m = self.m
        if not 0 <= k < m:
            raise IndexError(k)
        Q, R = self._Q, self._R
        R[:m, k:m - 1] = R[:m, k + 1:m].copy()
        for j in range(k, m - 1):
            c, s, r = _rotation(R[j, j], R[j + 1, j])
            R[j, j], R[j + 1, j] = r, 0.0
            if j + 1 < m - 1:
                drot(R[j, j + 1:m - 1], R[j + 1, j + 1:m - 1], c, s,
                     overwrite_x=1, overwrite_y=1)
            drot(Q[:, j], Q[:, j + 1], c, s, overwrite_x=1, overwrite_y=1)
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
        R = self.R
        d = np.abs(np.diag(R))[start:]
        if relative_to == "column":
            bound = threshold * np.linalg.norm(R[:, start:], axis=0)
        else:
            bound = threshold * np.linalg.norm(R)
        small = np.nonzero(d < bound)[0]
        return int(small[0]) + start if small.size else None

    def solve(self, b) -> np.ndarray:
        """``R^{-1} b``."""
        return solve_triangular(self.R, b, lower=False)
