"""The analysis of the seed's study (:mod:`partitioned.experiments.physiology`):
every number set beside the seed's (Li, Feng & Gomez, "Results") and the
literature ranges of docs/model.md §6, plus the 0D cross-check (compliance
and absorption time constant). Its figures are
:mod:`~partitioned.experiments.physiology_figures`, its report
:mod:`~partitioned.experiments.physiology_report`.

Conventions: flow rates [mL/s] positive caudocranial (so the seed's "peak
craniocaudal flow" is a minimum), pressures absolute [Pa], displacements
positive caudocranial [mm], depths below the foramen magnum [m]. The
analysed cycle is the last whole cycle of the series.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from foundation import parameters as P
from foundation import tags as T
from foundation.signals import ML  # m^3 per mL

SECTIONS = ("foramen_magnum",) + tuple(f"level_{lv}" for lv in T.SPINAL_LEVELS)
DEPTH = {"foramen_magnum": 0.0, **{f"level_{lv}": d for lv, d in T.LEVEL_DEPTH.items()}}
CORD_LEVELS = ("C2", "C3", "C5", "C6", "T5", "L1")
FLOW_LEVELS = ("C2", "T1", "T5", "T10", "L3")

#: the seed's numbers (its "Results")
SEED = {
    "pws": 6.47, "icp_rise_1ml": 161.4, "icp_rise_5ml": 784.5, "ratio": 4.84,
    "cord_peak_mm": 0.45,
    "cord_p2p_velocity": {"C2": 7.36, "C3": 5.70, "C5": 3.94, "C6": 3.58},
    "relative_pressure": 150.0,
}
#: the acceptance ranges of docs/model.md §6 (and their source)


# --------------------------------------------------------------- helpers
def read_series(outdir: Path) -> dict[str, np.ndarray]:
    """A run's series: ``series.h5``, or ``quantities.csv`` (the same rows) if
    the former is missing or unreadable."""
    import h5py
    from partitioned.outputs import read_quantities
    try:
        with h5py.File(Path(outdir) / "series.h5", "r") as f:
            return {k: np.asarray(f[k]) for k in f}
    except OSError:
        return read_quantities(Path(outdir) / "quantities.csv")


def control_series(cfg: dict) -> dict | None:
    """The control run's series (protocol.control), if it has any."""
    where = cfg["protocol"]["control"]
    if not where or Path(where).resolve() == Path(cfg["output"]["directory"]).resolve():
        return None
    if not ((Path(where) / "series.h5").exists() or (Path(where) / "quantities.csv").exists()):
        return None
    return read_series(Path(where))


def one_cycle(data: dict, n: int, which: int = -1) -> dict:
    """Cycle ``which`` (from the end if negative: the last by default) of
    ``n`` samples of every series of ``data``."""
    a = len(data["time"]) + which * n if which < 0 else which * n
    return {k: v[a:a + n] for k, v in data.items()}


def _peak_time(t: np.ndarray, q: np.ndarray) -> float:
    """Time of the minimum of q, refined by a parabola through its neighbours."""
    i = int(np.argmin(q))
    if 0 < i < len(q) - 1:
        y0, y1, y2 = q[i - 1], q[i], q[i + 1]
        den = y0 - 2 * y1 + y2
        if den > 0:
            return float(t[i] + 0.5 * (y0 - y2) / den * (t[1] - t[0]))
    return float(t[i])


