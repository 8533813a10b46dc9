"""The seed's protocol refined in space and in time apart: how converged each
of its numbers is, and which of mesh or Δt a user should refine.

Five sets of protocol runs (docs/model.md §6.4): the scene's mesh level r
and time step Δt (the default, shared by both directions), mesh levels
r − 1 and r + 1 at Δt (space), and Δt/2, Δt/4 on level r (time). Each set
is the physiological run to its periodic state, then the control and every
injection restarted from it (the rise taken against that set's control), as
``partitioned run`` runs them: one subprocess per run, each in its own
directory ``OUTPUT/<set>/<scene name>/``. A run that has finished is kept, one
with a checkpoint is resumed, so the study continues where an interrupted one
stopped; one whose checkpointed configuration is not the one planned is
refused before anything runs. The tables are rewritten after every run.

Per quantity (:data:`QUANTITIES`) and direction: the three values, the
observed order p and Richardson estimate q_R
(:func:`partitioned.experiments.study_quantities.observed_order`, refinement
ratio 2) and the uncertainty of the default, ``|q_default - q_R| / |q_R|``.
Without an observed order (differences of changing sign), or with one outside
:data:`ASYMPTOTIC_ORDERS`, there is no Richardson estimate; the table then
gives how far the default lies from the finest level, which is what
refinement has shown and no bound.

Outputs: ``convergence.csv`` (set, quantity, unit, value), ``report.md``,
``summary.json`` and ``convergence.png``. Fields are not written
(``output.field_interval = 0``): every number comes from the quantities.
"""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from partitioned import checkpoint as ckpt
from partitioned.config import ConfigError, load_config, step_count
from partitioned.outputs import write_summary
from partitioned.experiments.physiology import PERIODIC_STATE, time_loop_config
from partitioned.experiments.study_quantities import observed_order

#: set name -> (mesh levels added to the scene's, divisor of its Δt)
SETS = {"mesh-1": (-1, 1), "default": (0, 1), "mesh+1": (1, 1), "dt_2": (0, 2), "dt_4": (0, 4)}
#: direction -> its three sets, coarse to fine
DIRECTIONS = {"space": ("mesh-1", "default", "mesh+1"), "time": ("default", "dt_2", "dt_4")}

#: the physiological run's numbers: (label, unit, path into its summary's ``results``)
QUANTITIES = (
    ("ICP amplitude", "Pa", ("icp", "amplitude [Pa]")),
    ("FM stroke volume", "mL", ("stroke volume [mL]", "foramen_magnum")),
    ("C2 stroke volume", "mL", ("stroke volume [mL]", "C2")),
    ("FM stroke volume / blood's", "-", ("stroke volume / blood stroke volume", "foramen_magnum")),
    ("PWS, peak-time fit over the nine levels", "m/s", ("pulse wave", "pws [m/s]")),
    ("PWS, first-harmonic phase fit over the nine levels", "m/s",
     ("pulse wave, first-harmonic phase", "pws [m/s]")),
    ("cord C2 peak craniocaudal displacement", "mm",
     ("cord", "C2", "peak craniocaudal displacement from cycle start [mm]")),
    ("cord C2 peak-to-peak displacement", "mm", ("cord", "C2", "peak-to-peak displacement [mm]")),
    # where in the waveform the time step matters: the closed canal's resonance
    *((f"C2 flow, harmonic {k} ({k} Hz at a 1 s cycle)", "mL/s", ("flow harmonics [mL/s]", "C2", k - 1))
      for k in (1, 2, 3, 4)),
)
RISE = "ICP rise at the end of the injection vs control [Pa]"
#: observed orders taken as asymptotic. Backward Euler is first order in dt and
#: the elements at most third order in h for these quantities; an order below
#: 0.5 means the differences hardly shrink (Richardson would extrapolate far
#: beyond the data), one above 4 that they shrink by chance (a sign change near)
ASYMPTOTIC_ORDERS = (0.5, 4.0)


@dataclass
class Run:
    """One protocol run of the study: its set, config and directory."""
    set: str
    name: str            # the scene's name
    kind: str            # physiological, control or injection
    config: Path
    overrides: list = field(default_factory=list)
    directory: Path = Path()
    cfg: dict = field(default_factory=dict, repr=False)


