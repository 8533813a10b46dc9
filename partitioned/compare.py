"""Side-by-side runs of one scene: the monolithic reference and partitioned
variants, in one process, on the very same subsolvers (built and factorised
once; each run starts from the same initial state).

Used by ``partitioned compare`` (table CSV + markdown, plot PNG) and by the
equivalence test suite.
"""
from __future__ import annotations

import copy
import io
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
from mpi4py import MPI

from foundation import compat
from partitioned.config import with_acceleration
from partitioned.stepping import solve_steps
from partitioned.timeloop import make_solver, steps_of


@dataclass
class RunRecord:
    """One method's run: per step, each subsolver's owned solution values,
    the quantities of interest and the iteration count."""
    method: str
    solutions: list = field(default_factory=list)    # [{subsolver: np.ndarray}]
    quantities: list = field(default_factory=list)   # [{name: float}]
    iterations: list = field(default_factory=list)
    wall_time: float = 0.0
    participant_time: dict = field(default_factory=dict)
    error: str = ""
    setup_time: float = 0.0   # making the solver, and the monolithic factorisation [s]
    loop_time: float = 0.0    # the time loop without that factorisation [s]
    failed_iterations: int = 0  # iterations of the step that failed (coupling errors)


def variant_config(cfg: dict, kind: str, scheme: str | None = None,
                   acceleration: dict | None = None, relative_tolerance: float | None = None,
                   max_iterations: int | None = None) -> dict:
    """A copy of ``cfg`` with another solver section."""
    cfg = copy.deepcopy(cfg)
    sol = cfg["solver"]
    sol["kind"] = kind
    if scheme:
        sol["scheme"] = scheme
    if acceleration:
        sol["acceleration"] = with_acceleration(sol["acceleration"], acceleration)
    if relative_tolerance is not None:
        sol["relative_tolerance"] = relative_tolerance
    if max_iterations is not None:
        sol["max_iterations"] = max_iterations
    return cfg


def method_name(cfg: dict) -> str:
    sol = cfg["solver"]
    if sol["kind"] == "monolithic":
        return "monolithic"
    acc = sol["acceleration"]
    extra = f"(omega={acc['omega']:g})" if acc["type"] == "constant" else ""
    if acc["type"] == "interface-newton":
        extra = f"({acc['jacobian']})"
    return f"{sol['scheme']}/{acc['type']}{extra}"


class InitialState:
    """Every subsolver's checkpoint, kept in memory, to restart runs from."""

    def __init__(self, problem):
        self.problem = problem
        self._buffer = io.BytesIO()
        with h5py.File(self._buffer, "w") as f:
            for name, sub in problem.subsolvers.items():
                sub.save_checkpoint(f.create_group(name))
        self._valve = problem.valve.state_dict() if problem.valve else None

    def restore(self):
        self._buffer.seek(0)
        with h5py.File(self._buffer, "r") as f:
            for name, sub in self.problem.subsolvers.items():
                sub.load_checkpoint(f[name])
        if self._valve is not None:
            self.problem.valve.load_state_dict(self._valve)


def run_method(cfg: dict, problem, initial: InitialState, steps: int | None = None,
               outdir: Path | None = None, keep_solutions: bool = True,
               on_step=None) -> RunRecord:
    """Run ``steps`` steps of ``cfg``'s solver on ``problem`` from ``initial``;
    ``on_step(k, t, solver)`` is called after each accepted step (the
    subsolvers then hold its solution), ``keep_solutions=False`` keeps only the quantities."""
    initial.restore()
    rec = RunRecord(method_name(cfg))
    times = steps_of(cfg)[:steps]
    t0 = _time.perf_counter()
    try:
        solver = make_solver(cfg, problem, outdir)
    except ValueError as exc:  # e.g. a Robin weight undefined for these parameters
        rec.error = f"not set up: {type(exc).__name__}: {exc}"
        rec.failed_iterations = 0
        return rec
    rec.setup_time = _time.perf_counter() - t0
    hook_time = 0.0
    t0 = _time.perf_counter()
    try:
        for res in solve_steps(solver, problem, times):
            rec.iterations.append(res.iterations)
            for p, w in res.participant_time.items():
                rec.participant_time[p] = rec.participant_time.get(p, 0.0) + w
            if keep_solutions:
                rec.solutions.append({n: compat.petsc_vec(s.solution).array_r.copy()
                                      for n, s in problem.subsolvers.items()})
            rec.quantities.append(res.quantities)
            if on_step is not None:  # its time is not the method's
                h0 = _time.perf_counter()
                on_step(res.step, res.time, solver)
                hook_time += _time.perf_counter() - h0
    except Exception as exc:  # a failing variant is a result, not a crash
        rec.error = f"{type(exc).__name__}: {exc}"
        rec.failed_iterations = getattr(exc, "iteration", -1) + 1
    rec.wall_time = _time.perf_counter() - t0 - hook_time
    factorize = getattr(solver, "time_factorize", 0.0)  # monolithic: lazily in step 0
    rec.setup_time += factorize
    rec.loop_time = rec.wall_time - factorize
    if cfg["solver"]["kind"] == "monolithic":
        rec.participant_time = {"monolithic": rec.wall_time}
    return rec