def linear_fit(x, y) -> tuple[float, float, float]:
    """(slope, intercept, r^2) of the least-squares line y = a x + b."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    a, b = np.polyfit(x, y, 1)
    res = y - (a * x + b)
    tot = float(((y - y.mean()) ** 2).sum())
    return float(a), float(b), (1.0 - float((res ** 2).sum()) / tot) if tot > 0 else math.nan


def pulse_wave_speed_peak_times(t: np.ndarray, flows: dict, period: float) -> dict:
    """The seed's estimator: peak craniocaudal flow instants per level
    (unwrapped within half a period of the first level) and the fitted line
    depth = PWS t + b, with its r^2."""
    names = list(flows)
    tp = np.array([_peak_time(t, flows[n]) for n in names])
    ref = tp[0]
    tp = ref + (tp - ref + 0.5 * period) % period - 0.5 * period
    depth = np.array([DEPTH[n] for n in names])
    slope, icpt, r2 = linear_fit(tp, depth)
    return {"levels": [n.replace("level_", "") for n in names], "peak times [s]": tp.tolist(),
            "depths [m]": depth.tolist(), "pws [m/s]": slope, "intercept [m]": icpt, "r2": r2,
            "monotonic peak times": bool(np.all(np.diff(tp) >= 0))}


def harmonic(t: np.ndarray, q: np.ndarray, period: float, k: int = 1) -> complex:
    """The k-th cardiac harmonic of ``q`` over one cycle sampled uniformly at
    ``t``: its complex amplitude, ``q ~ Re(c exp(2 pi i k t / period))``."""
    q = np.asarray(q, float)
    return complex(2.0 * np.sum((q - q.mean()) * np.exp(-2j * np.pi * k * np.asarray(t, float)
                                                        / period)) / len(q))


#: harmonics of the CSF flow in the report: 1-6 Hz at the seed's 1 s cycle, the
#: closed canal's resonance among them (docs/model.md §6.4)
HARMONICS = 6


def pulse_wave_speed_phase(t: np.ndarray, flows: dict, period: float) -> dict:
    """The first-harmonic estimator: the phase of each level's flow at the
    cardiac frequency, unwrapped along the depth, turned into a delay
    (phase / 2 pi f) and fitted by depth = PWS delay + b, with its r^2.
    It uses the whole waveform of the cycle, not one instant, so it does not
    jump by a step when two peaks trade places; ``t`` uniform over one cycle."""
    names = list(flows)
    t = np.asarray(t, float)
    phase = [-np.angle(harmonic(t, flows[name], period)) for name in names]
    delay = np.unwrap(np.array(phase)) * period / (2 * np.pi)
    depth = np.array([DEPTH[n] for n in names])
    slope, icpt, r2 = linear_fit(delay, depth)
    return {"levels": [n.replace("level_", "") for n in names], "delays [s]": delay.tolist(),
            "depths [m]": depth.tolist(), "pws [m/s]": slope, "intercept [m]": icpt, "r2": r2}


def compliance_budget(c: dict, cfg: dict, levels=("C2", "T5", "L1")) -> dict:
    """Compliance per unit length dA/dp [m^2/Pa] of the spinal SAS at each
    level, by part, from closed forms and measured from the fields of cycle
    ``c``, and the tube-wave speed sqrt(A / (rho^f C)) each total predicts.

    Closed forms (docs/model.md, "The spinal wave as a compliance budget"):
    dura 2 pi a / (E^d xi / ((1 - nu^2) a^2) + k^e); cord, radial, undrained
    (plane strain, Winkler k^s in parallel) 2 pi R / (k^s + 2 (lam_u + mu)/R)
    with lam_u = lam + alpha^2/c; cord, axial motion: a pressure varying
    along the cord squeezes the nearly incompressible (undrained) cord
    axially, which thins it where the pressure is high: per unit of the
    varying part, A_c / E_u for an untethered cord (a bound: a pressure
    uniform along the cord loads it hydrostatically and does not thin it),
    and A_c/E_u * (q l)^2 / (1 + (q l)^2) with an axial support of K per
    length, l = sqrt(E_u A_c / K), q = pi / (2 L_cord) (the cord's
    quarter-wave mode: held cranially, free at the conus). Measured: the
    least-squares slope of the dura's 2 pi a u_d and of the cord's
    -2 pi R u_c against the level's mean CSF pressure over the cycle (with
    r^2); the cord's measured value holds its radial and axial-motion parts."""
    from foundation import ligaments
    from partitioned.geometry.generators import CNSProfile
    prm, phys = cfg["parameters"], cfg["physics"]
    d = cfg["geometry"]["dimensions"]
    profile = CNSProfile(d)
    a = d["dura_radius"]
    C_dura = dura_compliance(prm, a)
    lam, mu = P.lame_tissue(prm["spinal_cord_youngs_modulus"], prm["tissue_poisson_ratio"])
    alpha, cs = prm["biot_coefficient"], prm["storage_coefficient"]
    lam_u = lam + alpha ** 2 / cs if cs > 0 else math.inf
    E_u = mu * (3 * lam_u + 2 * mu) / (lam_u + mu) if math.isfinite(lam_u) else 3 * mu
    k_s = prm["spinal_microstructure_stiffness"] if phys["winkler_supports"] else 0.0
    q = math.pi / (2 * d["cord_length"])
    out = {}
    for lv in levels:
        depth = T.LEVEL_DEPTH[lv]
        R = float(profile.cord_radius(profile.z_fm - depth))
        A_c, A_sas = math.pi * R ** 2, math.pi * (a ** 2 - R ** 2)
        C_radial = 2 * math.pi * R / (k_s + 2 * (lam_u + mu) / R) if math.isfinite(lam_u) else 0.0
        K = 0.0   # axial support per unit length [Pa]
        if phys["winkler_spinal"] == "full":
            K = k_s * 2 * math.pi * R
        elif phys["winkler_spinal"] == "ligaments" and \
                cfg["ligaments"]["first_depth"] <= depth <= cfg["ligaments"]["last_depth"]:
            K = ligaments.line_stiffness(cfg["ligaments"])
        C_free = A_c / E_u
        ql2 = q ** 2 * E_u * A_c / K if K > 0 else math.inf
        C_axial = C_free * ql2 / (1 + ql2) if K > 0 else math.nan
        row = {"cord radius [m]": R, "SAS area [m^2]": A_sas,
               "closed form [m^2/Pa]": {"dura (membrane + epidural fat)": C_dura,
                                        "cord radial (springs + undrained storage)": C_radial,
                                        "cord axial motion, tethered (nan: no axial support)": C_axial,
                                        "cord axial motion, untethered bound A_c/E_u": C_free},
               "axial support per length K [Pa]": K}
        total = C_dura + C_radial + (C_axial if K > 0 else 0.0)
        row["tube-wave speed, closed forms [m/s]"] = math.sqrt(A_sas / (prm["fluid_density"] * total))
        row["tube-wave speed, dura alone [m/s]"] = math.sqrt(A_sas / (prm["fluid_density"] * C_dura))
        keys = (f"fluid.mean_pressure_level_{lv}", f"sections.dura_radial_{lv}",
                f"sections.cord_radial_{lv}")
        if all(k in c for k in keys):
            p = c[keys[0]]
            meas = {}
            for part, dA in (("dura", 2 * math.pi * a * c[keys[1]]),
                             ("cord (radial and axial motion)", -2 * math.pi * R * c[keys[2]])):
                slope, _, r2 = linear_fit(p, dA)
                meas[part] = {"dA/dp [m^2/Pa]": slope, "r2": r2}
            row["measured"] = meas
            total_m = sum(v["dA/dp [m^2/Pa]"] for v in meas.values())
            row["tube-wave speed, measured compliance [m/s]"] = (
                math.sqrt(A_sas / (prm["fluid_density"] * total_m)) if total_m > 0 else math.nan)
        out[lv] = row
    return out


