"""The 0D absorption valve of the cranial SAS (the seed's arachnoid-granulation
outflow Q^absp)."""
from __future__ import annotations

import math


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
        self.measured_max = -math.inf  # max of p_mean so far in the measuring window [Pa]
        self.open = False

    #: the valve's state, as written to checkpoints and restored from them
    STATE = ("beta", "threshold", "measuring", "measure_until", "period", "measured_max", "open")

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.STATE}

    def load_state_dict(self, state: dict):
        missing = [k for k in self.STATE if k not in state]
        if missing:
            raise KeyError(f"absorption valve state lacks {missing}")
        for k in self.STATE:
            setattr(self, k, state[k])

    def rate(self, p_mean: float) -> float:
        return max(self.beta * (p_mean - self.threshold), 0.0)

    def observe(self, t: float, p_mean: float):
        """Record an accepted step's mean pressure (for the measured threshold)."""
        if not self.measuring:
            return
        eps = 1e-9 * max(self.period, 1.0)
        if t > self.measure_until - self.period - eps:
            self.measured_max = max(self.measured_max, p_mean)
        if t >= self.measure_until - eps:
            self.threshold, self.measuring = self.measured_max, False
