"""Stiff and extreme cases (docs/study.md), reduced: one case of the
sweep on a small axisymmetric spinal segment (refinement -1) in the regime
of test_equivalence (dt = 0.5 ms, c = 1e-4 1/Pa, gamma = 0.01), two steps.

* nu^p = 0.49999 (nearly incompressible skeleton): the monolithic solve
  converges and the best converging strategy (fewest iterations) agrees
  with it to 1e-7 at coupling tolerance 1e-10 (the equivalence tests'
  bound: residual 1e-10 amplified by ||(I - J)^-1|| <~ 100 and the
  subsolvers' conditioning, with a factor ~10 of margin; an O(1) error of a
  mis-coupled block would show at once);
* constant relaxation at 1.5 x the largest stable omega of the measured
  dominant eigenvalue (|1 + omega (lambda - 1)| ~ 2 per iteration) diverges,
  and the run stops with a message naming the step, the iteration and the
  field;
* an injection on a scene without an injection region is reported as not
  applicable, naming the problem, without building anything.
"""
import pytest

from partitioned.experiments import sweeps
from partitioned.config import load_config
from partitioned.experiments.strategies import strategies

pytestmark = [pytest.mark.fem, pytest.mark.slow]

CONFIG = "configs/spinal_segment.toml"
# the segment's acceleration set to IQN-ILS (omega 0.1) as these sweeps were
# made with (the shipped config names interface Newton)
REGIME = ["geometry.refinement=-1", "time.dt=5e-4", "parameters.storage_coefficient=1e-4",
          "parameters.slip_rate_coefficient=0.01", "solver.relative_tolerance=1e-10",
          "solver.acceleration.type=iqn-ils", "solver.acceleration.omega=0.1"]
CAP = 200


def _case(label, value):
    cfg = load_config(CONFIG, REGIME)
    return next(c for c in sweeps.cases(cfg) if c["parameter"] == label and c["value"] == value)


def _serial():
    # serial, Dirichlet-Neumann transmission, strongly coupled (the test budget)
    return [s for s in strategies() if s["name"].startswith("serial/")
            and "robin" not in s["name"] and "loose" not in s["name"]]


@pytest.fixture(scope="module")
def nearly_incompressible():
    return sweeps.run_case(CONFIG, REGIME, _case("nu^p", 0.49999), _serial(), steps=2,
                           max_iterations=CAP, progress=lambda *a: None)


def test_monolithic_and_best_strategy_agree(nearly_incompressible):
    rows = nearly_incompressible
    mono = rows[0]
    assert mono["method"] == "monolithic" and mono["status"] == "ok"
    assert mono.get("cond1", 1.0) >= 1.0  # a condition number estimate, if MUMPS gave one
    ok = [r for r in rows[1:] if r["status"] == "ok"]
    assert ok, [r["status"] for r in rows]
    best = min(ok, key=lambda r: r["mean_iterations"])
    assert best["difference_to_monolithic"] < 1e-7, best
    assert all(r["iteration_cap"] == CAP for r in rows[1:])


def test_constant_relaxation_above_the_bound_diverges(nearly_incompressible):
    row = next(r for r in nearly_incompressible if r["method"].startswith("serial/constant"))
    omega = 1.5 * row["omega_max"]
    assert 0 < omega < 2
    constant = [s for s in _serial() if s["name"].startswith("serial/constant")]
    rows = sweeps.run_case(CONFIG, REGIME + [f"solver.acceleration.omega={omega!r}"],
                           _case("nu^p", 0.49999), constant, steps=2, max_iterations=CAP,
                           spectra=False, progress=lambda *a: None)
    status = rows[1]["status"]
    assert rows[1]["converged"] is False
    assert "diverged in step 0, iteration" in status and "field '" in status, status
    assert 0 < rows[1]["failed_step_iterations"] < CAP


def test_injection_without_region_is_not_applicable():
    rows = sweeps.run_case(CONFIG, REGIME, _case("injection 50 mL/min", 10.0), _serial(),
                           progress=lambda *a: None)
    assert len(rows) == 1 and rows[0]["status"].startswith("not applicable")
    assert "injection" in rows[0]["status"]


def test_sweep_covers_the_stiff_and_extreme_values():
    cfg = load_config(CONFIG, REGIME)
    got = {}
    for c in sweeps.cases(cfg):
        got.setdefault(c["parameter"], []).append(c["value"])
    assert got["c [1/Pa]"] == [0.0, 1e-9, 1e-6, 1e-3]
    assert got["nu^p"] == [0.3, 0.479, 0.4999, 0.49999]
    assert got["kappa [m^2]"] == [1e-20, 1e-16, 1e-12]
    assert got["E^d [Pa]"] == [2e5, 2e6, 2e8]
    assert got["rho^d xi x"] == [0.01, 1.0, 100.0]
    assert got["E^p x"] == [0.1, 1.0, 10.0]
    assert got["dt [s]"] == [1e-4, 1.25e-2, 1e-1]
    assert got["gamma"] == [1e-3, 1.0, 1e3]
    assert "injection 50 mL/min" in got


def test_spectrum_above_the_dense_limit_is_the_dominant_eigenvalue(tmp_path):
    """An interface longer than the dense limit gets only its dominant
    eigenvalue, by power iteration, and the report says so; on the box (serial,
    Dirichlet-Neumann, seed's parameters) it equals the dense spectrum's
    dominant eigenvalue to 1e-6 relative (the bound of
    test_newton.test_stability_subcommand_reports_the_spectrum: 40 power
    steps on a gap |lambda_2/lambda_1| < 0.5)."""
    import json

    from partitioned.cli import main
    box = "configs/fluid_porous_box.toml"
    rows = {}
    for limit in (1, 100_000):
        out = tmp_path / str(limit)
        assert main(["stability", box, "--no-sweep", "--schemes", "serial", "--dense-limit",
                     str(limit), "--output", str(out)]) == 0
        rows[limit] = json.loads((out / "stability.json").read_text())[0]
    power, dense = rows[1], rows[100_000]
    assert dense["method"] == "dense"
    assert power["method"].startswith("power iteration") and "dense limit 1" in power["method"]
    assert power["size"] == dense["size"] > 1
    lam_p, lam_d = complex(power["dominant"]), complex(dense["dominant"])
    assert abs(lam_p - lam_d) <= 1e-6 * abs(lam_d), (lam_p, lam_d)
    assert "power iteration" in (tmp_path / "1" / "stability.md").read_text()