def dura_compliance(params: dict, a: float) -> float:
    """dA/dp per unit length [m^2/Pa] of the dural tube of radius ``a`` [m]:
    the membrane's hoop stiffness in plane stress with the axial strain held,
    plus the epidural support k^e, 2 pi a / (E^d xi / ((1 - nu^2) a^2) + k^e)."""
    E, nu, xi = params["dura_youngs_modulus"], params["dura_poisson_ratio"], params["dura_thickness"]
    return 2 * math.pi * a / (E * xi / ((1 - nu ** 2) * a ** 2) + P.epidural_support(params))


def compliance_0d(params: dict, d: dict) -> dict:
    """0D estimates from the parameters and the cns dimensions ``d`` alone:
    brain storage c V^p, the spinal dural tube's compliance (membrane hoop
    stiffness in plane stress with the axial strain held, plus the epidural
    support k^e), the Moens-Korteweg wave speed of the tube and the RC time
    constant C/beta."""
    a, L = d["dura_radius"], d["dura_length"]
    dAdp = dura_compliance(params, a)                                     # [m^2/Pa]
    V_p = 4.0 / 3.0 * math.pi * d["brain_r"] ** 2 * d["brain_z"]
    C_brain = params["storage_coefficient"] * V_p
    C_spine = dAdp * L
    # the brain pushes CSF out only by moving its surface against the Sigma^c
    # springs: a compliance A_c / k^c in series with the spine's
    e = math.sqrt(1 - (d["brain_z"] / d["brain_r"]) ** 2)
    A_c = 2 * math.pi * d["brain_r"] ** 2 * (1 + (1 - e ** 2) / e * math.atanh(e))
    C_w = A_c / params["trabecular_stiffness"]
    C_out = 1 / (1 / C_w + 1 / C_spine)
    out = {"brain storage c V^p [mL/Pa]": C_brain / ML, "dural tube [mL/Pa]": C_spine / ML,
           "total C [mL/Pa]": (C_brain + C_spine) / ML,
           "time constant C/beta [s]": (C_brain + C_spine) / params["absorption_coefficient"],
           "brain surface on Sigma^c springs A_c/k^c [mL/Pa]": C_w / ML,
           "quasi-static share of the blood volume leaving through the FM":
               C_out / (C_out + C_brain)}
    for name, rc in (("cervical", d["cord_radius_cervical"]), ("thoracic", d["cord_radius_thoracic"])):
        A = math.pi * (a ** 2 - rc ** 2)
        out[f"Moens-Korteweg PWS {name} [m/s]"] = math.sqrt(A / (params["fluid_density"] * dAdp))
    return out


