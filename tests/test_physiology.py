"""Tests of the seed-study pieces: the Winkler direction switch, the basal
cisterns (a tagged region without Brinkman drag), the protocol's numerics
(periodicity measure, pulse-wave fit, recovery fit) and the protocol config
checks. The long runs themselves are benchmarks (docs/model.md)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from mpi4py import MPI

from foundation import parameters as P
from foundation import tags as T
from partitioned.config import ConfigError, check_initial_state, load_config
from partitioned.experiments.physiology import cycle_change
from partitioned.experiments.physiology_analysis import exponential_fit, pulse_wave_speed_phase
from partitioned.experiments.physiology_analysis import pulse_wave_speed_peak_times as pulse_wave_speed


# ------------------------------------------------------------ numerics
def test_cycle_change_is_drift_over_oscillation():
    n = 80
    phase = (np.arange(3 * n) % n) / n
    cycle = np.arange(3 * n) // n
    q = np.sin(2 * np.pi * phase) + 0.03 * cycle      # amplitude 1 (ptp 2), drift 0.03 per cycle
    ch = cycle_change({"q": q, "short": q[:n]}, ["q", "short"], n)
    # sin sampled at 80 points hits +-1 exactly: change = 0.03 / 2 to round-off
    assert ch["q"] == pytest.approx(0.015, rel=1e-12)
    assert math.isnan(ch["short"])                     # one cycle: no change defined


def test_pulse_wave_speed_of_a_travelling_wave():
    dt, c, T_ = 0.0125, 5.0, 1.0
    t = dt * np.arange(1, 81)
    flows = {f"level_{lv}": np.cos(2 * np.pi * (t - 0.3 - T.LEVEL_DEPTH[lv] / c) / T_)
             for lv in T.SPINAL_LEVELS}                # minimum (craniocaudal peak) at 0.8 + z/c
    pw = pulse_wave_speed(t, flows, T_)
    # parabolic refinement of a sampled cosine: peak-time error ~ (omega dt)^2 dt/8 ~ 1e-5 s
    # against 0.1 s of travel time C2 -> L3: 1e-3 is ample
    assert pw["pws [m/s]"] == pytest.approx(c, rel=1e-3)
    assert pw["r2"] > 0.9999 and pw["monotonic peak times"]
    # L3 peaks after the cycle end (0.8 + 0.1 > 1 - ... not here); shifted waves unwrap
    shifted = {k: np.roll(v, 30) for k, v in flows.items()}
    assert pulse_wave_speed(t, shifted, T_)["pws [m/s]"] == pytest.approx(c, rel=1e-3)


def test_exponential_recovery_fit():
    t = np.arange(60.5, 300, 1.0)
    y = 600.0 + 150.0 * np.exp(-(t - 60.0) / 200.0)
    fit = exponential_fit(t, y, 60.0)
    # noise-free data of the model itself: the least squares recovers it to solver tolerance
    assert fit["tau [s]"] == pytest.approx(200.0, rel=1e-6)
    assert fit["amplitude [Pa]"] == pytest.approx(150.0, rel=1e-6)


def test_injection_rise_is_taken_against_the_control_run():
    """A drifting baseline (the slow consolidation of the periodic state) cancels
    against the control run; the constant-baseline rise keeps the drift."""
    from partitioned.experiments.physiology_analysis import analyse_injection
    cfg = load_config("configs/cns_injection_1ml.toml", ["protocol.kind=none",
                                                          "parameters.absorption_threshold=1e4"])
    n, dt = 80, 0.0125
    t = dt * np.arange(1, 100 * n + 1)
    drift = 700.0 - 0.5 * t                                  # -0.5 Pa/s
    pulse = 300.0 * np.sin(2 * np.pi * t)                    # cardiac swing, envelope mean 0
    response = 2.0 * np.minimum(np.ceil(t - 1e-9), 60.0)     # constant per cycle: 120 Pa in (59, 60]
    series = lambda extra: {"time": t, "poroelastic.icp": drift + pulse + extra,  # noqa: E731
                            "fluid.mean_pressure_foramen_magnum": drift + extra,
                            "fluid.flow_rate_foramen_magnum": np.zeros_like(t)}
    start = {"icp_envelope_mean": 700.0, "fm_pressure_envelope_mean": 700.0, "icp_max": 1000.0}
    r = analyse_injection(series(response), cfg, n, start, control=series(0.0))
    # envelopes of (control + a per-cycle constant) are the control's plus it: exact
    assert r["ICP rise at the end of the injection vs control [Pa]"] == pytest.approx(120.0, rel=1e-12)
    assert r["CSF pressure rise at the FM at the end of the injection vs control [Pa]"] == pytest.approx(120.0, rel=1e-12)
    assert r["ICP rise [Pa] (vs control if available)"] == r["ICP rise at the end of the injection vs control [Pa]"]
    # against the constant baseline the drift (-0.5 Pa/s, 59-60 s in) stays in
    assert 120.0 - 0.5 * 60.0 <= r["ICP rise at the end of the injection [Pa]"] <= 120.0 - 0.5 * 59.0


def test_recovery_against_the_control_run():
    """A rise that decays exponentially after the injection, constant per
    cycle: the recovered fraction, the fitted time constant and the
    always-open valve's rate are known in closed form."""
    from partitioned.experiments.physiology_analysis import analyse_injection
    cfg = load_config("configs/cns_injection_1ml.toml", ["protocol.kind=none",
                                                          "parameters.absorption_threshold=1e4"])
    n, dt, tau = 80, 0.0125, 40.0
    t = dt * np.arange(1, 100 * n + 1)
    k = np.ceil(t - 1e-9)                                    # the cycle (k-1, k] of each step
    response = np.where(k <= 60, 2.0 * k, 120.0 * np.exp(-(k - 60) / tau))
    pulse = 300.0 * np.sin(2 * np.pi * t)
    series = lambda extra: {"time": t, "poroelastic.icp": 700.0 + pulse + extra,  # noqa: E731
                            "fluid.mean_pressure_foramen_magnum": 700.0 + extra + 0 * t,
                            "fluid.flow_rate_foramen_magnum": np.zeros_like(t)}
    start = {"icp_envelope_mean": 700.0, "fm_pressure_envelope_mean": 700.0, "icp_max": 1000.0}
    r = analyse_injection(series(response), cfg, n, start, control=series(0.0))
    # cycle 100 is 40 cycles after the end of the injection: exp(-40/tau) of the rise is left
    # (envelopes of a per-cycle constant are exact: round-off only)
    assert r["fraction of the rise recovered by then"] == pytest.approx(1 - math.exp(-40 / tau), rel=1e-12)
    # the fit sees an exact exponential (y_inf = 0); 1e-6: curve_fit's default tolerances
    assert r["recovery fit vs control"]["tau [s]"] == pytest.approx(tau, rel=1e-6)
    assert r["recovery fit vs control, towards 0"]["tau [s]"] == pytest.approx(tau, rel=1e-6)
    beta = cfg["parameters"]["absorption_coefficient"]
    mean_rise = np.mean(120.0 * np.exp(-np.arange(1, 41) / tau))
    assert r["always-open valve at that rise, beta * rise [mL/s]"] == pytest.approx(beta * mean_rise * 1e6, rel=1e-12)
    assert r["mean absorption rate over the relaxation [mL/s]"] == 0.0   # no valve in the series


