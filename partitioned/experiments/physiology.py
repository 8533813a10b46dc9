"""The seed's study (Li, Feng & Gomez, "Results"): the physiological run to
periodicity and the intrathecal injections restarted from its state, both
on the time loop (:func:`partitioned.timeloop.run`: its signals, summary,
checkpoints and ``--resume``).

* ``protocol.kind = "physiological"``: cardiac cycles from rest, cycle after
  cycle, until the cycle-to-cycle change of every ``protocol.monitored``
  quantity is below ``time.periodicity_tolerance`` (at most
  ``protocol.max_cycles``; the ``on_step`` hook stops the loop). The last
  cycle is analysed; the run's last checkpoint (``checkpoint.json`` in its
  output directory, the time loop's format) is the periodic state: its
  manifest is marked with the valve threshold ``p_th = max over the last
  cycle of the mean CSF pressure over Omega^{f,absp}`` (docs/model.md §3) and
  the ICP baseline (:data:`PERIODIC_STATE`).
* ``protocol.kind = "injection"``: starts from that state
  (``protocol.initial_state``, the physiological run's directory, as the
  time loop's ``initial_state``; its time is this run's t = 0, and it ends
  on a whole cycle, so the cardiac phase is the same), with the valve
  threshold from it, and runs ``time.end_time``.

Every step's quantities, with the blood inflow and the SAS cross-sections
(the ``extra_quantities`` hook), go to ``quantities.csv`` and ``series.h5``
(flushed once per cycle) as the run goes, the fields every
``output.field_interval`` steps (``fields/``); at the end (``on_end``), also
after a failure, the analysis, figures and ``report.md``
(:mod:`partitioned.experiments.physiology_analysis`, ``physiology_figures``,
``physiology_report``), and ``results`` in the time loop's ``summary.json``.

The change of a quantity ``q`` between cycles k-1 and k is
``max_phase |q_k - q_{k-1}| / (max q_k - min q_k)``: relative to its
oscillation, not to its value (the ICP's value is ~600 Pa of rest pressure,
against which any drift would look small).
"""
from __future__ import annotations

import copy
import json
import math
import time as _time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from foundation import tags as T
from foundation.signals import ML, blood_inflow  # ML: m^3 per mL
from partitioned import checkpoint as ckpt
from partitioned import timeloop
from partitioned.config import ConfigError
from partitioned.outputs import json_value, write_summary
from partitioned.experiments.physiology_analysis import (analyse_injection, analyse_physiological,
                                                         control_series, read_series)
from partitioned.experiments.physiology_report import write_report
from partitioned.problem_builder import build_mesh_of

#: the manifest entry (partitioned/checkpoint.py) that marks a physiological
#: run's last checkpoint as the periodic state, with the protocol's numbers
PERIODIC_STATE = "periodic state"


# ------------------------------------------------------------- raw series
class SeriesWriter:
    """``series.h5``: one dataset per quantity, rewritten whole every
    ``flush_every`` rows into a temporary file that then replaces it (rank 0),
    so the file on disk is always complete and readable while the run goes
    (a file kept open and extended was found unreadable after one run)."""

    def __init__(self, path: Path, comm=MPI.COMM_WORLD, flush_every: int = 80):
        self.path, self.comm, self.flush_every = Path(path), comm, flush_every
        self._pending = 0
        self.columns: list[str] | None = None
        self.data: dict[str, list] = {}

    def append(self, row: dict):
        if self.comm.rank != 0:
            return
        if self.columns is None:
            self.columns = list(row)
            self.data = {k: [] for k in self.columns}
        for k in self.columns:
            self.data[k].append(float(row.get(k, math.nan)))
        self._pending += 1
        if self._pending >= self.flush_every:
            self.flush()

    def flush(self):
        if self.comm.rank != 0 or not self._pending:
            return
        import os
        import h5py
        tmp = self.path.with_suffix(".h5.tmp")
        with h5py.File(tmp, "w") as f:
            for k in self.columns:
                f.create_dataset(k, data=np.asarray(self.data[k]))
        os.replace(tmp, self.path)
        self._pending = 0

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.data.items()}

    def close(self):
        self.flush()