# ---------------------------------------------------------- physiological
def cord_motion(data: dict, n: int, dt: float):
    """(level, displacement [m], velocity [m/s]) over the last ``n`` samples
    of each cord level in ``data`` (the velocity by differences, reaching one
    sample back where there is one)."""
    for lv in CORD_LEVELS:
        key = f"poroelastic.displacement_{lv}"
        if key not in data:
            continue
        full = data[key]
        d = full[-n:]
        v = np.diff(full[-n - 1:]) / dt if len(full) > n else np.diff(d, prepend=d[0]) / dt
        yield lv, d, v


def analyse_physiological(data: dict, cfg: dict, n: int) -> dict:
    period, dt = cfg["time"]["cycle_period"], cfg["time"]["dt"]
    c = one_cycle(data, n)
    t = c["time"] - (c["time"][0] - dt)          # time in the cycle, dt .. T
    out = {"analysed cycle": [float(c["time"][0] - dt), float(c["time"][-1])]}
    qb = c["blood_inflow"] / ML
    q_fm = c["fluid.flow_rate_foramen_magnum"] / ML
    sv_blood = 0.5 * float(np.abs(qb).sum()) * dt
    out["blood"] = {"stroke volume [mL]": sv_blood, "peak inflow [mL/s]": float(qb.max())}
    flows = {s: c[f"fluid.flow_rate_{s}"] / ML for s in SECTIONS if f"fluid.flow_rate_{s}" in c}
    sv = {s.replace("level_", ""): 0.5 * float(np.abs(q).sum()) * dt for s, q in flows.items()}
    out["stroke volume [mL]"] = sv
    out["stroke volume / blood stroke volume"] = {k: v / sv_blood for k, v in sv.items()}
    out["flow harmonics [mL/s]"] = {s.replace("level_", ""): [abs(harmonic(t, q, period, k))
                                                             for k in range(1, HARMONICS + 1)]
                                    for s, q in flows.items()}
    out["foramen magnum"] = {"peak craniocaudal flow [mL/s]": float(-q_fm.min()),
                             "peak caudocranial flow [mL/s]": float(q_fm.max()),
                             "net volume over the cycle [mL]": float(q_fm.sum() * dt),
                             "lag of peak craniocaudal flow behind peak blood inflow [s]":
                                 _peak_time(t, q_fm) - float(t[int(np.argmax(qb))])}
    spinal = {s: q for s, q in flows.items() if s != "foramen_magnum"}
    out["pulse wave"] = pulse_wave_speed_peak_times(t, spinal, period)
    out["pulse wave, first-harmonic phase"] = pulse_wave_speed_phase(t, spinal, period)
    # L3 lies below the conus, 100 mm above the closed caudal end: the flow
    # there is small and near a node of the reflected wave; the fit without it
    cord_levels = {s: q for s, q in spinal.items() if s != "level_L3"}
    out["pulse wave C2-L1"] = pulse_wave_speed_peak_times(t, cord_levels, period)
    out["pulse wave C2-L1, first-harmonic phase"] = pulse_wave_speed_phase(t, cord_levels, period)
    # pressures
    pres = {s: c[f"fluid.mean_pressure_{s}"] for s in SECTIONS if f"fluid.mean_pressure_{s}" in c}
    p_fm = pres["foramen_magnum"]
    out["pressure"] = {s.replace("level_", ""): {
        "min [Pa]": float(p.min()), "max [Pa]": float(p.max()), "amplitude [Pa]": float(np.ptp(p)),
        "relative to FM min [Pa]": float((p - p_fm).min()),
        "relative to FM max [Pa]": float((p - p_fm).max())} for s, p in pres.items()}
    rel = [max(abs(v["relative to FM min [Pa]"]), abs(v["relative to FM max [Pa]"]))
           for v in out["pressure"].values()]
    out["max |pressure relative to FM| [Pa]"] = float(max(rel))
    # cord
    cord = {}
    for lv, d, v in cord_motion(data, n, dt):
        cord[lv] = {"peak craniocaudal displacement from cycle start [mm]": float((d[0] - d).max() * 1e3),
                    "peak-to-peak displacement [mm]": float(np.ptp(d) * 1e3),
                    "mean displacement [mm]": float(d.mean() * 1e3),
                    "peak-to-peak velocity [mm/s]": float(np.ptp(v) * 1e3)}
    out["cord"] = cord
    # SAS cross-section area
    area = {}
    for lv in T.SPINAL_LEVELS:
        key = f"sections.sas_area_{lv}"
        if key in c:
            A = c[key]
            area[lv] = {"max % change (seed's definition)": float(abs(A.max() - A[0]) / A[0] * 100),
                        "peak-to-peak % change": float(np.ptp(A) / A[0] * 100),
                        "dura radial peak-to-peak [um]": float(np.ptp(c[f"sections.dura_radial_{lv}"]) * 1e6)}
    out["sas area"] = area
    p_fm = c["fluid.mean_pressure_foramen_magnum"]
    out["fm pressure envelope mean [Pa]"] = float(0.5 * (p_fm.max() + p_fm.min()))
    icp = c["poroelastic.icp"]
    out["icp"] = {"max [Pa]": float(icp.max()), "min [Pa]": float(icp.min()), "mean [Pa]": float(icp.mean()),
                  "envelope mean [Pa]": float(0.5 * (icp.max() + icp.min())),
                  "amplitude [Pa]": float(np.ptp(icp))}
    if "fluid.mean_pressure_absorption" in c:
        out["valve threshold p_th [Pa]"] = float(c["fluid.mean_pressure_absorption"].max())
    else:
        out["valve threshold p_th [Pa]"] = math.nan
    out["0D"] = compliance_0d(cfg["parameters"], cfg["geometry"]["dimensions"])
    out["compliance budget"] = compliance_budget(c, cfg)
    out["expectations"] = _physiological_expectations(out)
    return out


