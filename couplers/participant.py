"""A coupling participant: a subsolver seen as a map from read data to written data."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np


@dataclass
class Participant:
    """One subsolver of a partitioned scheme.

    Parameters
    ----------
    name:
        Unique name (used in logs and error messages), e.g. ``"fluid"``.
    reads:
        Names of the interface data fields this participant takes as input.
    writes:
        Names of the fields it produces.  Every field is written by exactly
        one participant of a scheme.
    solve:
        ``solve(data) -> dict``: given ``{field: array}`` for every field in
        ``reads`` (this rank's owned entries, in the field's own units), return
        ``{field: array}`` for every field in ``writes``.  Called once per
        coupling iteration; it must not keep state that depends on the
        iterate (commit converged state in ``on_step_end``).
    on_step_begin:
        Optional ``f(step, time)`` called once at the start of each coupling
        step (time window), before the first ``solve``; e.g. to assemble the
        right-hand side from the previous step's solution.
    on_step_end:
        Optional ``f(step, time, converged)`` called once when the step's
        coupling iterations have ended (converged, or accepted at
        max-iterations in ``warn`` mode); e.g. to commit the solution.
    homogeneous:
        Optional ``homogeneous(data, at) -> dict``: the participant's
        *linear part*, i.e. ``solve`` with every source and previous-step term
        removed, applied to a block of directions: ``data[f]`` has shape
        ``(local entries of f, m)`` (m directions at once, so a participant
        can solve all of them in one multi-right-hand-side call), and the
        result must have the same layout per written field. ``at`` holds the
        data of the current iterate (``{field: array}``): a piecewise-linear
        participant (a valve) linearises there; a linear one ignores it. With
        it the coupler can apply the interface Jacobian exactly (no finite
        differences); see :mod:`couplers.newton`. It must not change state.
    linearization_key:
        Optional ``f(at) -> hashable``: which linear piece applies at the
        iterate ``at`` (e.g. valve open/closed); None for a linear
        participant. A coupler that stores a Jacobian keeps one per key.
    """

    name: str
    reads: list
    writes: list
    solve: Callable
    on_step_begin: Optional[Callable] = None
    on_step_end: Optional[Callable] = None
    homogeneous: Optional[Callable] = None
    linearization_key: Optional[Callable] = None

    def __post_init__(self):
        self.reads = list(self.reads)
        self.writes = list(self.writes)
        if not self.writes:
            raise ValueError(f"participant {self.name!r} writes no field")
        for lst, what in ((self.reads, "reads"), (self.writes, "writes")):
            if len(set(lst)) != len(lst):
                raise ValueError(f"participant {self.name!r}: duplicate field in {what}")

    def __call__(self, data: dict) -> dict:
        out = self.solve({f: data[f] for f in self.reads})
        if not isinstance(out, dict):
            raise TypeError(f"participant {self.name!r} returned {type(out).__name__}, not dict")
        missing = [f for f in self.writes if f not in out]
        extra = [f for f in out if f not in self.writes]
        if missing or extra:
            raise ValueError(f"participant {self.name!r} returned fields {sorted(out)}; "
                             f"declared writes {self.writes}")
        return {f: np.array(out[f], dtype=np.float64) for f in self.writes}

    def apply_homogeneous(self, data: dict, at: dict) -> dict:
        """:attr:`homogeneous` on a block of directions (arrays ``(n_f, m)``),
        with the same checks as a call."""
        if self.homogeneous is None:
            raise TypeError(f"participant {self.name!r} has no homogeneous (linear) pass")
        m = next(iter(data.values())).shape[1] if data else 0
        out = self.homogeneous({f: data[f] for f in self.reads}, at)
        missing = [f for f in self.writes if f not in out]
        if missing:
            raise ValueError(f"participant {self.name!r}: homogeneous pass lacks {missing}")
        res = {}
        for f in self.writes:
            a = np.asarray(out[f], dtype=np.float64)
            if a.ndim != 2 or (m and a.shape[1] != m):
                raise ValueError(f"participant {self.name!r}: homogeneous pass returned "
                                 f"{f!r} of shape {a.shape}, expected (n, {m})")
            res[f] = a
        return res
