"""Every failure a user can cause on the command line is one line on stderr
and a documented exit code (README.md, docs/outputs.md "How a run ends"),
and a bad input is refused before anything is meshed or written.

The inputs are refused by argument parsing or by config validation, so
most tests here build no mesh and call ``cli.main`` in-process; the two
coupling failures run the fluid-porous box for one step (``fem``)."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from partitioned import cli
from partitioned.experiments import stability, study, sweeps

ROOT = Path(__file__).resolve().parents[1]
CNS = str(ROOT / "configs" / "cns.toml")
SEGMENT = str(ROOT / "configs" / "spinal_segment.toml")
BOX = str(ROOT / "configs" / "fluid_porous_box.toml")


def _fails(capsys, argv, code, *fragments) -> str:
    """``partitioned ARGV`` returns ``code`` and prints exactly one line on
    stderr that holds every fragment."""
    from foundation.form_log import NOTICE
    assert cli.main(argv) == code
    # on a fresh machine the forms compile first: their one notice line is not the error's
    err = "".join(line for line in capsys.readouterr().err.splitlines(keepends=True)
                  if line.rstrip("\n") != NOTICE)
    assert err.endswith("\n") and err.count("\n") == 1, err
    for fragment in fragments:
        assert fragment in err, err
    return err


def _out(tmp_path):
    return ["--set", f"output.directory={str(tmp_path / 'results')!r}"]


BAD_VALUES = [
    (["compare", SEGMENT, "--steps", "0"], ["--steps", "must be >= 1, not 0"]),
    (["compare", SEGMENT, "--steps", "-2"], ["--steps", "must be >= 1, not -2"]),
    (["compare", SEGMENT, "--steps", "two"], ["--steps", "'two' is not an integer"]),
    (["compare", SEGMENT, "--steps", "100000"], ["--steps 100000: the scene has 80 steps"]),
    (["compare", SEGMENT, "--variants", "serial/constant:abc"], ["'serial/constant:abc'", "omega"]),
    (["compare", SEGMENT, "--variants", "diagonal/aitken"], ["'diagonal/aitken'", "serial, parallel"]),
    (["study", SEGMENT, "--strategies", "nosuchthing"], ["--strategies nosuchthing",
                                                         "no strategy name contains it"]),
    (["study", SEGMENT, "--workers", "0"], ["--workers", "must be >= 1, not 0"]),
    (["study", SEGMENT, "--tolerances", "1e-6", "-1"], ["--tolerances", "must be a number > 0"]),
    (["study", SEGMENT, "--budget", "0"], ["--budget", "must be a number > 0"]),
    (["study", SEGMENT, "--max-iterations", "0"], ["--max-iterations", "must be >= 1"]),
    (["study", SEGMENT, "--shard", "2/2"], ["--shard '2/2' is not I/N"]),
    (["study", SEGMENT, "--report-only"], ["--report-only", "holds no study"]),
    (["stability", SEGMENT, "--strategies", "iqn-ils", "bogus"], ["--strategies bogus"]),
    (["stability", SEGMENT, "--only", "nothing"], ["--only nothing", "dt [s]"]),
    (["stability", SEGMENT, "--steps", "0"], ["--steps", "must be >= 1"]),
    (["stability", SEGMENT, "--factors", "nan"], ["--factors", "must be a number > 0"]),
    (["verify", "--levels", "0"], ["--levels", "must be >= 1"]),
]


@pytest.mark.parametrize("argv, fragments", BAD_VALUES,
                         ids=[" ".join(a[:1] + a[2:]) for a, _ in BAD_VALUES])
def test_bad_command_line_values_are_refused_before_any_work(capsys, tmp_path, argv, fragments):
    """Exit code 2, one line naming the option and the value; nothing
    written (the output directory is not even created)."""
    _fails(capsys, argv + (_out(tmp_path) if argv[0] != "verify" else
                           ["--output", str(tmp_path / "results")]), 2, *fragments)
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("argv, fragments", [
    (["check", "/nonexistent/scene.toml"], ["no such config file: /nonexistent/scene.toml"]),
    (["run", CNS, "--bogus"], ["unrecognized arguments: --bogus"]),
    (["nosuchcommand"], ["invalid choice: 'nosuchcommand'"]),
    ([], ["required: command"]),
    (["check", CNS, "--set", "solver.kind"], ["expected section.key=value"]),
    (["check", CNS, "--set", "nosection.key=1"], ["unknown section [nosection]"]),
    (["check", CNS, "--set", "solver.relative_tolerance=-1e-8"], ["solver.relative_tolerance",
                                                                  "must be > 0"]),
    (["check", CNS, "--set", "time.dt=0"], ["time.dt", "must be > 0"]),
    (["check", CNS, "--set", "parameters.fluid_density=inf"], ["fluid_density = inf: must be finite"]),
    (["check", CNS, "--set", "solver.acceleration.type=newton"], ["'newton'"]),
    (["run", "--set", "time.cycles=2"], ["give a CONFIG to run, or --resume DIR"]),
    (["check", CNS, "--set", "solver.min_iterations=6", "--set", "solver.max_iterations=5"],
     ["solver.min_iterations = 6 > solver.max_iterations = 5"]),
])
def test_bad_configs_and_arguments_are_one_line(capsys, argv, fragments):
    _fails(capsys, argv, 2, *fragments)


def test_an_end_time_that_is_not_a_whole_number_of_steps_is_refused(capsys):
    """0.03 s of 0.0125 s steps ran 2 steps and ended at 0.025 s without a
    word; now it is refused with the two nearest end times."""
    _fails(capsys, ["check", CNS, "--set", "time.end_time=0.03"], 2, "time.end_time = 0.03 s",
           "2.4 steps", "0.025 (2 steps)", "0.0375 (3 steps)")
    _fails(capsys, ["check", CNS, "--set", "time.cycles=0.3", "--set", "time.dt=0.007"], 2,
           "time.cycles x time.cycle_period = 0.3 s", "0.294 (42 steps)", "0.301 (43 steps)")
    assert cli.main(["check", CNS, "--set", "time.end_time=0.0375"]) == 0   # 3 steps: fine


def test_a_config_that_is_not_a_text_file_is_refused(capsys, tmp_path):
    (tmp_path / "binary.toml").write_bytes(bytes(range(256)))
    _fails(capsys, ["check", str(tmp_path / "binary.toml")], 2, "binary.toml: cannot be read")
    _fails(capsys, ["check", str(tmp_path)], 2, "(it is a directory)")


def test_an_unwritable_output_directory_is_exit_code_3(capsys):
    _fails(capsys, ["mesh", CNS, "--output", "/proc/no/such/dir"], 3,
           "the output directory /proc/no/such/dir is not writable")


def test_resume_without_a_checkpoint_writes_nothing(capsys, tmp_path):
    """``run CONFIG --resume DIR`` where DIR holds no run: exit code 4 before
    any meshing (DIR is not created, no mesh is written into it)."""
    target = tmp_path / "elsewhere"
    _fails(capsys, ["run", CNS, "--resume", str(target)], 4, f"no checkpoint in {target}/")
    assert not target.exists()


@pytest.mark.parametrize("settings", [[], ["solver.coupling=loose", "solver.scheme=serial"]],
                         ids=["strong", "loose"])
def test_the_config_a_checkpoint_stores_validates_again(settings):
    """``run --resume DIR`` rebuilds the checkpointed run's config from its
    manifest: it must validate, and match the stored config. (The stored
    config itself holds every default, also of sections that do not apply to
    its coupling and that validation refuses when given, so the manifest
    keeps what the user gave as well.) A config changed after loading
    (as compare and study do) keeps only the stored config."""
    from partitioned.checkpoint import (config_differences, resumable_raw, stored_config,
                                        storable_config)
    from partitioned.config import load_config
    cfg = load_config(SEGMENT, settings + ["time.cycles=2"])
    manifest = json.loads(json.dumps({"config": storable_config(cfg), "raw": resumable_raw(cfg)}))
    assert manifest["raw"] is not None
    again = stored_config(manifest, ["time.cycles=3"])   # a change a resume may make
    assert config_differences(manifest["config"], again) == []
    assert again["time"]["cycles"] == 3
    cfg["solver"]["relative_tolerance"] = 1e-3
    assert resumable_raw(cfg) is None


def test_a_checkpoint_holding_only_the_geometry_overrides_still_matches():
    """Checkpoints written before the generators' dimensions were part of the
    schema store only the overrides of [geometry.dimensions] (the options
    were filled already): they compare equal to the filled config, and a
    real difference is still named."""
    from partitioned.checkpoint import config_differences, storable_config
    from partitioned.config import load_config
    cfg = load_config(SEGMENT, ["geometry.dimensions.length=0.08"])
    old = storable_config(cfg)
    old["geometry"]["dimensions"] = {"length": 0.08}
    assert config_differences(old, cfg) == []
    old["geometry"]["dimensions"] = {}
    assert config_differences(old, cfg) == [
        "geometry.dimensions.length = absent (the default 0.1) in the checkpoint, 0.08 here"]


def test_help_texts_say_the_defaults_the_code_uses(capsys):
    """The defaults in --help are the modules' own constants (study: the
    iteration cap is study.MAX_ITERATIONS, not the config's)."""
    def help_of(*argv):
        assert cli.main([*argv, "--help"]) == 0
        return " ".join(capsys.readouterr().out.split())   # argparse wraps lines

    text = help_of("study")
    assert (f"(default {study.MAX_ITERATIONS}; --quick: {study.QUICK_MAX_ITERATIONS}; the "
            "config's solver.max_iterations is not used)") in text
    assert f"default {study.RUN_BUDGET_S:g}; --quick: {study.QUICK_RUN_BUDGET_S:g}" in text
    assert "default " + " ".join(f"{t:g}" for t in study.TOLERANCES) in text
    text = help_of("stability")
    assert f"iteration cap per step (default {sweeps.DEFAULT_MAX_ITERATIONS})" in text
    assert f"steps per case (default {sweeps.DEFAULT_STEPS})" in text
    assert f"(default {stability.DENSE_LIMIT})" in text
    text = help_of()
    for code, what in cli.EXIT_CODES.items():
        assert f"{code} {' '.join(what.split())}" in text