def test_control_run_report_is_not_held_against_the_seed():
    """The 0 mL control reports its drift, not a 'rise' outside the seed's range."""
    from partitioned.experiments.physiology_analysis import analyse_injection
    from partitioned.experiments.physiology_report import report_injection
    cfg = load_config("configs/cns_injection_control.toml", ["protocol.kind=none",
                                                              "parameters.absorption_threshold=1e4"])
    n, dt = 80, 0.0125
    t = dt * np.arange(1, 100 * n + 1)
    data = {"time": t, "poroelastic.icp": 700.0 - 0.1 * t + 300.0 * np.sin(2 * np.pi * t),
            "fluid.mean_pressure_foramen_magnum": 700.0 - 0.1 * t,
            "fluid.flow_rate_foramen_magnum": np.zeros_like(t)}
    res = analyse_injection(data, cfg, n, {"icp_envelope_mean": 700.0, "fm_pressure_envelope_mean": 700.0,
                                           "icp_max": 1000.0})
    text = "\n".join(report_injection(res, {}))
    assert "control run (no injection)" in text
    assert "outside" not in text and "161.4" not in text


# ------------------------------------------------------------ config
def test_injection_protocol_needs_its_checkpoint(tmp_path):
    missing = load_config("configs/cns_injection_1ml.toml",
                          [f"protocol.initial_state={str(tmp_path / 'none.h5')!r}"])
    with pytest.raises(ConfigError, match="protocol.initial_state.*no such file"):
        check_initial_state(missing)
    with pytest.raises(ConfigError, match="needs protocol.initial_state"):
        load_config("configs/cns_injection_1ml.toml", ["protocol.initial_state=''"])
    with pytest.raises(ConfigError, match="winkler_brain_stem.*'axial'"):
        load_config("configs/cns_physiological.toml", ["physics.winkler_brain_stem=axial"])
    cfg = load_config("configs/cns_physiological.toml")
    assert cfg["protocol"]["initial_state"] == "" and cfg["time"]["end_time"] == 20.0   # max_cycles
    assert (cfg["physics"]["winkler_brain_stem"], cfg["physics"]["winkler_spinal"]) == ("full", "ligaments")