def within(v, lo, hi):
    """Whether lo <= v <= hi (a nan is not)."""
    return bool(lo <= v <= hi) if v == v else False


def _physiological_expectations(r: dict) -> dict:
    e = {}
    if "C2" in r["cord"]:
        c2 = r["cord"]["C2"]
        e["cord peak displacement at C2 in 0.2-0.9 mm"] = within(
            c2["peak craniocaudal displacement from cycle start [mm]"], 0.2, 0.9)
        e["cord p2p velocity at C2 in 3-12 mm/s"] = within(c2["peak-to-peak velocity [mm/s]"], 3, 12)
        p2p = [r["cord"][lv]["peak-to-peak displacement [mm]"] for lv in CORD_LEVELS if lv in r["cord"]]
        e["cord displacement decreasing craniocaudally"] = bool(np.all(np.diff(p2p) <= 0))
    ratio = r["stroke volume / blood stroke volume"]
    e["stroke volume at FM and C2 >= 25 % of blood's"] = bool(
        ratio.get("foramen_magnum", 0) >= 0.25 and ratio.get("C2", 0) >= 0.25)
    sv = [r["stroke volume [mL]"][lv] for lv in ("T1", "T5", "T10", "L1", "L3") if lv in r["stroke volume [mL]"]]
    e["stroke volume falling through thoracic and lumbar SAS"] = bool(np.all(np.diff(sv) <= 0))
    pw = r["pulse wave"]
    e["PWS within 1.19-9.19 m/s"] = within(pw["pws [m/s]"], 1.19, 9.19)
    e["monotonic peak times"] = pw["monotonic peak times"]
    return e


# --------------------------------------------------------------- injection
def cycle_envelopes(t: np.ndarray, q: np.ndarray, n: int):
    """(cycle mid-times, upper, lower, mean of the two) over whole cycles."""
    m = len(q) // n
    qq = q[: m * n].reshape(m, n)
    tt = t[: m * n].reshape(m, n)
    up, lo = qq.max(axis=1), qq.min(axis=1)
    return tt.mean(axis=1), up, lo, 0.5 * (up + lo)


