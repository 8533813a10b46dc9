"""The one step loop every driver shares (``partitioned run``, ``compare``,
the physiology protocol, the study): solve a step, accept it, read its
quantities -- the same for the monolithic and the partitioned solver."""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from typing import Iterator, Sequence


@dataclass
class StepResult:
    """One accepted step, monolithic or partitioned.

    ``iterations``: coupling iterations (monolithic: the valve's active-set
    passes, 1 without a valve); ``participant_time``: seconds in each
    participant's solves on this rank (monolithic: empty); ``setup_time``:
    seconds an interface Newton spent building its Jacobian in this step;
    ``solve_time``: wall seconds of solving and accepting the step;
    ``quantities``: the problem's quantities of interest after it (computed in
    ``quantities_time`` seconds); ``report``:
    the solver's own report (``couplers.StepReport`` or ``MonolithicStep``)."""
    step: int
    time: float
    iterations: int
    solve_time: float
    quantities: dict
    participant_time: dict = field(default_factory=dict)
    setup_time: float = 0.0
    quantities_time: float = 0.0
    report: object = None


def solve_steps(solver, problem, times: Sequence[float], first: int = 0) -> Iterator[StepResult]:
    """Solve and accept steps ``first, first + 1, ...`` at ``times[k]``,
    yielding each accepted step (the subsolvers then hold its solution). A
    failing step raises; the steps already yielded are accepted."""
    for k in range(first, len(times)):
        t = times[k]
        t0 = _time.perf_counter()
        report = solver.solve_step(k, t)
        problem.accept_step(t)
        t1 = _time.perf_counter()
        quantities = problem.quantities(t)
        yield StepResult(k, t, report.iterations, t1 - t0, quantities,
                         dict(getattr(report, "wall_time", {}) or {}),
                         float(getattr(report, "setup_time", 0.0) or 0.0),
                         _time.perf_counter() - t1, report)
