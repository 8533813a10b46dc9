"""Time functions that drive a scene.

The cardiac driver is the seed's net blood inflow into the cranium (Appendix
"Net volumetric blood inflow rate waveform"): a zero-mean 10-mode Fourier
series with period T = 1 s, coefficients in mL/s.
"""
from __future__ import annotations

import numpy as np

ML = 1.0e-6  # m^3 per mL

#: (a_i, b_i) [mL/s], i = 1..10, from the seed's Table of Fourier coefficients
BLOOD_INFLOW_COEFFICIENTS = np.array([
    (1.008215143966994901e+00, 3.787753451108464105e+00),
    (-7.521266158330649887e-01, 2.232640605779177349e+00),
    (-8.586527995796720916e-01, -6.299092534259220884e-01),
    (-7.065404791857486089e-01, -4.959180340725628184e-01),
    (1.154078611129339436e-01, -5.773618472861138571e-01),
    (2.081760182478301999e-01, 3.753691557808264179e-02),
    (8.410528156592810944e-03, 2.553747820668448298e-02),
    (3.487466385732233221e-02, -1.399880099510104969e-02),
    (2.907814295856339726e-02, 2.452296492753268353e-02),
    (1.056115396522858774e-02, 6.512830110700565456e-02),
])
CARDIAC_PERIOD = 1.0  # s
BLOOD_INFLOW_PEAK_ML = 8.414  # mL/s, max of the series (at t = 0.164 s; tests/test_signals.py)


def _phases(t, period):
    """(i omega t for every mode i, i omega) with omega = 2 pi / period."""
    iw = np.arange(1, 11) * 2.0 * np.pi / period
    return np.multiply.outer(np.asarray(t, dtype=float), iw), iw


def blood_inflow_ml(t, period: float = CARDIAC_PERIOD):
    """Net blood inflow rate Q^blood(t) [mL/s]."""
    phase, _ = _phases(t, period)
    a, b = BLOOD_INFLOW_COEFFICIENTS.T
    return np.cos(phase) @ a + np.sin(phase) @ b


def blood_inflow(t, period: float = CARDIAC_PERIOD):
    """Net blood inflow rate Q^blood(t) [m^3/s]."""
    return blood_inflow_ml(t, period) * ML


def cumulative_blood_inflow_ml(t, period: float = CARDIAC_PERIOD):
    """Exact integral of Q^blood from 0 to t [mL]."""
    phase, iw = _phases(t, period)
    a, b = BLOOD_INFLOW_COEFFICIENTS.T
    return np.sin(phase) @ (a / iw) + (1.0 - np.cos(phase)) @ (b / iw)


def injection_rate(params, t: float) -> float:
    """Constant injection rate Q^injt(t) [m^3/s] inside the injection window."""
    t0, T = params["injection_start"], params["injection_duration"]
    return params["injection_volume"] / T if t0 < t <= t0 + T else 0.0


def open_end_pressure(params, t: float) -> float:
    """CSF pressure deviation [Pa] on an open cranial end: the cardiac
    waveform Q^blood(t) scaled so that its maximum is the amplitude."""
    return params["open_end_pressure_amplitude"] * float(blood_inflow_ml(t)) / BLOOD_INFLOW_PEAK_ML