# ------------------------------------------------- level cross-sections
class LevelSections:
    """Radii of the spinal SAS at the levels (axisymmetric ``cns``): the dura's
    radial displacement (linear interpolation in z between its two nearest
    nodes) and the cord surface's (point value of d^p_r just inside it), so
    the SAS area A = pi ((R_d + u_d)^2 - (R_c + u_c)^2) [m^2] per step."""

    EPS = 1e-6  # [m] inside the cord surface: the point must lie in a cord cell

    def __init__(self, problem, bundle):
        from foundation import compat
        from partitioned.geometry.generators import CNSProfile
        import dolfinx.fem
        self.comm = problem.comm
        prof = CNSProfile(bundle.dimensions)
        self.levels = [lv for lv in T.SPINAL_LEVELS]
        z = np.array([prof.level_z[lv] for lv in self.levels])
        self.R_d = np.asarray(prof.dura_radius(z), dtype=float)
        self.R_c = np.asarray(prof.cord_radius(z), dtype=float)
        self.A0 = math.pi * (self.R_d ** 2 - self.R_c ** 2)
        dura, poro = problem.subsolvers.get("dura"), problem.subsolvers.get("poroelastic")
        self.dura, self.poro = dura, poro
        self._dura_w = None
        if dura is not None:   # global bracketing nodes in z: (local node, weight) per level
            n = dura.n_owned
            zs = dura.node_coordinates[:n, 1]
            all_z = np.concatenate(self.comm.allgather(zs))
            owner = np.concatenate([np.full(len(a), r) for r, a in
                                    enumerate(self.comm.allgather(zs))])
            offset = np.cumsum([0] + [len(a) for a in self.comm.allgather(zs)])
            self._dura_w = []
            for zl in z:
                order = np.argsort(np.abs(all_z - zl))
                i, j = order[0], next(k for k in order[1:] if abs(all_z[k] - all_z[order[0]]) > 1e-12)
                lo, hi = (i, j) if all_z[i] <= all_z[j] else (j, i)
                w_hi = float(np.clip((zl - all_z[lo]) / (all_z[hi] - all_z[lo]), 0.0, 1.0))
                mine = [(int(k - offset[self.comm.rank]), w) for k, w in ((lo, 1 - w_hi), (hi, w_hi))
                        if owner[k] == self.comm.rank]
                self._dura_w.append(mine)
        self._cord = None
        if poro is not None:
            pts = np.zeros((len(z), 3))
            pts[:, 0] = np.maximum(self.R_c - self.EPS, 0.0)
            pts[:, 1] = z
            cells = compat.colliding_cells(poro.mesh, pts)
            mine = cells >= 0
            claims = self.comm.allgather(mine)
            for rank in range(self.comm.rank):
                mine &= ~claims[rank]
            mine &= self.R_c > 0   # L3: below the truncated cord
            self._cord = (pts[mine], cells[mine], np.flatnonzero(mine))
            self._d = dolfinx.fem.Function(poro.V_d)
            self._compat = compat

    def radial(self) -> tuple[np.ndarray, np.ndarray]:
        """(dura, cord surface) radial displacements [m] at the levels."""
        ud = np.zeros(len(self.levels))
        if self._dura_w is not None:
            arr = self.dura.d.x.array.reshape(-1, self.dura.bs)
            for k, entries in enumerate(self._dura_w):
                ud[k] = sum(w * arr[i, 0] for i, w in entries)
            ud = self.comm.allreduce(ud, op=MPI.SUM)
        uc = np.zeros(len(self.levels))
        if self._cord is not None:
            pts, cells, idx = self._cord
            self._compat.sub_values(self.poro.solution, self.poro.map_d, self._d)
            if len(cells):
                uc[idx] = self._d.eval(pts, cells)[:, 0]
            uc = self.comm.allreduce(uc, op=MPI.SUM)
        return ud, uc

    def quantities(self) -> dict:
        ud, uc = self.radial()
        area = math.pi * ((self.R_d + ud) ** 2 - (self.R_c + uc) ** 2)
        out = {}
        for k, lv in enumerate(self.levels):
            out[f"sections.dura_radial_{lv}"] = ud[k]
            out[f"sections.cord_radial_{lv}"] = uc[k]
            out[f"sections.sas_area_{lv}"] = area[k]
        return out


