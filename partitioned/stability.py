"""The interface map of a partitioned scheme and what its spectrum implies.

Every step of a scene is linear, so one Gauss-Seidel (serial) or Jacobi
(parallel) sweep is an affine map x -> J x + g of the interface vector, and
its spectrum decides the plain fixed-point iteration: constant relaxation
x <- x + omega (G(x) - x) converges if and only if |1 + omega (lambda - 1)|
< 1 for every eigenvalue lambda of J. :func:`interface_jacobian` probes J
column by column (one sweep per interface entry: small scenes only);
:func:`dominant_eigenvalue` estimates its largest eigenvalue by power
iteration (a few dozen sweeps, any size).
"""
from __future__ import annotations

import numpy as np

#: probe size per field kind, near each field's typical magnitude: the map is
#: affine, so any size is exact up to round-off, which this keeps small.
_PROBE = {"pressure": 1.0, "velocity": 1e-6, "force": 1e-6, "flow_rate": 1e-9}


class Sweep:
    """One coupling sweep of a :class:`~partitioned.coupled.PartitionedSolver`
    at time t as a function of the (probe-scaled) interface vector; it leaves
    the subsolvers' accepted states untouched."""

    def __init__(self, solver, t: float):
        from partitioned.coupled import FIELD_KIND
        self.solver, self.scheme = solver, solver.scheme
        self.by_name = {p.name: p for p in solver.participants}
        self.fields = self.scheme.coupled_fields
        solver.time = t
        self.base = {f: np.zeros_like(v) for f, v in self.scheme.values.items()}
        self.sizes = {f: len(self.base[f]) for f in self.fields}
        self.offsets = np.concatenate([[0], np.cumsum(list(self.sizes.values()))])
        self.scale = np.concatenate([np.full(n, _PROBE[FIELD_KIND[f]])
                                     for f, n in self.sizes.items()])
        self.g0 = self._raw(np.zeros(self.offsets[-1]))

    def _raw(self, x):
        data = dict(self.base)
        data.update({f: x[self.offsets[i]:self.offsets[i + 1]] for i, f in enumerate(self.fields)})
        for group in self.scheme.order:
            outs = {}
            for name in group:
                p = self.by_name[name]
                outs.update(p({k: data[k] for k in p.reads}))
            data.update(outs)
        return np.concatenate([data[f] for f in self.fields])

    def jacobian_action(self, v):
        """(scaled) J v."""
        return (self._raw(v * self.scale) - self.g0) / self.scale

    @property
    def size(self) -> int:
        return int(self.offsets[-1])


def interface_jacobian(solver, t: float):
    """J (similarity-scaled by the probe sizes, which leaves its spectrum
    unchanged) of one sweep at time t, and the field sizes. One process."""
    sweep = Sweep(solver, t)
    J = np.empty((sweep.size, sweep.size))
    for j in range(sweep.size):
        e = np.zeros(sweep.size)
        e[j] = 1.0
        J[:, j] = sweep.jacobian_action(e)
    return J, sweep.sizes


def dominant_eigenvalue(solver, t: float, iterations: int = 40, seed: int = 0) -> complex:
    """Largest-modulus eigenvalue of J by power iteration with a 2D Krylov
    (Rayleigh-Ritz) step, so that a complex pair is found too. One process."""
    sweep = Sweep(solver, t)
    v = np.random.default_rng(seed).standard_normal(sweep.size)
    v /= np.linalg.norm(v)
    lam = 0.0
    for _ in range(iterations):
        w = sweep.jacobian_action(v)
        Q, _ = np.linalg.qr(np.column_stack([v, w]))
        H = Q.T @ np.column_stack([sweep.jacobian_action(Q[:, 0]), sweep.jacobian_action(Q[:, 1])])
        ritz = np.linalg.eigvals(H)
        lam = ritz[np.argmax(np.abs(ritz))]
        v = w / np.linalg.norm(w)
    return complex(lam)


def largest_stable_omega(eigenvalues) -> float:
    """Supremum of the converging constant relaxation factors:
    |1 + omega (lambda - 1)|^2 < 1 <=> omega < 2 (1 - Re l) / |1 - l|^2."""
    lam = np.asarray(eigenvalues, dtype=complex)
    one_minus = 1.0 - lam
    if np.any(one_minus.real <= 0):
        return 0.0  # an eigenvalue with Re >= 1: no constant relaxation converges
    return float((2.0 * one_minus.real / np.abs(one_minus) ** 2).min())


def contraction(eigenvalues, omega: float) -> float:
    """Spectral radius of the relaxed iteration I + omega (J - I)."""
    lam = np.asarray(eigenvalues, dtype=complex)
    return float(np.abs(1.0 + omega * (lam - 1.0)).max())


def best_omega(eigenvalues, samples: int = 400) -> tuple[float, float]:
    """(omega, contraction) minimising the contraction over (0, omega_max)."""
    top = largest_stable_omega(eigenvalues)
    if top == 0.0:
        return 0.0, 1.0
    grid = np.linspace(top / samples, top * (1 - 1 / samples), samples)
    rho = [contraction(eigenvalues, w) for w in grid]
    k = int(np.argmin(rho))
    return float(grid[k]), float(rho[k])