def plan(physiological, control=None, injections=(), overrides=(), output=None,
         end_time: float | None = None, only: str | None = None) -> tuple[Path, list[Run]]:
    """(output directory, the runs in the order they must run), every config
    loaded and checked: ConfigError before anything runs. ``end_time`` [s]:
    the injections' and the control's end (default: one cycle after the
    latest injection's end, where the rise is read)."""
    if injections and control is None:
        raise ConfigError("convergence: the injections' rises are taken against a control run: "
                          "give --control")
    base = load_config(physiological, overrides)
    if base["protocol"]["kind"] != "physiological":
        raise ConfigError(f"convergence: {physiological} has protocol.kind = "
                          f"{base['protocol']['kind']!r}, not 'physiological'")
    restarts = ([("control", control)] if control else []) + [("injection", c) for c in injections]
    loaded = [(kind, path, load_config(path, overrides)) for kind, path in restarts]
    for kind, path, cfg in loaded:
        if cfg["protocol"]["kind"] != "injection":
            raise ConfigError(f"convergence: {path} has protocol.kind = "
                              f"{cfg['protocol']['kind']!r}, not 'injection'")
        volume = cfg["parameters"]["injection_volume"] if cfg["physics"]["injection"] else 0.0
        if (kind == "control") != (volume == 0):
            raise ConfigError(f"convergence: {path} is given as "
                              f"{'the control' if kind == 'control' else 'an injection'} but "
                              f"injects {volume * 1e6:g} mL (parameters.injection_volume)")
    if end_time is None and loaded:
        par = [cfg["parameters"] for kind, _, cfg in loaded if kind == "injection"]
        period = base["time"]["cycle_period"]
        end_time = period * (math.ceil(max((p["injection_start"] + p["injection_duration"]
                                            for p in par), default=0.0) / period) + 1)
    if end_time is not None and end_time <= 0:
        raise ConfigError(f"convergence: --end-time = {end_time:g} s must be > 0")
    outdir = Path(output or Path(base["output"]["directory"]) / "convergence")
    names = set(DIRECTIONS[only]) if only else set(SETS)
    runs = []
    for s in (n for n in SETS if n in names):
        shift, divisor = SETS[s]
        level = [f"geometry.refinement={base['geometry']['refinement'] + shift}",
                 f"time.dt={base['time']['dt'] / divisor!r}", "output.field_interval=0"]
        phys = outdir / s / base["scene"]["name"]
        runs.append(_run(s, "physiological", physiological, [*overrides, *level], phys))
        # every restart names the set's control, the control too (its rise
        # against itself is zero: the reading checked)
        ctrl = outdir / s / loaded[0][2]["scene"]["name"] if loaded else None
        for kind, path, cfg in loaded:
            extra = [f"protocol.initial_state={phys}", f"protocol.control={ctrl}",
                     *([f"time.end_time={end_time!r}"] if end_time is not None else [])]
            runs.append(_run(s, kind, path, [*overrides, *level, *extra],
                             outdir / s / cfg["scene"]["name"]))
    return outdir, runs


def _run(set_name, kind, config, overrides, directory) -> Run:
    cfg = load_config(config, [*overrides, f"output.directory={directory}"])
    step_count(cfg)   # Δt/4 must still divide the run into whole steps
    return Run(set_name, cfg["scene"]["name"], kind, Path(config), list(overrides),
               Path(directory), cfg)


def _paths_resolved(cfg: dict) -> dict:
    """``cfg`` with the protocol's directories resolved, so a run whose
    initial state was named through another path (a link) compares equal."""
    out = json.loads(json.dumps(cfg, default=str))
    for key in ("initial_state", "control"):
        if out["protocol"].get(key):
            out["protocol"][key] = str(Path(out["protocol"][key]).resolve())
    return out


def state(run: Run) -> str:
    """``"done"``, ``"resume"`` or ``"new"``; CheckpointError if the directory
    holds a run of another configuration (the differing keys named)."""
    if not (run.directory / ckpt.MANIFEST).exists():
        return "new"
    manifest = ckpt.read_manifest(run.directory)
    # an injection runs with the valve threshold of its periodic state (which
    # exists: the run started from it)
    planned = run.cfg if run.kind == "physiological" else time_loop_config(run.cfg)
    diffs = ckpt.config_differences(_paths_resolved(manifest["config"]), _paths_resolved(planned))
    if diffs:
        raise ckpt.CheckpointError(f"convergence: {run.directory}/ holds another run than the "
                                   f"one planned: {'; '.join(diffs)}; move it away or choose "
                                   "another --output")
    last = manifest["step"] >= step_count(run.cfg)   # physiological: max_cycles cycles
    if run.kind == "physiological":   # ended, and periodic or out of cycles
        ended = manifest.get(PERIODIC_STATE)
        return ("done" if ended and ended.get("step") == manifest["step"]
                and (ended.get("periodic") or last) else "resume")
    return "done" if last else "resume"