# ------------------------------------------------------------ periodicity
def cycle_change(series: dict, names, n_per_cycle: int) -> dict:
    """Relative change of each quantity between the last two whole cycles
    (module docstring); nan where fewer than two cycles are recorded."""
    out = {}
    for k in names:
        q = np.asarray(series.get(k, []), dtype=float)
        if q.size < 2 * n_per_cycle:
            out[k] = math.nan
            continue
        last, prev = q[-n_per_cycle:], q[-2 * n_per_cycle:-n_per_cycle]
        scale = float(np.ptp(last)) or max(float(np.abs(last).max()), 1e-300)
        out[k] = float(np.abs(last - prev).max()) / scale
    return out


# ------------------------------------------------------------------- run
def _versions() -> dict:
    import platform
    import subprocess
    import dolfinx
    import petsc4py
    out = {"python": platform.python_version(), "dolfinx": dolfinx.__version__,
           "petsc4py": petsc4py.__version__}
    try:
        out["git"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True, cwd=Path(__file__).parent, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def periodic_state(directory: Path) -> dict:
    """The protocol's numbers of the periodic state in the physiological run
    directory ``directory`` (its checkpoint's manifest, ``"periodic
    state"``): time, cycles, periodic, valve threshold, ICP baseline.
    CheckpointError if its last checkpoint is not marked as one."""
    manifest = ckpt.read_manifest(Path(directory))
    state = manifest.get(PERIODIC_STATE)
    if state is None or state.get("step") != manifest["step"]:
        raise ckpt.CheckpointError(
            f"the checkpoint in {directory}/ (step {manifest['step']}) is not a periodic state: "
            "a physiological run (protocol.kind = 'physiological') marks its last checkpoint "
            "as one when it ends")
    return state


def time_loop_config(cfg: dict) -> dict:
    """The config the time loop runs for ``cfg``'s protocol (checked before
    any meshing): an injection's valve threshold ``nan`` becomes the periodic
    state's measured one (so the run's checkpoints hold it and a resume
    compares it)."""
    if cfg["solver"]["placement"] != "shared":
        raise ConfigError("protocol runs take solver.placement = 'shared' (the protocol's "
                          "periodicity check and report run on every process)")
    if cfg["protocol"]["kind"] != "injection" or not math.isnan(cfg["parameters"]["absorption_threshold"]):
        return cfg
    threshold = float(periodic_state(Path(cfg["protocol"]["initial_state"]))["absorption_threshold"])
    cfg = copy.deepcopy(cfg)
    cfg["parameters"]["absorption_threshold"] = threshold
    if cfg.get("_raw") is not None:   # what the user gave, as the checkpoint stores it
        cfg["_raw"].setdefault("parameters", {})["absorption_threshold"] = threshold
    return cfg


def _series_so_far(outdir: Path, first: int, times: list, comm) -> list[dict]:
    """A resumed run's rows of steps < ``first`` from its ``quantities.csv``
    (flushed every step, unlike series.h5), their times exact (``times``)."""
    rows = None
    if comm.rank == 0:
        import csv
        with open(outdir / "quantities.csv", newline="") as f:
            rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)
                    if int(r["step"]) < first]
        for r in rows:
            r["time"] = times[int(r["step"])]
    return comm.bcast(rows, root=0)