def relative_difference(run: RunRecord, ref: RunRecord, comm=MPI.COMM_WORLD) -> dict:
    """max over steps of ||x - x_ref|| / ||x_ref|| per subsolver (global norms)."""
    out = {}
    for name in ref.solutions[0]:
        worst = 0.0
        for a, b in zip(run.solutions, ref.solutions):
            num = comm.allreduce(float(np.sum((a[name] - b[name]) ** 2)))
            den = comm.allreduce(float(np.sum(b[name] ** 2)))
            worst = max(worst, (num / den) ** 0.5 if den > 0 else num ** 0.5)
        out[name] = worst
    return out


def quantity_difference(run: RunRecord, ref: RunRecord) -> tuple[float, str]:
    """(max over steps and quantities of |q - q_ref| / max_t |q_ref|, the
    quantity where it occurs): a quantity that is itself at round-off level
    (a tissue volume change of 1e-20 m^3, say) shows up here by name."""
    worst, where = 0.0, ""
    for key in ref.quantities[0]:
        scale = max(abs(q[key]) for q in ref.quantities) or 1.0
        for a, b in zip(run.quantities, ref.quantities):
            d = abs(a[key] - b[key]) / scale
            if d > worst:
                worst, where = d, key
    return worst, where


DEFAULT_VARIANTS = [
    ("serial", {"type": "constant", "omega": 0.5}),
    ("serial", {"type": "aitken", "omega": 0.5}),
    ("serial", {"type": "iqn-ils", "omega": 0.1}),
    ("parallel", {"type": "constant", "omega": 0.5}),
    ("parallel", {"type": "aitken", "omega": 0.5}),
    ("parallel", {"type": "iqn-ils", "omega": 0.1}),
]


def compare(cfg: dict, problem, variants=DEFAULT_VARIANTS, steps: int | None = None,
            relative_tolerance: float | None = None, outdir: Path | None = None,
            max_iterations: int | None = None):
    """Monolithic reference plus every variant; returns (reference, rows)."""
    initial = InitialState(problem)
    ref = run_method(variant_config(cfg, "monolithic"), problem, initial, steps)
    if ref.error:
        raise RuntimeError(f"monolithic reference failed: {ref.error}")
    rows = [_row(ref, ref)]
    runs = [ref]
    for scheme, acc in variants:
        vcfg = variant_config(cfg, "partitioned", scheme, acc, relative_tolerance, max_iterations)
        log_dir = None
        if outdir is not None:
            log_dir = Path(outdir) / method_name(vcfg).replace("/", "_").replace("=", "")
            log_dir.mkdir(parents=True, exist_ok=True)
        run = run_method(vcfg, problem, initial, steps, log_dir)
        runs.append(run)
        rows.append(_row(run, ref))
    return runs, rows


def _row(run: RunRecord, ref: RunRecord) -> dict:
    its = run.iterations or [0]
    ok = not run.error and len(run.solutions) == len(ref.solutions)
    diff = relative_difference(run, ref) if ok else {}
    row = {"method": run.method, "steps": len(run.iterations),
           "mean_iterations": float(np.mean(its)), "max_iterations": int(max(its)),
           "wall_time_s": run.wall_time}
    row.update({f"time_{p}_s": w for p, w in run.participant_time.items()})
    row.update({f"error_{n}": d for n, d in diff.items()})
    row["error_quantities"], row["worst_quantity"] = (quantity_difference(run, ref) if ok
                                                      else (float("nan"), ""))
    row["status"] = run.error or "ok"
    return row


def write_comparison(rows, outdir: Path, title: str):
    """``comparison.csv``/``.md`` and ``comparison.png`` (error against wall
    time, and iterations per step)."""
    from partitioned.verify import write_table
    outdir = Path(outdir)
    write_table(rows, outdir / "comparison")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for r in rows[1:]:
        errs = [v for k, v in r.items() if k.startswith("error_") and k != "error_quantities"]
        err = max(errs) if errs else float("nan")
        a1.loglog(r["wall_time_s"], max(err, 1e-17), "o")
        a1.annotate(r["method"], (r["wall_time_s"], max(err, 1e-17)), fontsize=7)
    a1.axvline(rows[0]["wall_time_s"], color="k", ls=":", label="monolithic wall time")
    a1.set_xlabel("wall time [s]")
    a1.set_ylabel("max relative difference to monolithic")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3, which="both")
    names = [r["method"] for r in rows[1:]]
    a2.bar(range(len(names)), [r["mean_iterations"] for r in rows[1:]], label="mean")
    a2.plot(range(len(names)), [r["max_iterations"] for r in rows[1:]], "k_", ms=20, label="max")
    a2.set_xticks(range(len(names)))
    a2.set_xticklabels(names, rotation=30, ha="right", fontsize=7)
    a2.set_ylabel("coupling iterations per step")
    a2.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(outdir / "comparison.png", dpi=110)
    plt.close(fig)
