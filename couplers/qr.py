"""Economic QR factorisation of a distributed tall matrix, updated by columns.

``V = Q R`` with ``Q`` (local rows × m) having orthonormal columns over all
ranks and ``R`` (m × m, upper triangular) replicated on every rank.  Columns
are appended by classical Gram–Schmidt with one re-orthogonalisation pass
(CGS2, "twice is enough"); each pass needs a single reduction of m numbers,
so the factorisation does not depend on how the rows are split over ranks
(up to round-off in the reductions).  Columns are deleted anywhere with Givens
rotations, which act on ``R`` (replicated) and on the columns of ``Q``
(local), so deletion needs no communication.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import solve_triangular

from ._comm import Reducer

#: below this ratio ||v_orth|| / ||v|| a column is numerically dependent and
#: is never inserted, whatever filter is chosen (the triangular solve would be
#: meaningless).
HARD_DEPENDENCE = 1e-13


class DistributedQR:
    def __init__(self, n_local: int, reducer: Reducer):
        self.reducer = reducer
        self.Q = np.zeros((n_local, 0))
        self.R = np.zeros((0, 0))

    @property
    def cols(self) -> int:
        return self.R.shape[0]

    def reset(self, n_local=None):
        n = self.Q.shape[0] if n_local is None else n_local
        self.Q = np.zeros((n, 0))
        self.R = np.zeros((0, 0))

    def project(self, v) -> np.ndarray:
        """``Q^T v`` (globally reduced)."""
        if self.cols == 0:
            return np.zeros(0)
        return self.reducer.sum(self.Q.T @ v)

    def append(self, v, qr2_threshold: float = 0.0) -> bool:
        """Append column ``v``; returns False (and leaves Q, R unchanged) if
        ``||v_orth|| < max(qr2_threshold, HARD_DEPENDENCE) * ||v||``."""
        v = np.array(v, dtype=np.float64)
        m = self.cols
        if m == 0:
            nv = self.reducer.norm(v)
            h = np.zeros(0)
            rho = nv
            w = v
        else:
            # one reduction gives Q^T v and ||v||^2 together
            s = self.reducer.sum(np.concatenate([self.Q.T @ v, [np.dot(v, v)]]))
            h, nv = s[:m], float(np.sqrt(s[m]))
            w = v - self.Q @ h
            s2 = self.reducer.sum(np.concatenate([self.Q.T @ w, [np.dot(w, w)]]))
            h2 = s2[:m]
            w = w - self.Q @ h2
            h = h + h2
            rho = self.reducer.norm(w)
        if not (np.isfinite(nv) and nv > 0.0) or not np.isfinite(rho):
            return False
        if rho < max(qr2_threshold, HARD_DEPENDENCE) * nv:
            return False
        R = np.zeros((m + 1, m + 1))
        R[:m, :m] = self.R
        R[:m, m] = h
        R[m, m] = rho
        self.R = R
        self.Q = np.column_stack([self.Q, w / rho]) if m else (w / rho)[:, None]
        return True

    def delete(self, k: int):
        """Delete column ``k`` and restore the triangular form by Givens rotations."""
        m = self.cols
        if not 0 <= k < m:
            raise IndexError(k)
        R = np.delete(self.R, k, axis=1)
        Q = self.Q.copy()
        for j in range(k, m - 1):
            a, b = R[j, j], R[j + 1, j]
            r = np.hypot(a, b)
            if r == 0.0:
                continue
            c, s = a / r, b / r
            G = np.array([[c, s], [-s, c]])
            R[j:j + 2, j:] = G @ R[j:j + 2, j:]
            R[j + 1, j] = 0.0
            Q[:, j:j + 2] = Q[:, j:j + 2] @ G.T
        self.R = R[:m - 1, :]
        self.Q = Q[:, :m - 1]

    def qr1_candidate(self, threshold: float):
        """Index of the first column with ``|R_ii| < threshold * ||R||_F``, or None."""
        if self.cols == 0:
            return None
        bound = threshold * np.linalg.norm(self.R)
        small = np.nonzero(np.abs(np.diag(self.R)) < bound)[0]
        return int(small[0]) if small.size else None

    def solve(self, b) -> np.ndarray:
        """``R^{-1} b``."""
        return solve_triangular(self.R, b, lower=False)