def exponential_fit(t, y, t0, y_inf=None):
    """y = y_inf + A exp(-(t - t0)/tau): dict of the fit and its r^2. With
    ``y_inf`` given the asymptote is fixed (a rise against the control run
    recovers towards 0): over a window much shorter than tau a free
    asymptote makes tau unidentifiable (the fit tends to a line)."""
    from scipy.optimize import curve_fit
    t, y = np.asarray(t, float), np.asarray(y, float)
    fixed = y_inf is not None

    def f(x, *p):
        a, (A, tau) = (y_inf, p) if fixed else (p[0], p[1:])
        return a + A * np.exp(-(x - t0) / tau)
    a0 = y_inf if fixed else float(y[-1])
    guess = (float(y[0] - a0), max(float(t[-1] - t0) / 2, 1.0))
    p0 = guess if fixed else (a0,) + guess
    try:
        p, _ = curve_fit(f, t, y, p0=p0, maxfev=20000)
    except RuntimeError as exc:
        return {"error": str(exc)}
    res = y - f(t, *p)
    tot = float(((y - y.mean()) ** 2).sum())
    y_inf, A, tau = (y_inf, *p) if fixed else p
    return {"y_inf [Pa]": float(y_inf), "amplitude [Pa]": float(A), "tau [s]": float(tau),
            "asymptote": "fixed" if fixed else "fitted",
            "r2": 1 - float((res ** 2).sum()) / tot if tot > 0 else math.nan, "t0 [s]": float(t0)}