def test_first_harmonic_pulse_wave_speed_of_a_travelling_wave():
    """q = cos(2 pi (t - depth/c)/T) + its 3rd harmonic at each level: the
    first harmonic's phase grows by 2 pi depth/(c T), so the fit returns c
    (phases from a 80-sample DFT of exact harmonics: round-off only)."""
    from partitioned.experiments.physiology_analysis import DEPTH
    T_, n, c = 1.0, 80, 4.6
    t = np.arange(1, n + 1) * T_ / n
    flows = {k: np.cos(2 * np.pi * (t - DEPTH[k] / c) / T_) + 0.3 * np.cos(6 * np.pi * (t - DEPTH[k] / c) / T_)
             for k in ("level_C2", "level_T1", "level_T5", "level_L1")}
    ph = pulse_wave_speed_phase(t, flows, T_)
    assert ph["pws [m/s]"] == pytest.approx(c, rel=1e-9)
    assert ph["r2"] == pytest.approx(1.0, abs=1e-12)


def test_compliance_budget_closed_forms_and_measured_slopes():
    """By hand (parameters of Table 1, a = 8.1 mm): the dura's hoop stiffness
    E^d xi/((1 - nu^2) a^2) = 2e6 * 2e-4 / (0.75 * 8.1e-3^2) = 8.1288e6 Pa/m,
    + k^e 4e5 = 8.5288e6 Pa/m, so dA/dp = 2 pi 8.1e-3 / 8.5288e6 = 5.9673e-9
    m^2/Pa (5 digits: rel 1e-4). A synthetic cycle whose dura and cord move
    in proportion to the pressure returns those slopes with r^2 = 1, and the
    untethered cord's bound is A_c/E_u with E_u -> 3 mu as lam_u >> mu."""
    from partitioned.experiments.physiology_analysis import compliance_budget
    cfg = load_config("configs/cns_physiological.toml")
    t = np.linspace(0.0125, 1.0, 80)
    p = 100.0 * np.sin(2 * np.pi * t)
    a, R = 8.1e-3, 5e-3                       # dura radius; cord radius at C2 (cervical)
    c = {"fluid.mean_pressure_level_C2": p, "sections.dura_radial_C2": 6e-9 * p / (2 * np.pi * a),
         "sections.cord_radial_C2": -1e-10 * p / (2 * np.pi * R)}
    b = compliance_budget(c, cfg, levels=("C2",))["C2"]
    assert b["closed form [m^2/Pa]"]["dura (membrane + epidural fat)"] == pytest.approx(5.9673e-9, rel=1e-4)
    m = b["measured"]
    assert m["dura"]["dA/dp [m^2/Pa]"] == pytest.approx(6e-9, rel=1e-10)       # exact line: round-off
    assert m["cord (radial and axial motion)"]["dA/dp [m^2/Pa]"] == pytest.approx(1e-10, rel=1e-10)
    assert m["dura"]["r2"] == pytest.approx(1.0, abs=1e-12)
    mu = 3000.0 / (2 * 1.479)
    # lam_u = 1e6 + 23.1e3 Pa: E_u = mu (3 lam_u + 2 mu)/(lam_u + mu) is 3 mu to 1e-3
    assert b["closed form [m^2/Pa]"]["cord axial motion, untethered bound A_c/E_u"] == pytest.approx(
        math.pi * R ** 2 / (3 * mu), rel=2e-3)
    assert b["axial support per length K [Pa]"] == pytest.approx(44618, rel=1e-4)   # the ligaments' K