@pytest.mark.parametrize("page", ["README.md", "docs/outputs.md"])
def test_exit_codes_are_documented(page):
    """Every exit code of cli.EXIT_CODES is a row of the page's table, and
    the table lists no other."""
    rows = re.findall(r"^\| `(\d+)` \|", (ROOT / page).read_text(), flags=re.M)
    assert sorted(map(int, rows)) == sorted(cli.EXIT_CODES), rows


# ------------------------------------------------------- coupling failures
MILD = ["time.dt=5e-4", "parameters.storage_coefficient=1e-4",
        "parameters.slip_rate_coefficient=0.01", "time.end_time=0.001",
        "output.field_interval=0"]   # the box where the couplings of tests/test_resume.py converge


@pytest.mark.fem
@pytest.mark.parametrize("settings, fragments, status", [
    # constant relaxation with omega = 0.8 on the serial box: the dominant
    # mode grows by |1 - 0.8 (1 - lambda)| > 1 per iteration (0.6 diverges too)
    (MILD + ["solver.scheme=serial", "solver.acceleration.type=constant",
             "solver.acceleration.omega=0.8"],
     ["coupling failed: coupling diverged in step 0, iteration ",
      "residual of field 'porous_velocity'"], "failed at step 0: coupling diverged"),
    # IQN-ILS needs 37 iterations in the first step of the box at these parameters
    (MILD + ["solver.scheme=parallel", "solver.acceleration.type=iqn-ils",
             "solver.max_iterations=5"],
     ["coupling not converged in step 0 after 5 iterations", "at iteration 4"],
     "failed at step 0: coupling not converged"),
    # one Dirichlet-Neumann pass per step at the box's own dt grows without
    # bound (1.6e7x from steps 0-1 to 2-3, measured); the blow-up check stops it
    (["solver.scheme=serial", "solver.acceleration.type=constant",
      "solver.acceleration.omega=1.0", "solver.max_iterations=1",
      "solver.on_max_iterations=warn", "solver.blowup_window=2", "solver.blowup_factor=10",
      "time.end_time=0.1", "output.field_interval=0"],
     ["solution blew up: step 3: the fluid solution grew"], "failed at step 3: step 3: the fluid"),
], ids=["diverged", "not-converged", "blew-up"])
def test_a_failed_solution_is_one_line_with_exit_code_5(capsys, tmp_path, settings, fragments,
                                                         status):
    """Names the step, iteration and field (or subsolver), and the directory
    that holds what was written (the mesh, each iteration in coupling.csv,
    the summary saying how the run ended)."""
    out = tmp_path / "results"
    argv = ["run", BOX] + [a for s in settings for a in ("--set", s)] + _out(tmp_path)
    assert cli.main(argv) == 5
    err = capsys.readouterr().err   # the progress bar's line, then the message
    line = err.splitlines()[-1]
    assert line.startswith("partitioned: ") and "Traceback" not in err, err
    for fragment in fragments + [f"what was written is in {out}/"]:
        assert fragment in line, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"].startswith(status), summary["status"]
    assert "a resume keeps the [solver] settings" in summary["status"]
    assert len((out / "coupling.csv").read_text().splitlines()) > 1
    assert (out / "mesh" / "mesh.xdmf").is_file()


