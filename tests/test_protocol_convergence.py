"""The protocol refined in space and in time apart
(partitioned/experiments/protocol_convergence.py): the plan of runs, the
decision to keep, resume or start each one, and the tables, on the shipped
protocol configs and on run directories written here (no meshing)."""
import json
import math
from pathlib import Path

import pytest

from partitioned import checkpoint as ckpt
from partitioned.config import ConfigError, step_count
from partitioned.experiments import protocol_convergence as pc
from partitioned.experiments.physiology import PERIODIC_STATE, time_loop_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PHYS = CONFIGS / "cns_physiological.toml"
CONTROL = CONFIGS / "cns_injection_control.toml"
INJECTIONS = (CONFIGS / "cns_injection_1ml.toml", CONFIGS / "cns_injection_5ml.toml")


def _plan(tmp_path, **kw):
    return pc.plan(PHYS, CONTROL, INJECTIONS, output=tmp_path, **kw)


def test_plan_of_the_shipped_protocol(tmp_path):
    outdir, runs = _plan(tmp_path)
    assert outdir == tmp_path
    assert [r.set for r in runs[::4]] == list(pc.SETS)          # 4 runs per set, in order
    by = {(r.set, r.kind, r.name): r for r in runs}
    assert len(by) == 20
    for s, (shift, divisor) in pc.SETS.items():
        names = [r.name for r in runs if r.set == s]
        assert names == ["cns_physiological", "cns_injection_control", "cns_injection_1ml",
                         "cns_injection_5ml"]   # the control before the injections read it
        phys = by[(s, "physiological", "cns_physiological")]
        assert phys.cfg["geometry"]["refinement"] == shift
        assert phys.cfg["time"]["dt"] == 0.0125 / divisor
        assert phys.cfg["output"]["field_interval"] == 0
        for r in runs:
            if r.set == s and r.kind != "physiological":
                assert Path(r.cfg["protocol"]["initial_state"]) == phys.directory
                assert r.cfg["time"]["end_time"] == 61.0   # the 60 s injection's end + one cycle
                assert r.cfg["time"]["dt"] == phys.cfg["time"]["dt"]
        inj = by[(s, "injection", "cns_injection_5ml")]
        assert Path(inj.cfg["protocol"]["control"]) == tmp_path / s / "cns_injection_control"
    _, space = _plan(tmp_path, only="space")
    assert {r.set for r in space} == set(pc.DIRECTIONS["space"])


def test_plan_refuses_what_it_cannot_run(tmp_path):
    with pytest.raises(ConfigError, match="not 'physiological'"):
        pc.plan(CONTROL, output=tmp_path)
    with pytest.raises(ConfigError, match="give --control"):
        pc.plan(PHYS, injections=INJECTIONS, output=tmp_path)
    with pytest.raises(ConfigError, match="given as an injection but injects 0 mL"):
        pc.plan(PHYS, CONTROL, (CONTROL,), output=tmp_path)
    with pytest.raises(ConfigError, match="given as the control but injects 5 mL"):
        pc.plan(PHYS, INJECTIONS[1], (), output=tmp_path)
    with pytest.raises(ConfigError, match="not a whole number of steps"):
        pc.plan(PHYS, CONTROL, INJECTIONS, output=tmp_path, end_time=61.001)


def test_table_recovers_known_orders():
    """Values built from q = 10 + C h^p: space first order with C = 2 (h = 2,
    1, 1/2), time second order with C = 0.1 (k = 1, 1/2, 1/4). The table must
    give p, q_R = 10 and the default's error, which are known exactly here
    (1e-9: a few roundings of numbers of order 10)."""
    space = {"mesh-1": 14.0, "default": 12.0, "mesh+1": 11.0}   # 10 + 2 h, h = 2, 1, 1/2
    time = {"default": 12.1, "dt_2": 12.025, "dt_4": 12.00625}   # 12 + 0.1 k^2, k = 1, 1/2, 1/4
    values = {s: {"space only": ("Pa", space.get(s, 12.0)), "time only": ("Pa", time.get(s, 12.1))}
              for s in pc.SETS}
    rows = {e["quantity"]: e for e in pc.table(values)}
    sp = rows["space only"]["space"]
    assert sp["order"] == pytest.approx(1.0, abs=1e-9)
    assert sp["richardson"] == pytest.approx(10.0, abs=1e-9)
    assert sp["uncertainty"] == pytest.approx(0.2, abs=1e-9)     # |12 - 10| / 10
    assert math.isnan(rows["space only"]["time"]["order"])       # no change in time: no order
    tm = rows["time only"]["time"]
    assert tm["order"] == pytest.approx(2.0, abs=1e-9)
    assert tm["richardson"] == pytest.approx(12.0, abs=1e-9)
    assert tm["uncertainty"] == pytest.approx(0.1 / 12.0, abs=1e-9)
    assert rows["space only"]["dominated by"] == "space"
    assert rows["time only"]["dominated by"] == "time"