# ------------------------------------------------------- FEM: supports
@pytest.mark.fem
def test_winkler_direction_switch_adds_the_axial_spring(tmp_path):
    """full - normal on Sigma^s = k^s (I - n x n): for the uniform axial field
    e_z it is k^s int_{Sigma^s} r ds = k^s r_c (L - gap) (lateral cylinder,
    n = e_r); for the radial field e_r it vanishes."""
    import dolfinx.fem
    from partitioned.geometry import build_mesh, extract_submesh
    from subsolvers.poroelastic import PoroelasticSolver
    dims = {"length": 0.04, "cord_gap": 0.005, "h": 0.002}
    bundle = build_mesh("spinal_canal", "axisymmetric", dims, cache_dir=str(tmp_path))
    sub = extract_submesh(bundle, ["porous"])
    k = P.DEFAULTS["spinal_microstructure_stiffness"]
    solvers = {d: PoroelasticSolver(sub, "axisymmetric", P.DEFAULTS, 0.0125,
                                    terms={"winkler_direction": {"sigma_spinal": d}, "blood_inflow": False})
               for d in ("normal", "full")}
    assert solvers["normal"].winkler_direction["sigma_spinal"] == "normal"
    D = solvers["full"].A.copy()
    D.axpy(-1.0, solvers["normal"].A)
    s = solvers["full"]

    keep = []   # the PETSc Vecs below view these Functions' arrays

    def field(vec):
        f = dolfinx.fem.Function(s.W)
        keep.append(f)
        g = dolfinx.fem.Function(s.V_d)
        g.interpolate(lambda x: np.vstack([np.full(x.shape[1], vec[0]), np.full(x.shape[1], vec[1])]))
        f.x.array[s.map_d] = g.x.array
        from foundation import compat
        return compat.petsc_vec(f)

    ez, er = field((0.0, 1.0)), field((1.0, 0.0))
    expected = k * 0.005 * (0.04 - 0.005)          # k^s r_c (L - gap), per radian
    # P2 quadrature of r on straight facets is exact: round-off only
    y = D.createVecLeft()
    D.mult(ez, y)
    assert y.dot(ez) == pytest.approx(expected, rel=1e-10)
    D.mult(er, y)
    assert abs(y.dot(er)) < 1e-10 * expected


# ------------------------------------------------------ FEM: cisterns
@pytest.fixture(scope="module")
def cns_coarse(tmp_path_factory):
    from partitioned.geometry import build_mesh
    return build_mesh("cns", "axisymmetric", refinement=-1,
                      cache_dir=str(tmp_path_factory.mktemp("cns")))


@pytest.mark.fem
def test_cistern_region_volume_is_the_profile_volume(cns_coarse):
    """The cisterns are bounded by straight lines (stem, funnel, the FM and the
    cut at cistern_height): the mesh volume equals pi int (r_f^2 - r_s^2) dz."""
    from partitioned.geometry import mesh_report
    from partitioned.geometry.generators import CNSProfile
    prof = CNSProfile(cns_coarse.dimensions)
    z = np.linspace(prof.z_fm, prof.z_cis, 3)           # Simpson: exact for the quadratic integrand
    f = np.array([prof.funnel_radius(zz) ** 2 - float(prof.stem_radius(np.array(zz))) ** 2 for zz in z])
    V = math.pi * (z[2] - z[0]) / 6 * (f[0] + 4 * f[1] + f[2])
    got = mesh_report(cns_coarse)["regions"]["cisterns"]["volume"]
    # straight-sided cells represent the region exactly; gmsh's OCC tolerance (1e-7 m
    # on 0.02 m lengths) bounds the rest
    assert got == pytest.approx(V, rel=1e-5)
    assert 15e-6 < V < 40e-6                            # basal cisterns: tens of mL