def state_or_none(run: Run) -> str | None:
    """:func:`state`, or None where the directory holds another run."""
    try:
        return state(run)
    except ckpt.CheckpointError:
        return None


def command(run: Run, how: str, processes: int = 1) -> list[str]:
    """The ``partitioned run`` command of ``run`` (``how``: new or resume)."""
    launch = ([sys.executable] if processes == 1 else
              ["mpirun", "-n", str(processes), sys.executable])
    sets = [a for o in run.overrides for a in ("--set", o)]
    if how == "resume":   # with the changes a resume may make (more cycles, a later end)
        return [*launch, "-m", "partitioned.cli", "run", "--resume", str(run.directory),
                *[a for o in run.overrides if o.startswith(ckpt.RESUMABLE_CHANGES)
                  for a in ("--set", o)]]
    return [*launch, "-m", "partitioned.cli", "run", str(run.config), *sets,
            "--set", f"output.directory={run.directory}"]


def run_all(outdir: Path, runs: list[Run], processes: int = 1, progress=print) -> int:
    """Run (or resume) every run not yet done, in order, rewriting the tables
    after each; returns the number of runs that failed (a failed
    physiological run skips its set's restarts)."""
    failed, broken_sets = 0, set()
    for r in runs:
        if r.set in broken_sets:
            continue
        how = state(r)
        if how != "done":
            r.directory.parent.mkdir(parents=True, exist_ok=True)
            progress(f"convergence: {r.set}/{r.name}: {how} run (log {r.directory}.log)")
            with open(f"{r.directory}.log", "a") as log:
                rc = subprocess.run(command(r, how, processes), stdout=log,
                                    stderr=subprocess.STDOUT).returncode
            if rc != 0 or state(r) != "done":
                failed += 1
                progress(f"convergence: {r.set}/{r.name} failed (exit {rc}): see {r.directory}.log")
                if r.kind != "injection":
                    broken_sets.add(r.set)
        write(outdir, runs)
    return failed


# ------------------------------------------------------------------ analysis
def _results(directory: Path) -> dict | None:
    try:
        return json.loads((directory / "summary.json").read_text())["results"]
    except (OSError, ValueError, KeyError):
        return None


def _dig(d, path):
    for k in path:   # dict keys, or an index into a list
        try:
            d = d[k]
        except (KeyError, IndexError, TypeError):
            return math.nan
    return float(d) if isinstance(d, (int, float)) else math.nan


def collect(runs: list[Run], states: list) -> dict[str, dict[str, tuple[str, float]]]:
    """set -> quantity label -> (unit, value) from the summaries of the runs
    whose ``states`` (:func:`state_or_none`) are done (nan for the others)."""
    values: dict = {}
    for r, st in zip(runs, states):
        res = _results(r.directory) if st == "done" else None
        row = values.setdefault(r.set, {})
        if r.kind == "physiological":
            for label, unit, path in QUANTITIES:
                row[label] = (unit, _dig(res, path) if res else math.nan)
        elif r.kind == "injection":
            row[f"ICP rise, {r.name}"] = ("Pa", _dig(res, (RISE,)) if res else math.nan)
    return values


def table(values: dict) -> list[dict]:
    """Per quantity: each direction's three values, observed order,
    Richardson estimate and the default's uncertainty (or, without an order,
    its distance to the finest level), and the direction that dominates."""
    labels = list(dict.fromkeys(q for row in values.values() for q in row))
    out = []
    for q in labels:
        entry = {"quantity": q, "unit": next(row[q][0] for row in values.values() if q in row)}
        at = values.get("default", {}).get(q, ("", math.nan))[1]
        entry["default"] = at
        for direction, sets in DIRECTIONS.items():
            vals = [values.get(s, {}).get(q, ("", math.nan))[1] for s in sets]
            p, rich = observed_order(*vals)
            if not ASYMPTOTIC_ORDERS[0] <= p <= ASYMPTOTIC_ORDERS[1]:
                rich = math.nan
            unc = abs(at - rich) / abs(rich) if math.isfinite(rich) and rich else math.nan
            spread = abs(at - vals[-1]) / abs(vals[-1]) if vals[-1] else math.nan
            entry[direction] = {"values": vals, "order": p, "richardson": rich,
                                "uncertainty": unc, "to finest": spread}
        u = {d: (entry[d]["uncertainty"] if math.isfinite(entry[d]["uncertainty"])
                 else entry[d]["to finest"]) for d in DIRECTIONS}
        entry["dominated by"] = (max(u, key=u.get) if all(math.isfinite(v) for v in u.values())
                                 else "")
        out.append(entry)
    return out