@pytest.mark.fem
def test_a_setting_that_does_not_fit_the_interface_is_a_configuration_error(capsys, tmp_path):
    """The Krylov memory limit of matrix-free Newton is checked against the
    interface size, known once meshed: still one line and exit code 2,
    before the time loop (no quantities.csv)."""
    settings = MILD + ["solver.acceleration.type=interface-newton",
                       "solver.acceleration.jacobian=matrix-free",
                       "solver.acceleration.krylov_memory_mb=0.001"]
    _fails(capsys, ["run", BOX] + [a for s in settings for a in ("--set", s)] + _out(tmp_path), 2,
           "[solver] does not fit this scene", "krylov_memory_mb = 0.001 MiB cannot hold")
    assert not (tmp_path / "results" / "quantities.csv").exists()


def test_keys_prints_every_key_of_the_schema_with_its_default(capsys):
    """`partitioned keys` is the schema as tables: every key of every table
    (sections, sub-sections, each generator's dimensions and options, each
    acceleration type's keys) with its default; a section it lacks is one line."""
    from partitioned.config import schema_tables
    assert cli.main(["keys"]) == 0
    out = capsys.readouterr().out
    for name, table in schema_tables().items():
        assert f"[{name}]" in out
        for key, k in table.items():
            assert f"| `{key}` | `{k.default!r}` |" in out
    assert cli.main(["keys", "geometry", "--generator", "box"]) == 0
    out = capsys.readouterr().out
    assert "[geometry.dimensions (box)]" in out and "(cns)" not in out and "[time]" not in out
    _fails(capsys, ["keys", "tme"], 2, "no section tme; the sections: scene, geometry")