def analyse_injection(data: dict, cfg: dict, n: int, start: dict | None,
                      control: dict | None = None) -> dict:
    """Injection quantities. Rises are taken against the checkpoint's
    last-cycle envelope means (constant baselines) and, when the series of a
    ``control`` run (same checkpoint, no injection) is given, against its
    envelope means cycle by cycle: the periodic state still drifts slowly
    (the brain's interior pore pressure consolidates over hundreds of cycles),
    and the control removes that drift."""
    par, dt = cfg["parameters"], cfg["time"]["dt"]
    t = data["time"]
    icp = data["poroelastic.icp"]
    tm, up, lo, mid = cycle_envelopes(t, icp, n)
    base = float(start["icp_envelope_mean"]) if start else float(mid[0])
    ctrl = None
    if control is not None and len(control.get("time", [])) >= n:
        _, _, _, c_icp = cycle_envelopes(control["time"], control["poroelastic.icp"], n)
        _, _, _, c_fm = cycle_envelopes(control["time"], control["fluid.mean_pressure_foramen_magnum"], n)
        ctrl = (c_icp, c_fm)
    t_end = par["injection_start"] + par["injection_duration"]
    k_end = int(np.argmin(np.abs((tm + 0.5 * cfg["time"]["cycle_period"]) - t_end)))
    finished = bool(t[-1] >= t_end - 1e-9)
    rise = float(mid[k_end] - base) if finished else math.nan
    # the CSF side: the FM cross-section pressure's envelope mean (the brain's
    # interior pore pressure lags it: tiny permeability, Sigma^c springs)
    _, _, _, mid_fm = cycle_envelopes(t, data["fluid.mean_pressure_foramen_magnum"], n)
    base_fm = float(start["fm_pressure_envelope_mean"]) if start and "fm_pressure_envelope_mean" in start \
        else float(mid_fm[0])
    rise_fm = float(mid_fm[k_end] - base_fm) if finished else math.nan
    vs_control = {}
    if ctrl is not None:
        m = min(len(mid), len(ctrl[0]))
        covered = finished and k_end < m
        rise_c = mid[:m] - ctrl[0][:m]   # the ICP rise against the control, per common cycle
        vs_control = {
            "control covers the end of the injection": bool(covered),
            "control simulated until [s]": float(control["time"][-1]),
            "ICP rise at the end of the injection vs control [Pa]":
                float(rise_c[k_end]) if covered else math.nan,
            "CSF pressure rise at the FM at the end of the injection vs control [Pa]":
                float(mid_fm[k_end] - ctrl[1][k_end]) if covered else math.nan,
            "drift of the control's ICP envelope mean over the injection [Pa]":
                float(ctrl[0][min(k_end, m - 1)] - base)}
        after = tm[:m] > t_end
        if after.sum() >= 20:
            vs_control["recovery fit vs control"] = exponential_fit(tm[:m][after], rise_c[after], t_end)
            vs_control["recovery fit vs control, towards 0"] = exponential_fit(
                tm[:m][after], rise_c[after], t_end, 0.0)
            if covered:
                # how much of the rise is gone by the last cycle both runs cover
                vs_control["ICP rise at the last common cycle vs control [Pa]"] = float(rise_c[-1])
                vs_control["fraction of the rise recovered by then"] = 1.0 - float(rise_c[-1] / rise_c[k_end])
                # the valve's duty: what it absorbs over the relaxation against an
                # always-open valve at the same mean CSF pressure rise (beta * rise)
                fm_rise = float(np.mean((mid_fm[:m] - ctrl[1][:m])[after]))
                vs_control["mean CSF pressure rise at the FM over the relaxation vs control [Pa]"] = fm_rise
    q_in = data.get("fluid.injection_rate_ml_per_s", np.zeros_like(t))
    q_out = data.get("valve.absorption_rate_ml_per_s", np.zeros_like(t))
    V_in, V_out = np.cumsum(q_in) * dt, np.cumsum(q_out) * dt
    i_end = int(np.argmin(np.abs(t - t_end)))
    fm = np.cumsum(data["fluid.flow_rate_foramen_magnum"] / ML) * dt
    out = {"baseline ICP (envelope mean, last physiological cycle) [Pa]": base,
           "injected volume [mL]": par["injection_volume"] / ML,
           "end of injection [s]": t_end,
           "injection finished": finished,
           "ICP rise at the end of the injection [Pa]": rise,
           "CSF pressure rise at the FM at the end of the injection [Pa]": rise_fm,
           "upper-envelope rise at the end of the injection [Pa]": float(up[k_end] - (start or {}).get("icp_max", up[0])),
           "max envelope-mean ICP [Pa]": float(mid.max()),
           "absorbed volume at the end of the injection [mL]": float(V_out[i_end]),
           "absorbed volume at the end [mL]": float(V_out[-1]),
           "peak absorption rate [mL/s]": float(q_out.max()),
           "cumulative caudocranial FM flow at the end of the injection [mL]": float(fm[i_end]),
           "cumulative caudocranial FM flow at the end [mL]": float(fm[-1]),
           "simulated until [s]": float(t[-1]), **vs_control}
    after = tm > t_end
    if after.sum() >= 20:   # a time constant of minutes needs tens of cycles of recovery
        out["recovery fit"] = exponential_fit(tm[after], mid[after], t_end)
    relax = t > t_end
    if relax.any() and "mean CSF pressure rise at the FM over the relaxation vs control [Pa]" in out:
        open_valve = par["absorption_coefficient"] * out[
            "mean CSF pressure rise at the FM over the relaxation vs control [Pa]"] / ML
        out["mean absorption rate over the relaxation [mL/s]"] = float(q_out[relax].mean())
        out["always-open valve at that rise, beta * rise [mL/s]"] = float(open_valve)
    out["seed ICP rise [Pa]"] = SEED["icp_rise_1ml"] if par["injection_volume"] < 3 * ML else SEED["icp_rise_5ml"]
    best = out.get("ICP rise at the end of the injection vs control [Pa]", math.nan)
    out["ICP rise [Pa] (vs control if available)"] = best if best == best else rise
    out["rise / seed's"] = out["ICP rise [Pa] (vs control if available)"] / out["seed ICP rise [Pa]"]
    beta = par["absorption_coefficient"]
    rise_b = out["ICP rise [Pa] (vs control if available)"]
    fm_b = out.get("CSF pressure rise at the FM at the end of the injection vs control [Pa]", math.nan)
    fm_b = fm_b if fm_b == fm_b else rise_fm
    if rise_b > 0:   # the rises vs control when there is one
        C = (V_in[i_end] - V_out[i_end]) / rise_b           # [mL/Pa]
        C_fm = (V_in[i_end] - V_out[i_end]) / fm_b if fm_b > 0 else math.nan
        out["0D"] = {"compliance from the injection (V_inj - V_abs)/rise [mL/Pa]": float(C),
                     "time constant C/beta [s]": float(C * ML / beta),
                     "compliance from the CSF pressure rise at the FM [mL/Pa]": float(C_fm),
                     "time constant C_FM/beta [s]": float(C_fm * ML / beta),
                     "from the parameters": compliance_0d(par, cfg["geometry"]["dimensions"])}
    return out