def _g(v, digits=4) -> str:
    return "–" if not math.isfinite(v) else f"{v:.{digits}g}"


def _direction_cell(d: dict) -> str:
    if math.isfinite(d["uncertainty"]):
        return f"{d['order']:.2g}, {_g(d['richardson'])}, **{d['uncertainty']:.2%}**"
    if not all(map(math.isfinite, d["values"])):
        return "not all levels run"
    p = d["order"]
    why = ("no order (differences change sign)" if not math.isfinite(p)
           else f"differences grow (p = {p:.2g})" if p < 0 else f"p = {p:.2g}, not asymptotic")
    return f"{why}; default vs finest {d['to finest']:.2%}"


def report_lines(rows: list[dict], runs: list[Run], states: list) -> list[str]:
    base = next(r for r in runs if r.set == "default" and r.kind == "physiological").cfg
    lines = [f"# {base['scene']['name']}: the protocol refined in space and in time apart", "",
             f"Default: mesh level {base['geometry']['refinement']}, Δt = {base['time']['dt']:g} s. "
             "Space: mesh levels −1 / 0 / +1 around it at that Δt; time: Δt, Δt/2, Δt/4 on its mesh. "
             "Each cell: p (observed order), q_R (Richardson), uncertainty of the default "
             "|q − q_R| / |q_R| (docs/model.md §6.4).", "",
             "| quantity | unit | space: mesh −1 / 0 / +1 | p, q_R, uncertainty | "
             "time: Δt / Δt/2 / Δt/4 | p, q_R, uncertainty | dominated by |",
             "|---|---|---|---|---|---|---|"]
    for e in rows:
        lines.append(f"| {e['quantity']} | {e['unit']} | "
                     + " / ".join(_g(v) for v in e["space"]["values"])
                     + f" | {_direction_cell(e['space'])} | "
                     + " / ".join(_g(v) for v in e["time"]["values"])
                     + f" | {_direction_cell(e['time'])} | {e['dominated by']} |")
    missing = [f"{r.set}/{r.name}" for r, st in zip(runs, states) if st != "done"]
    lines += ["", "Runs not finished: " + (", ".join(missing) if missing else "none"),
              "", "Figure: convergence.png"]
    return lines


def write(outdir: Path, runs: list[Run]):
    """convergence.csv, report.md, summary.json and convergence.png from the
    runs finished so far."""
    outdir.mkdir(parents=True, exist_ok=True)
    states = [state_or_none(r) for r in runs]
    values = collect(runs, states)
    with open(outdir / "convergence.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["set", "quantity", "unit", "value"])
        for s, row in values.items():
            for q, (unit, v) in row.items():
                w.writerow([s, q, unit, repr(v)])
    rows = table(values)
    (outdir / "report.md").write_text("\n".join(report_lines(rows, runs, states)) + "\n")
    write_summary(outdir, {"scene": f"{runs[0].name}: the protocol refined apart",
                           "sets": {s: {"refinement shift": v[0], "dt divisor": v[1]}
                                    for s, v in SETS.items()},
                           "runs": {f"{r.set}/{r.name}": st or "another run"
                                    for r, st in zip(runs, states)},
                           "results": {e["quantity"]: e for e in rows}})
    _figure(outdir / "convergence.png", rows)


def _figure(path: Path, rows: list[dict]):
    """Each quantity relative to its Richardson estimate (the finest level's
    value without one) against the refinement, space and time side by side."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for ax, (direction, sets) in zip(axes, DIRECTIONS.items()):
        for e in rows:
            d = e[direction]
            ref = d["richardson"] if math.isfinite(d["richardson"]) else d["values"][-1]
            if not ref or not math.isfinite(ref):
                continue
            ax.plot(range(3), [100 * (v / ref - 1) for v in d["values"]], "o-",
                    label=e["quantity"])
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xticks(range(3), ["mesh −1", "default", "mesh +1"] if direction == "space"
                      else ["Δt", "Δt/2", "Δt/4"])
        ax.set_title(f"{direction}: q / q_R − 1 (q_R: Richardson, else the finest)")
        ax.set_ylabel("%")
    handles = {l: h for ax in axes for h, l in zip(*ax.get_legend_handles_labels())}
    if handles:
        fig.legend(handles.values(), handles.keys(), fontsize=7, loc="lower center", ncol=3)
    fig.tight_layout(rect=(0, 0.16, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)