def run(cfg: dict, scene, bundle=None, progress: bool = True, *, resume: bool = False) -> int:
    """Run ``cfg``'s protocol (physiological or injection) on the time loop
    (:func:`partitioned.timeloop.run`); ``resume``: continue it from the last
    checkpoint in ``output.directory`` (bit for bit). Returns 0."""
    comm = MPI.COMM_WORLD
    cfg = time_loop_config(cfg)
    pro, tcfg = cfg["protocol"], cfg["time"]
    kind = pro["kind"]
    outdir = Path(cfg["output"]["directory"])
    start = periodic_state(Path(pro["initial_state"])) if kind == "injection" else None
    first = 0
    if resume:
        manifest = ckpt.read_manifest(outdir)
        first = manifest["step"]
        ended = manifest.get(PERIODIC_STATE)
        if kind == "physiological" and ended and ended["periodic"] and ended["step"] == first:
            raise ConfigError(f"the physiological run in {outdir}/ ended periodic after step "
                              f"{first}: nothing to resume")
    bundle = bundle if bundle is not None else build_mesh_of(cfg)
    dt, period = tcfg["dt"], tcfg["cycle_period"]
    n_cycle = int(round(period / dt))
    times = timeloop.steps_of(cfg)
    # the whole series is rewritten per flush: every cycle, at most ~100 times a run
    series = SeriesWriter(outdir / "series.h5", comm,
                          flush_every=n_cycle * max(1, len(times) // (100 * n_cycle)))
    monitored = list(pro["monitored"])
    changes = []
    for row in (_series_so_far(outdir, first, times, comm) if resume else []):
        series.append(row)   # and the periodicity record of its cycles, as the run made it
        if kind == "physiological" and (int(row["step"]) + 1) % n_cycle == 0:
            changes += _cycle_changes(series, monitored, int(row["step"]) + 1, n_cycle, comm)
    extras_time = [0.0]   # [s] blood inflow and cross-sections, this session

    def extra_quantities(problem):
        sections = (LevelSections(problem, bundle) if bundle.generator == "cns"
                    and cfg["geometry"]["mode"] == "axisymmetric" else None)

        def quantities(t):
            c = _time.perf_counter()
            out = {"blood_inflow": float(blood_inflow(t, period))}
            if sections is not None:
                out.update(sections.quantities())
            extras_time[0] += _time.perf_counter() - c
            return out
        return quantities

    def on_step(k, t, row):
        series.append(row)
        if kind != "physiological" or (k + 1) % n_cycle:
            return False
        cycle = (k + 1) // n_cycle
        change = _cycle_changes(series, monitored, k + 1, n_cycle, comm)
        changes.extend(change)
        worst = max(change[0][q] for q in monitored) if change else math.inf
        if cycle >= pro["min_cycles"] and worst < tcfg["periodicity_tolerance"]:
            return (f"periodic: cycle {cycle} changed every protocol.monitored quantity by less "
                    f"than time.periodicity_tolerance = {tcfg['periodicity_tolerance']:g}")
        return False

    def on_end(problem, outcome):
        series.close()
        return _report(cfg, problem, bundle, outcome, series, changes, start, n_cycle,
                       extras_time[0])

    timeloop.run(cfg, scene, bundle, progress, resume=resume,
                 initial_state=pro["initial_state"] if kind == "injection" and not resume else None,
                 on_step=on_step, on_end=on_end, extra_quantities=extra_quantities)
    if comm.rank == 0:
        print(f"report: {outdir}/report.md, summary.json, series.h5, *.png")
    return 0


def _cycle_changes(series: SeriesWriter, monitored: list, steps: int, n_cycle: int, comm) -> list:
    """``[{"cycle": c, quantity: change}]`` after the cycle ending with
    ``steps`` recorded steps (:func:`cycle_change`); empty for the first
    cycle. ValueError naming a monitored quantity that is not recorded."""
    cycle = steps // n_cycle
    change = comm.bcast(cycle_change(series.data, monitored, n_cycle)
                        if comm.rank == 0 else None, root=0)
    if cycle < 2:
        return []
    bad = [q for q in monitored if q not in change or math.isnan(change[q])]
    if bad:
        raise ValueError(f"protocol.monitored: no recorded quantity {bad[0]!r}")
    return [{"cycle": cycle, **change}]


def _report(cfg, problem, bundle, outcome, series, changes, start, n_cycle, extras_time) -> dict:
    """The protocol's analysis, figures and ``report.md`` after the time loop
    (every rank; rank 0 writes), the periodic state marked in the manifest;
    returns what the time loop's summary adds (``results`` and the run's
    description)."""
    comm = MPI.COMM_WORLD
    pro, tcfg = cfg["protocol"], cfg["time"]
    kind, outdir = pro["kind"], Path(cfg["output"]["directory"])
    status, steps = outcome["status"], outcome["steps"]
    info = {"scene": cfg["scene"]["name"], "protocol": kind, "solver": cfg["solver"]["kind"],
            "versions": _versions(),
            "mesh": {"cells": int(bundle.mesh.topology.index_map(bundle.mesh.topology.dim).size_global),
                     "dofs": {n: int(s.W.dofmap.index_map.size_global * s.W.dofmap.index_map_bs)
                              for n, s in problem.subsolvers.items()},
                     "processes": comm.size},
            "modelling choices": {k: cfg["physics"][k] for k in
                                  ("winkler_brain_stem", "winkler_spinal", "trabecular_cisterns")}
            | {k: v for k, v in cfg["geometry"]["options"].items() if k == "cisterns"}}
    if start is not None:
        info["initial state"] = {"file": pro["initial_state"], **start}
        info["valve threshold p_th [Pa]"] = cfg["parameters"]["absorption_threshold"]
    # per step of this session [ms]: the solve, the quantities (with the
    # protocol's own), the rest (outputs, checkpoints)
    n = max(len(steps), 1)
    wall = outcome["time loop [s]"]
    solve = sum(r.solve_time for r in steps)
    quantities = sum(r.quantities_time for r in steps) + extras_time
    setup = outcome["interface Jacobian set-up [s]"]
    its = series.data.get("iterations", []) if comm.rank == 0 else []
    info.update({"build [s]": outcome["build [s]"], "status": status,
                 "steps done": outcome["steps done"], "time loop [s]": wall,
                 "per step [ms]": {"solve": 1e3 * solve / n, "quantities": 1e3 * quantities / n,
                                   "output": 1e3 * (wall - solve - quantities) / n,
                                   "all": 1e3 * wall / n},
                 "mean iterations per step": float(np.mean(its)) if len(its) else math.nan,
                 "max iterations per step": int(max(its)) if len(its) else 0})
    if setup:
        info["interface Jacobian set-up [s]"] = setup
        info["solve per step without the set-up [ms]"] = 1e3 * (solve - setup) / n
    data = series.arrays() if comm.rank == 0 else None
    results = None
    if comm.rank == 0 and outcome["steps done"]:
        try:
            if kind == "physiological":
                results = analyse_physiological(data, cfg, n_cycle)
                tol = tcfg["periodicity_tolerance"]
                results["periodicity"] = {
                    "cycles": outcome["steps done"] // n_cycle, "tolerance": tol,
                    "periodic": bool(changes) and max(changes[-1][q] for q in pro["monitored"]) < tol,
                    "change per cycle": changes}
            else:
                results = analyse_injection(data, cfg, n_cycle, start, control_series(cfg))
        except Exception as exc:  # noqa: BLE001 (the run's data stay; say why there is no report)
            info["analysis error"] = f"{type(exc).__name__}: {exc}"
    results = comm.bcast(results, root=0)
    ended = status == "completed" or status.startswith("stopped")
    if kind == "physiological" and ended and results is not None:
        state = {"step": outcome["steps done"], "time": float(problem.time), "cycle_period": tcfg["cycle_period"],
                 "dt": tcfg["dt"], "cycles": outcome["steps done"] // n_cycle,
                 "periodic": bool(results["periodicity"]["periodic"]),
                 "absorption_threshold": results["valve threshold p_th [Pa]"],
                 "icp_max": results["icp"]["max [Pa]"], "icp_min": results["icp"]["min [Pa]"],
                 "icp_mean": results["icp"]["mean [Pa]"],
                 "icp_envelope_mean": results["icp"]["envelope mean [Pa]"],
                 "fm_pressure_envelope_mean": results["fm pressure envelope mean [Pa]"]}
        ckpt.annotate(outdir, PERIODIC_STATE, json.loads(json.dumps(state, default=json_value)), comm)
        info["checkpoint"] = f"{outdir}/{ckpt.MANIFEST} (the periodic state: protocol.initial_state = {str(outdir)!r})"
    if comm.rank == 0:
        write_report(outdir, cfg, info, results, data, n_cycle)
    return {**info, "results": results}


def rewrite_report(cfg: dict) -> dict:
    """Re-analyse a finished (or stopped) run from its ``series.h5`` and
    ``summary.json``: new figures, summary.json and report.md, no solve."""
    outdir = Path(cfg["output"]["directory"])
    info = json.loads((outdir / "summary.json").read_text())
    old = info.pop("results", None) or {}
    data = read_series(outdir)
    n = int(round(cfg["time"]["cycle_period"] / cfg["time"]["dt"]))
    if info["protocol"] == "physiological":
        results = analyse_physiological(data, cfg, n)
        results["periodicity"] = old.get("periodicity", {})
    else:
        start = dict(info.get("initial state") or {})
        where = Path(start.get("file", cfg["protocol"]["initial_state"]))
        if (where / ckpt.MANIFEST).is_file():   # its numbers as they are now
            start.update(periodic_state(where))
        results = analyse_injection(data, cfg, n, start, control_series(cfg))
    write_report(outdir, cfg, info, results, data, n)
    write_summary(outdir, {**info, "results": results})
    return results