def _fake_run(run, step, results, periodic=True):
    """A finished (or not) run's checkpoint manifest and summary, as the
    time loop writes them, without a state file (state() reads the manifest):
    a restart's config holds the valve threshold of its set's periodic state."""
    run.directory.mkdir(parents=True, exist_ok=True)
    cfg = run.cfg if run.kind == "physiological" else time_loop_config(run.cfg)
    manifest = {"format": ckpt.FORMAT, "step": step, "time": 0.0, "file": "none.h5",
                "sha256": "", "bytes": 0, "processes": 1,
                "config": json.loads(json.dumps(ckpt.storable_config(cfg), default=str))}
    if run.kind == "physiological" and periodic:
        manifest[PERIODIC_STATE] = {"step": step, "periodic": True, "absorption_threshold": 1040.0}
    (run.directory / ckpt.MANIFEST).write_text(json.dumps(manifest))
    (run.directory / "summary.json").write_text(json.dumps({"results": results}))


def test_state_keeps_resumes_and_refuses(tmp_path):
    outdir, runs = _plan(tmp_path)
    phys, control = runs[0], runs[1]
    assert pc.state(phys) == "new"
    _fake_run(phys, 720, {}, periodic=False)
    assert pc.state(phys) == "resume"
    _fake_run(phys, 720, {})
    assert pc.state(phys) == "done"
    _fake_run(control, 100, {})
    assert pc.state(control) == "resume"
    resume = pc.command(control, "resume")
    assert resume[resume.index("--resume") + 1] == str(control.directory)
    assert [resume[i + 1] for i, a in enumerate(resume) if a == "--set"] == [
        "output.field_interval=0", "time.end_time=61.0"]   # what a resume may change
    _fake_run(control, 4880, {})   # 61 s of 12.5 ms
    assert pc.state(control) == "done"
    other = pc.plan(PHYS, CONTROL, INJECTIONS, output=tmp_path, overrides=["time.dt=0.01"])[1][1]
    with pytest.raises(ckpt.CheckpointError, match="holds another run.*time.dt"):
        pc.state(other)


def test_report_from_finished_runs(tmp_path):
    """Every quantity of every finished run reaches the tables; a set whose
    runs are missing shows as not run."""
    outdir, runs = _plan(tmp_path)
    for r in runs:
        if r.set == "dt_4":
            continue   # not run yet
        scale = {"mesh-1": 1.04, "default": 1.02, "mesh+1": 1.01, "dt_2": 1.015}[r.set]
        if r.kind == "physiological":
            res = {"icp": {"amplitude [Pa]": 650.0 * scale},
                   "stroke volume [mL]": {"foramen_magnum": 0.3 * scale, "C2": 0.33 * scale},
                   "stroke volume / blood stroke volume": {"foramen_magnum": 0.25 * scale},
                   "pulse wave": {"pws [m/s]": 8.0 * scale},
                   "pulse wave, first-harmonic phase": {"pws [m/s]": 100.0 * scale},
                   "cord": {"C2": {"peak craniocaudal displacement from cycle start [mm]": 0.002,
                                   "peak-to-peak displacement [mm]": 0.002 * scale}}}
            _fake_run(r, 720, res)
        else:
            _fake_run(r, step_count(r.cfg), {pc.RISE: 160.0 * scale} if r.kind == "injection" else {})
    pc.write(outdir, runs)
    report = (outdir / "report.md").read_text()
    for label, _, _ in pc.QUANTITIES:
        assert f"| {label} |" in report
    assert "| ICP rise, cns_injection_5ml | Pa | 166.4 / 163.2 / 161.6 | 1, 160, **2.00%** |" in report
    assert "Runs not finished: dt_4/cns_physiological" in report
    rows = list((outdir / "convergence.csv").read_text().splitlines())
    assert len(rows) == 1 + 5 * (len(pc.QUANTITIES) + 2)
    summary = json.loads((outdir / "summary.json").read_text())
    assert summary["runs"]["dt_4/cns_injection_1ml"] == "new"
    assert (outdir / "convergence.png").stat().st_size > 0


@pytest.mark.fem
@pytest.mark.slow
def test_the_study_runs_resumes_and_keeps(tmp_path, capsys):
    """The real thing on the coarsest cns mesh, in time only (3 physiological
    runs of 20, 40 and 80 steps a cycle): two cycles each (never periodic at a
    tolerance of 1e-12), then, with three cycles allowed, each run is resumed,
    not started again, and a third call finds every run done and launches
    nothing."""
    from partitioned import cli
    argv = ["convergence", str(PHYS), "--only", "time", "--output", str(tmp_path),
            "--set", "geometry.refinement=-2", "--set", "time.dt=0.05",
            "--set", "time.periodicity_tolerance=1e-12"]
    assert cli.main([*argv, "--set", "protocol.max_cycles=2"]) == 0
    out = capsys.readouterr().out
    assert out.count(": new run") == 3
    assert cli.main([*argv, "--set", "protocol.max_cycles=3"]) == 0
    out = capsys.readouterr().out
    assert out.count(": resume run") == 3 and ": new run" not in out
    for s in pc.DIRECTIONS["time"]:
        summary = json.loads((tmp_path / s / "cns_physiological" / "summary.json").read_text())
        assert summary["results"]["periodicity"]["cycles"] == 3
        assert [a["from step"] for a in summary["attempts"]] == [0, 40 * pc.SETS[s][1]]
    assert cli.main([*argv, "--set", "protocol.max_cycles=3"]) == 0
    assert " run (log " not in capsys.readouterr().out
    report = (tmp_path / "report.md").read_text()
    assert "Runs not finished: none" in report
    row = next(line for line in report.splitlines() if line.startswith("| ICP amplitude |"))
    assert "–" not in row.split("|")[5]   # the three time levels all have a value