@pytest.mark.fem
def test_cisterns_carry_no_brinkman_term(cns_coarse):
    """The Brinkman (trabecular) matrix differs between 'cranial_sas' and
    'cranial_sas + cisterns' only in rows of cistern-cell velocity dofs, and
    does differ there (the seed's literal option stays one switch away)."""
    import dolfinx.fem
    from petsc4py import PETSc
    from partitioned.geometry import extract_submesh
    from subsolvers.fluid import FluidSolver
    sub = extract_submesh(cns_coarse, ["fluid"])
    A = {}
    for name, regions in (("open", ("cranial_sas",)), ("seed", ("cranial_sas", "cisterns"))):
        fl = FluidSolver(sub, "axisymmetric", P.DEFAULTS, 0.0125,
                         terms={"trabecular_regions": regions, "dura": False, "injection": False})
        A[name] = fl.A
    D = A["seed"].copy()
    D.axpy(-1.0, A["open"])
    ct = sub.cell_tags
    tdim = sub.mesh.topology.dim
    sub.mesh.topology.create_connectivity(tdim, tdim)   # DOLFINx 0.9 needs it for cells
    cells = ct.indices[ct.values == T.CELL["cisterns"]]
    allowed = set(np.asarray(dolfinx.fem.locate_dofs_topological(fl.W.sub(0), tdim, cells)).tolist())
    r0, r1 = D.getOwnershipRange()
    # a differently grouped form sums the same cell integrals in another order:
    # round-off (1e-16 relative) elsewhere; the drag mu/kappa^t ~ 1e7 x the
    # viscous scale in the cisterns
    tol = 1e-10 * A["open"].norm(PETSc.NormType.INFINITY)
    rows = [i for i in range(r1 - r0) if np.abs(D.getRow(r0 + i)[1]).max(initial=0.0) > tol]
    assert rows, "the seed's option must add drag in the cisterns"
    assert set(rows) <= allowed
    assert MPI.COMM_WORLD.allreduce(len(rows)) > 0


# ------------------------------------------------------ FEM: the valve
@pytest.mark.fem
def test_valve_threshold_is_absolute():
    """Q = max(beta (p_abs - p_th), 0) with the mean absorption-region pressure
    and p_th both absolute [Pa] (a threshold taken as a deviation from p_0 opened
    the valve ~600 Pa too early). From rest the region sits near p_0 = 600 Pa."""
    from partitioned.problem_builder import build_problem
    from partitioned.experiments.compare import InitialState
    from partitioned.monolithic import MonolithicSolver
    from partitioned.scene import Scene
    cfg = load_config("configs/cns_injection_1ml.toml", [
        "protocol.kind=none", "geometry.refinement=-1", "parameters.absorption_threshold=550.0",
        "time.end_time=0.0125"])
    problem = build_problem(cfg, Scene.from_config(cfg))
    initial = InitialState(problem)
    beta = cfg["parameters"]["absorption_coefficient"]
    for p_th in (550.0, 650.0):   # the first as the config builds it
        initial.restore()
        if p_th != 550.0:
            problem.valve.threshold = p_th
        MonolithicSolver(problem).solve_step(0, 0.0125)
        q = problem.quantities(0.0125)
        p_abs = q["fluid.mean_pressure_absorption"]
        assert abs(p_abs - 600.0) < 40.0, p_abs          # one step of injection from rest
        expected = max(beta * (p_abs - p_th), 0.0) * 1e6
        # the valve's rate is evaluated from the same solution: round-off only
        assert q["valve.absorption_rate_ml_per_s"] == pytest.approx(expected, rel=1e-9, abs=1e-15)
        assert (expected > 0) == (p_th < 600.0)


def test_harmonic_amplitudes_of_a_known_waveform():
    """q = 0.5 sin(2 pi t) + 2 cos(6 pi t) + 7 over one 1 s cycle of 80 steps:
    amplitudes 0.5, 0, 2 at k = 1, 2, 3 and the phase of the first -pi/2
    (exact for a sampled trigonometric polynomial: 1e-12 is round-off)."""
    from partitioned.experiments.physiology_analysis import harmonic
    t = np.arange(1, 81) / 80.0
    q = 0.5 * np.sin(2 * np.pi * t) + 2.0 * np.cos(6 * np.pi * t) + 7.0
    assert [abs(harmonic(t, q, 1.0, k)) for k in (1, 2, 3)] == pytest.approx([0.5, 0.0, 2.0], abs=1e-12)
    assert np.angle(harmonic(t, q, 1.0, 1)) == pytest.approx(-np.pi / 2, abs=1e-12)
