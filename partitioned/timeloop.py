"""The time loop: any scene, monolithic or partitioned, from its config.

Each step: solve (one back-substitution for the monolithic system, or the
coupling iterations of the partitioned scheme), accept the state, record the
quantities of interest and the coupling log (both flushed to disk at once),
write fields every ``output.field_interval`` steps. On any failure the
summary is still written and everything recorded so far stays on disk.
"""
from __future__ import annotations

import math
import time as _time
from pathlib import Path

from mpi4py import MPI

from partitioned.config import end_time
from partitioned.coupled import FIELD_KIND, MonolithicSolver, PartitionedSolver
from partitioned.outputs import (FieldWriter, QuantityRecorder, plot_quantities, select_quantities,
                                 write_summary)


def make_scheme_factory(cfg: dict, log_path: Path | None):
    """The coupling scheme of ``[solver]`` for given participants."""
    from couplers import Convergence, CouplingScheme, IterationLog, make_acceleration
    from couplers.acceleration import ALLOWED_KEYS
    sol = cfg["solver"]
    acc_cfg = sol["acceleration"]
    acc_cfg = {k: v for k, v in acc_cfg.items() if k in ALLOWED_KEYS[acc_cfg["type"]]}

    def factory(participants, initial):
        fields = {f for p in participants for f in p.writes}
        absolute = {f: sol["absolute_tolerance"][FIELD_KIND[f]] for f in fields}
        conv = Convergence(relative=sol["relative_tolerance"], absolute=absolute,
                           min_iterations=sol["min_iterations"], max_iterations=sol["max_iterations"],
                           on_max_iterations=sol["on_max_iterations"],
                           divergence_factor=sol["divergence_factor"])
        log = IterationLog(log_path) if log_path is not None else None
        # serial: the first participant (the fluid) alone, then all others
        return CouplingScheme(participants, kind=sol["scheme"], acceleration=make_acceleration(acc_cfg),
                              convergence=conv, log=log, initial=initial)
    return factory


def make_solver(cfg: dict, problem, outdir: Path | None):
    if cfg["solver"]["kind"] == "monolithic":
        return MonolithicSolver(problem, cfg["solver"]["petsc_options"])
    log = outdir / "coupling.csv" if outdir is not None else None
    return PartitionedSolver(problem, make_scheme_factory(cfg, log))


def steps_of(cfg: dict) -> list[float]:
    t = cfg["time"]
    n = int(round((end_time(cfg) - t["start_time"]) / t["dt"]))
    return [t["start_time"] + (k + 1) * t["dt"] for k in range(n)]


def run(cfg: dict, scene, bundle=None, progress: bool = True) -> int:
    """Run a scene end to end; returns a process exit code."""
    from partitioned.build import build_problem
    comm = MPI.COMM_WORLD
    outdir = Path(cfg["output"]["directory"])
    outdir.mkdir(parents=True, exist_ok=True)
    if comm.rank == 0:  # a new run starts new logs (the coupler's log appends)
        for stale in ("coupling.csv", "coupling_steps.csv"):
            (outdir / stale).unlink(missing_ok=True)
    comm.barrier()
    t_build = _time.perf_counter()
    problem = build_problem(cfg, scene, bundle)
    solver = make_solver(cfg, problem, outdir)
    t_build = _time.perf_counter() - t_build
    recorder = QuantityRecorder(outdir, comm)
    fields = FieldWriter(outdir, problem.subsolvers, cfg["output"]["field_interval"])
    times = steps_of(cfg)
    bar = _progress(len(times), progress and comm.rank == 0)
    info = {"scene": cfg["scene"]["name"], "solver": cfg["solver"]["kind"],
            "steps planned": len(times), "build: mesh, subsolvers, assembly [s]": t_build}
    iterations, status, t_loop = [], "completed", _time.perf_counter()
    participant_time = {}
    setup_time = 0.0   # interface Newton: building and factorising J (couplers/newton.py)
    try:
        for k, t in enumerate(times):
            report = solver.step(k, t)
            its = report.iterations
            iterations.append(its)
            for name, seconds in getattr(report, "wall_time", {}).items():
                participant_time[name] = participant_time.get(name, 0.0) + seconds
            setup_time += getattr(report, "setup_time", 0.0)
            problem.advance(t)
            recorder.record({"time": t, "step": k, "iterations": its,
                             **select_quantities(problem.quantities(t), cfg["output"]["quantities"])})
            fields.write(k, t)
            bar.update(1)
            bar.set_postfix(t=f"{t:.4f}s", its=its)
    except Exception as exc:  # keep what is on disk, say what happened, re-raise
        status = f"failed at step {len(iterations)}: {type(exc).__name__}: {exc}"
        raise
    finally:
        bar.close()
        recorder.close()
        fields.close()
        if comm.rank == 0:
            info.update({"status": status, "steps done": len(iterations),
                         "time loop [s]": _time.perf_counter() - t_loop,
                         "mean iterations per step": (sum(iterations) / len(iterations)) if iterations else math.nan,
                         "max iterations per step": max(iterations) if iterations else 0})
            if participant_time:
                info["wall time per participant [s]"] = participant_time
            if setup_time:
                info["interface Jacobian set-up (in the time loop) [s]"] = setup_time
            png = plot_quantities(recorder.path, outdir / "quantities.png", cfg["scene"]["name"])
            if png is not None:
                info["figure"] = str(png.name)
            write_summary(outdir, info)
    if comm.rank == 0:
        print(f"done: {len(iterations)} steps, results in {outdir}/ (quantities.csv, summary.md"
              + (", coupling.csv" if cfg["solver"]["kind"] == "partitioned" else "") + ")")
    return 0


class _NoBar:
    def update(self, n): pass
    def set_postfix(self, **kw): pass
    def close(self): pass


def _progress(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm
    return tqdm(total=total, unit="step", dynamic_ncols=True)
