"""The study's quantities over a run's last cycle (docs/study.md): the
errors of the quantities of interest against the reference, the pulse wave
speed, the scalar quantities of each run (:data:`SCALARS`), and their observed
orders and Richardson estimates level by level (:func:`convergence`).
"""
from __future__ import annotations

import math

import numpy as np

from foundation.signals import ML  # m^3 per mL
from partitioned.experiments.physiology_analysis import harmonic

#: quantities of interest: label -> recorded quantity
QOIS = {"flow_FM": "fluid.flow_rate_foramen_magnum", "flow_C2": "fluid.flow_rate_level_C2",
        "ICP": "poroelastic.icp", "cord_C2": "poroelastic.displacement_C2"}


def pulse_wave_speed(times, quantities: list[dict], period: float) -> float:
    """PWS [m/s] along the spinal SAS: the phase lag of the first cardiac
    harmonic of the flow at each spinal level (``foundation.tags.
    LEVEL_DEPTH``), least-squares delay per depth, over the samples given
    (one cycle, uniform steps). nan with fewer than two levels."""
    from foundation.tags import LEVEL_DEPTH
    t = np.asarray(times)
    depth, delay = [], []
    for level, z in sorted(LEVEL_DEPTH.items(), key=lambda kv: kv[1]):
        key = f"fluid.flow_rate_level_{level}"
        if not quantities or key not in quantities[0]:
            continue
        c = harmonic(t, [row[key] for row in quantities], period)
        depth.append(z)
        delay.append(-np.angle(c))
    if len(depth) < 2:
        return math.nan
    phase = np.unwrap(np.array(delay))
    slope = np.polyfit(np.array(depth), phase * period / (2 * np.pi), 1)[0]  # s/m
    return abs(1.0 / slope) if slope != 0 else math.inf


def last_cycle(times, period: float):
    t_end = times[-1]
    return [i for i, t in enumerate(times) if t > t_end - period + 1e-9 * period]


def quantity_errors(run_times, run_q, ref_times, ref_q, period: float,
                    pws: bool = True) -> dict:
    """QoI errors over the last cycle (see the module docstring); the PWS
    only with ``pws`` (a whole cardiac cycle: its first harmonic)."""
    ref_by_time = {round(t, 9): q for t, q in zip(ref_times, ref_q)}
    idx = [i for i in last_cycle(run_times, period) if round(run_times[i], 9) in ref_by_time]
    out = {}
    if not idx:
        return out
    t = [run_times[i] for i in idx]
    a = [run_q[i] for i in idx]
    b = [ref_by_time[round(ti, 9)] for ti in t]
    for label, key in QOIS.items():
        if key not in b[0]:
            continue
        qa = np.array([q[key] for q in a])
        qb = np.array([q[key] for q in b])
        scale = np.sqrt(np.mean((qb - qb.mean()) ** 2))
        rms = float(np.sqrt(np.mean((qa - qb) ** 2)))
        out[f"error_{label}"] = rms / scale if scale > 0 else math.nan
    pa, pb = (pulse_wave_speed(t, a, period), pulse_wave_speed(t, b, period)) if pws \
        else (math.nan, math.nan)
    if math.isfinite(pb):
        out["error_PWS"] = abs(pa - pb) / pb
        out["PWS_m_per_s"] = pa
    return out


#: a run's scalar quantities over its last cycle (:func:`scalar_quantities`):
#: column -> what it is
SCALARS = {"value_ICP_amplitude_Pa": "ICP peak-to-peak [Pa]",
           "value_SV_FM_mL": "stroke volume at the foramen magnum, 1/2 the integral of |Q| [mL]",
           "value_SV_C2_mL": "stroke volume at C2 [mL]",
           "value_PWS_m_per_s": "pulse wave speed (first cardiac harmonic) [m/s]",
           "value_cord_C2_mm": "cord displacement at C2, peak-to-peak [mm]"}


def scalar_quantities(times, quantities, period: float, pws: bool = True) -> dict:
    """:data:`SCALARS` of one run over its last cycle (its own steps, uniform
    dt); the PWS only with ``pws`` (a whole cardiac cycle); a quantity the
    scene does not record is left out."""
    idx = last_cycle(times, period)
    if len(idx) < 2:
        return {}
    t = [times[i] for i in idx]
    q = [quantities[i] for i in idx]
    dt = t[1] - t[0]

    def series(key):
        return np.array([row[key] for row in q]) if key in q[0] else None
    out = {}
    for col, key, f in (("value_ICP_amplitude_Pa", "poroelastic.icp", np.ptp),
                        ("value_SV_FM_mL", "fluid.flow_rate_foramen_magnum",
                         lambda a: 0.5 * np.abs(a).sum() * dt / ML),
                        ("value_SV_C2_mL", "fluid.flow_rate_level_C2",
                         lambda a: 0.5 * np.abs(a).sum() * dt / ML),
                        ("value_cord_C2_mm", "poroelastic.displacement_C2",
                         lambda a: np.ptp(a) * 1e3)):
        a = series(key)
        if a is not None:
            out[col] = float(f(a))
    if pws:
        out["value_PWS_m_per_s"] = pulse_wave_speed(t, q, period)
    return out


def observed_order(coarse: float, medium: float, fine: float, ratio: float = 2.0):
    """(p, Richardson estimate) of a quantity at three levels refined by
    ``ratio``: p = log(|q_c - q_m| / |q_m - q_f|) / log(ratio) and
    q_f + (q_f - q_m) / (ratio^p - 1); (nan, nan) where the differences change
    sign or vanish (not in the asymptotic range: no order to observe) or p <= 0."""
    d1, d2 = coarse - medium, medium - fine
    if not all(map(math.isfinite, (d1, d2))) or d1 * d2 <= 0:
        return math.nan, math.nan
    p = math.log(abs(d1 / d2)) / math.log(ratio)
    if p <= 0:
        return p, math.nan
    return p, fine - d2 / (ratio ** p - 1)


def convergence(rows, scene_level: int = 0) -> list[dict]:
    """Per scalar quantity (:data:`SCALARS`) of the monolithic runs (levels
    and the reference, consecutive levels refined by 2): its value per level,
    the observed order of every three consecutive levels, the Richardson
    estimate of the finest three and the uncertainty of the scene's level,
    |q_scene - q_Richardson| / |q_Richardson| (nan without an order)."""
    runs = sorted((r for r in rows if r["kind"] in ("monolithic", "reference")
                   and r.get("status") == "ok"), key=lambda r: r["level"])
    levels = [r["level"] for r in runs]
    out = []
    for col, what in SCALARS.items():
        values = [r.get(col, math.nan) for r in runs]
        if not any(math.isfinite(v) for v in values):
            continue
        orders = [observed_order(*values[i:i + 3]) for i in range(len(values) - 2)]
        p, rich = orders[-1] if orders else (math.nan, math.nan)
        at = values[levels.index(scene_level)] if scene_level in levels else math.nan
        out.append({"quantity": col, "what": what, "levels": levels, "values": values,
                    "orders": [o for o, _ in orders], "richardson": rich, "order": p,
                    "uncertainty": abs(at - rich) / abs(rich) if rich else math.nan})
    return out
