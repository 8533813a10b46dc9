"""Tests of the coupling logs (couplers/log.py) as the scheme writes them:
columns, one row per iteration and per step, truncation and appending on a
restart."""
from __future__ import annotations

import csv

from coupled_systems import SCALES3, SIZES3, SPEC3, iqn, random_system, scheme_for
from couplers import IterationLog


def test_logs_written_with_expected_columns_and_appended_on_restart(tmp_path):
    system = random_system(SPEC3, SIZES3, SCALES3, seed=31, time_varying=True)
    path = tmp_path / "out" / "coupling.csv"
    sch = scheme_for(system, "serial", iqn(omega=0.5, reuse=1), log=IterationLog(path))
    reps = [sch.solve_step(k, 0.1 * k) for k in range(3)]
    state = sch.state_dict()
    sch.log.close()
    rows = list(csv.DictReader(open(path)))
    cols = list(rows[0].keys())
    assert cols[:3] == ["step", "time", "iteration"]
    for c in ["res_abs:p", "res_rel:p", "res_abs:ud", "res_rel:ud", "qn_used", "qn_filtered",
              "qn_dropped", "omega", "wall:fluid", "wall:porous", "wall:dura"]:
        assert c in cols
    assert len(rows) == sum(r.iterations for r in reps)
    assert float(rows[0]["omega"]) == 0.5      # relaxation on the very first iteration
    assert int(rows[1]["qn_used"]) == 1
    steps_path = tmp_path / "out" / "coupling_steps.csv"
    steps = list(csv.DictReader(open(steps_path)))
    assert [s["step"] for s in steps] == ["0", "1", "2"]
    assert {"time", "iterations", "converged", "wall:fluid", "wall:dura"} <= set(steps[0])
    assert [int(s["iterations"]) for s in steps] == [r.iterations for r in reps]
    assert all(s["converged"] == "1" for s in steps)

    # restart from step 1's checkpoint after a "killed" step 2: truncate, append
    sch2 = scheme_for(system, "serial", iqn(omega=0.5, reuse=1),
                      log=IterationLog(path, truncate_after_step=2))
    sch2.load_state_dict(state)
    sch2.solve_step(3, 0.3)
    sch2.log.close()
    steps = list(csv.DictReader(open(steps_path)))
    assert [s["step"] for s in steps] == ["0", "1", "2", "3"]
    rows2 = list(csv.DictReader(open(path)))
    assert rows2[:len(rows)] == rows and rows2[-1]["step"] == "3"
