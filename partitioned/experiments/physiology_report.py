"""``report.md`` of the seed's study (:mod:`partitioned.experiments.physiology`):
the numbers of :mod:`~partitioned.experiments.physiology_analysis` beside the
seed's and the expected ranges (docs/model.md §6), with the figures of
:mod:`~partitioned.experiments.physiology_figures`.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from partitioned.experiments.physiology_analysis import SEED, within
from partitioned.experiments.physiology_figures import figures_injection, figures_physiological

def _fmt(v, digits=3):
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return "nan" if v != v else f"{v:.{digits}g}"
    return str(v)


def _row(what, model, seed, rng, verdict=""):
    return f"| {what} | {_fmt(model)} | {seed} | {rng} | {verdict} |"


def _verdict(v, lo, hi):
    return "within" if within(v, lo, hi) else "**outside**"


def report_physiological(res: dict) -> list[str]:
    L = ["| quantity | this model | seed | range (source) | |", "|---|---|---|---|---|"]
    pw = res["pulse wave"]
    L.append(_row(f"PWS, peak craniocaudal flow fit over {', '.join(pw['levels'])} [m/s] (r² {pw['r2']:.3f})",
                  pw["pws [m/s]"], SEED["pws"], "1.19-9.19 (in vivo)",
                  _verdict(pw["pws [m/s]"], 1.19, 9.19) + (", **not a line** (r² < 0.8)" if pw["r2"] < 0.8 else "")))
    L.append(_row("monotonic peak times C2 -> L3", pw["monotonic peak times"], "yes", "", ""))
    pc = res["pulse wave C2-L1"]
    L.append(_row(f"PWS without L3 (C2-L1) [m/s] (r² {pc['r2']:.3f}; monotonic: {_fmt(pc['monotonic peak times'])})",
                  pc["pws [m/s]"], SEED["pws"], "1.19-9.19 (in vivo)", _verdict(pc["pws [m/s]"], 1.19, 9.19)))
    for key, what in (("pulse wave, first-harmonic phase", "all nine levels"),
                      ("pulse wave C2-L1, first-harmonic phase", "C2-L1")):
        if key in res:
            ph = res[key]
            L.append(_row(f"PWS, first-harmonic phase fit over {what} [m/s] (r² {ph['r2']:.3f})",
                          ph["pws [m/s]"], SEED["pws"], "1.19-9.19 (in vivo)",
                          _verdict(ph["pws [m/s]"], 1.19, 9.19)
                          + (", **not a line** (r² < 0.8)" if ph["r2"] < 0.8 else "")))
    mk = res["0D"]
    L.append(_row("Moens-Korteweg PWS of the dural tube (0D) [m/s]",
                  f"{mk['Moens-Korteweg PWS cervical [m/s]']:.2f} cervical, "
                  f"{mk['Moens-Korteweg PWS thoracic [m/s]']:.2f} thoracic", "", "docs/model.md §6: 4.5-5.5", ""))
    L.append(_row("0D: quasi-static share of the blood volume leaving the cranium (springs + spine vs storage)",
                  mk["quasi-static share of the blood volume leaving through the FM"], "", "", ""))
    ratio = res["stroke volume / blood stroke volume"]
    for k in ("foramen_magnum", "C2"):
        if k in ratio:
            L.append(_row(f"CSF stroke volume / blood stroke volume at {k}", ratio[k], "",
                          ">= 0.25 (docs/model.md §6)", _verdict(ratio[k], 0.25, math.inf)))
    L.append(_row("blood stroke volume [mL]", res["blood"]["stroke volume [mL]"], "", "", ""))
    for k, amps in res.get("flow harmonics [mL/s]", {}).items():
        if k in ("foramen_magnum", "C2"):
            L.append(_row(f"CSF flow at {k}: amplitude of the cardiac harmonics 1-{len(amps)} "
                          "[mL/s]", " / ".join(f"{a:.3g}" for a in amps), "", "", ""))
    for lv, c in res["cord"].items():
        seed_v = SEED["cord_p2p_velocity"].get(lv, "")
        rng = "3-12 (window of docs/model.md §6); in vivo 5.8±2.0 C2/C3, 6.78±2.8 C5/C6" if lv in ("C2", "C3", "C5", "C6") else ""
        v = c["peak-to-peak velocity [mm/s]"]
        L.append(_row(f"cord peak-to-peak velocity {lv} [mm/s]", v, seed_v, rng,
                      _verdict(v, 3, 12) if lv == "C2" else ""))
    for lv, c in res["cord"].items():
        v = c["peak craniocaudal displacement from cycle start [mm]"]
        L.append(_row(f"cord peak craniocaudal displacement {lv} [mm] (p2p {c['peak-to-peak displacement [mm]']:.3g})",
                      v, "≈0.45 (cervical)" if lv == "C2" else "", "0.2-0.9 at C2 (window of docs/model.md §6)" if lv == "C2" else "",
                      _verdict(v, 0.2, 0.9) if lv == "C2" else ""))
    for lv, a in res["sas area"].items():
        v = a["max % change (seed's definition)"]
        seed = "≈1" if lv in ("C2", "C3", "C5", "C6", "L1", "L3") else "0.5-1"
        L.append(_row(f"max % change of SAS area {lv}", v, seed, "0.5-1 (docs/model.md §6)", _verdict(v, 0.5, 1.0)))
    v = res["max |pressure relative to FM| [Pa]"]
    L.append(_row("max abs(p - p_FM) along the spinal SAS [Pa]", v, "≈150", "", f"{v / SEED['relative_pressure']:.2f} × the seed's"))
    amp = [res["pressure"][k]["amplitude [Pa]"] for k in res["pressure"]]
    L.append(_row("pressure amplitude FM -> L3 [Pa]", " / ".join(f"{a:.0f}" for a in amp),
                  "growing craniocaudally", "", "growing" if amp[-1] > amp[0] else "**not growing**"))
    L.append(_row("ICP amplitude (max - min) [Pa]", res["icp"]["amplitude [Pa]"], "", "", ""))
    L.append(_row("valve threshold p_th (max mean absorption-region pressure) [Pa]",
                  res["valve threshold p_th [Pa]"], "", "", ""))
    if "compliance budget" in res:
        L += ["", "Compliance budget of the spinal SAS per unit length, dA/dp [mm²/kPa] "
              "(docs/model.md, \"The spinal wave as a compliance budget\"): closed forms, and "
              "measured (least-squares slope over the cycle against the level's mean CSF pressure, r²):", "",
              "| level | dura: closed / measured (r²) | cord radial: closed | cord axial motion: closed, "
              "tethered (untethered bound) | cord, measured (r²) | tube-wave speed [m/s]: dura alone / "
              "closed forms / measured |", "|---|---|---|---|---|---|"]
        mm = 1e6 * 1e3   # m^2/Pa -> mm^2/kPa
        for lv, b in res["compliance budget"].items():
            cf, m = b["closed form [m^2/Pa]"], b.get("measured", {})
            md, mc = m.get("dura", {}), m.get("cord (radial and axial motion)", {})
            L.append(f"| {lv} | {cf['dura (membrane + epidural fat)'] * mm:.3g} / "
                     f"{md.get('dA/dp [m^2/Pa]', math.nan) * mm:.3g} ({md.get('r2', math.nan):.2f}) | "
                     f"{cf['cord radial (springs + undrained storage)'] * mm:.3g} | "
                     f"{cf['cord axial motion, tethered (nan: no axial support)'] * mm:.3g} "
                     f"({cf['cord axial motion, untethered bound A_c/E_u'] * mm:.3g}) | "
                     f"{mc.get('dA/dp [m^2/Pa]', math.nan) * mm:.3g} ({mc.get('r2', math.nan):.2f}) | "
                     f"{b['tube-wave speed, dura alone [m/s]']:.2f} / "
                     f"{b['tube-wave speed, closed forms [m/s]']:.2f} / "
                     f"{b.get('tube-wave speed, measured compliance [m/s]', math.nan):.2f} |")
    return L


def report_injection(res: dict, others: dict) -> list[str]:
    L = []
    if not res["injection finished"] or res["simulated until [s]"] < 299.0:
        L += [f"**The run stopped at t = {res['simulated until [s]']:g} s** (of 300 s): "
              + ("the injection did not finish, no rise is reported." if not res["injection finished"]
                 else "the recovery fit covers only the simulated part."), ""]
    L += ["| quantity | this model | seed | range (source) | |", "|---|---|---|---|---|"]
    if res["injected volume [mL]"] == 0:   # the control run: its drift, nothing to hold against the seed
        L.append(_row("control run (no injection): change of the ICP envelope mean by the end of the "
                      "injection window, vs the last physiological cycle [Pa]",
                      res["ICP rise at the end of the injection [Pa]"], "", "",
                      "the periodic state's slow drift the injections are measured against"))
        fit = res.get("recovery fit", {})
        if "tau [s]" in fit:
            base = res["baseline ICP (envelope mean, last physiological cycle) [Pa]"]
            L.append(_row(f"drift after {fit['t0 [s]']:g} s: exponential time constant [s] (fit r²); "
                          "its asymptote vs the last physiological cycle [Pa]",
                          f"{fit['tau [s]']:.0f} ({fit['r2']:.3f}); {fit['y_inf [Pa]'] - base:.1f}", "", "", ""))
        return L
    rise = res["ICP rise [Pa] (vs control if available)"]
    seed = res["seed ICP rise [Pa]"]
    how = "vs the control run" if res.get("ICP rise at the end of the injection vs control [Pa]", math.nan) == rise \
        else "vs the last physiological cycle"
    L.append(_row(f"ICP rise at the end of the {res['injected volume [mL]']:g} mL injection, {how} [Pa]", rise, seed,
                  f"{0.75 * seed:.0f}-{1.25 * seed:.0f} (±25 %, window of docs/model.md §6)", _verdict(rise, 0.75 * seed, 1.25 * seed)))
    L.append(_row("ICP rise vs the last physiological cycle (includes the state's drift) [Pa]",
                  res["ICP rise at the end of the injection [Pa]"], "", "", ""))
    if "drift of the control's ICP envelope mean over the injection [Pa]" in res:
        L.append(_row("drift of the control run's ICP over the injection [Pa]",
                      res["drift of the control's ICP envelope mean over the injection [Pa]"], "", "", ""))
        L.append(_row("CSF pressure rise at the FM vs control [Pa]",
                      res["CSF pressure rise at the FM at the end of the injection vs control [Pa]"], "", "", ""))
    for name, other in others.items():
        r_o = other.get("ICP rise [Pa] (vs control if available)")
        v_o = other.get("injected volume [mL]")
        if r_o and v_o and v_o != res["injected volume [mL]"]:
            big, small = (rise, r_o) if res["injected volume [mL]"] > v_o else (r_o, rise)
            L.append(_row(f"ratio of rises (5 mL / 1 mL; with {name})", big / small, SEED["ratio"],
                          "4.5-5.0 (window of docs/model.md §6)", _verdict(big / small, 4.5, 5.0)))
    window = res["simulated until [s]"] - res["end of injection [s]"]
    for key in ("recovery fit", "recovery fit vs control", "recovery fit vs control, towards 0"):
        fit = res.get(key, {})
        if "tau [s]" in fit:
            # a time constant far beyond the fitted window is no recovery, not a measurement
            slow = not 0 < fit["tau [s]"] < 10 * window
            L.append(_row(f"{key}: exponential time constant [s] (fit r²), fitted from {fit['t0 [s]']:g} s",
                          f"{fit['tau [s]']:.0f} ({fit['r2']:.3f})", "near-exponential", "",
                          "no measurable recovery (τ > 10 × the fitted window)" if slow else ""))
    if "fraction of the rise recovered by then" in res:
        L.append(_row("ICP rise vs control at the last common cycle [Pa]; fraction of the rise recovered",
                      f"{res['ICP rise at the last common cycle vs control [Pa]']:.1f}; "
                      f"{100 * res['fraction of the rise recovered by then']:.1f} %", "", "", ""))
    if "mean absorption rate over the relaxation [mL/s]" in res:
        a, b = (res["mean absorption rate over the relaxation [mL/s]"],
                res["always-open valve at that rise, beta * rise [mL/s]"])
        L.append(_row("valve over the relaxation: mean absorption rate / beta × mean FM pressure rise "
                      "(an always-open valve) [mL/min]",
                      f"{60 * a:.3g} / {60 * b:.3g} = {100 * a / b:.0f} %" if b > 0 else f"{60 * a:.3g} / –",
                      "", "", "p_th is the top of the pulsating pressure: the valve opens only at the pulse peaks"))
    if "0D" in res:
        z = res["0D"]
        L.append(_row("craniospinal compliance (V_inj - V_abs)/rise [mL/Pa]",
                      z["compliance from the injection (V_inj - V_abs)/rise [mL/Pa]"], "", "", ""))
        L.append(_row("0D time constant C/beta [s]", z["time constant C/beta [s]"], "", "", ""))
        L.append(_row("CSF pressure rise at the FM [Pa]; compliance from it [mL/Pa]; C_FM/beta [s]",
                      f"{res['CSF pressure rise at the FM at the end of the injection [Pa]']:.1f}; "
                      f"{z['compliance from the CSF pressure rise at the FM [mL/Pa]']:.3g}; "
                      f"{z['time constant C_FM/beta [s]']:.0f}", "", "", ""))
        p = z["from the parameters"]
        L.append(_row("0D compliance from the parameters (c V^p + dural tube) [mL/Pa]",
                      f"{p['total C [mL/Pa]']:.3g} ({p['brain storage c V^p [mL/Pa]']:.3g} + "
                      f"{p['dural tube [mL/Pa]']:.3g})", "", "", ""))
        L.append(_row("0D time constant from the parameters [s]", p["time constant C/beta [s]"], "", "", ""))
    L.append(_row("absorbed volume at the end of the injection / of the run [mL]",
                  f"{res['absorbed volume at the end of the injection [mL]']:.3g} / "
                  f"{res['absorbed volume at the end [mL]']:.3g}", "", "", ""))
    L.append(_row("cumulative caudocranial FM flow, end of injection / of the run [mL]",
                  f"{res['cumulative caudocranial FM flow at the end of the injection [mL]']:.3g} / "
                  f"{res['cumulative caudocranial FM flow at the end [mL]']:.3g}", "net caudocranial", "", ""))
    L.append(_row("CSF outflow resistance 1/beta [mmHg/(mL/min)]", 1 / 1.5e-11 / 133.322 * 1e-6 / 60,
                  "8.3", "healthy < 10-13", ""))
    return L


EXPLANATIONS = """
## How to read the deviations

The geometry is an idealised straight axisymmetric CNS, not the seed's
patient-specific one, and the modelling choices this run made in place of
anatomy the straight canal lacks are listed under *modelling choices* above
(docs/model.md explains each, with the seed's literal formulation one option
away). The expectations that hold or fail are listed with their numbers;
docs/model.md discusses the causes of each failure measured so far. In short:

* cord motion depends on the axial restraint (Σ^b, Σ^s supports): the seed's
  normal-only supports leave a straight column free to slide;
* flow amplitudes at the FM depend on the trabecular resistance in the
  cranial outflow path (basal cisterns open or trabecular) and on the brain's
  storage c V^p, which competes with the spinal compliance for the blood volume;
* the PWS follows the dural tube's compliance (Moens-Korteweg line above);
* the ICP rise follows the craniospinal compliance (0D line), i.e. c V^p plus
  the dural tube; the recovery time constant is that compliance over beta.
"""


def _sibling_injections(outdir: Path) -> dict:
    out = {}
    for p in sorted(Path(outdir).parent.glob("*/summary.json")):
        if p.parent == Path(outdir):
            continue
        try:
            s = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if s.get("protocol") == "injection" and isinstance(s.get("results"), dict):
            out[p.parent.name] = s["results"]
    return out


def write_report(outdir: Path, cfg: dict, info: dict, results: dict | None, data: dict | None, n: int):
    """Figures (their names into ``info["figures"]``) and report.md; the
    summary (info + results) is the time loop's (partitioned.outputs.write_summary)."""
    outdir = Path(outdir)
    figures = []
    if results is not None and data:
        try:
            fig = figures_physiological if info["protocol"] == "physiological" else figures_injection
            figures = fig(outdir, data, results, cfg, n)
        except Exception as exc:  # noqa: BLE001 (numbers are written without the figures)
            info["figure error"] = f"{type(exc).__name__}: {exc}"
    info["figures"] = figures
    L = [f"# {info['scene']}: {info['protocol']} run", "",
         f"Status: {info['status']}; {info['steps done']} steps of {cfg['time']['dt']} s, "
         f"solver {info['solver']}, {info['mesh']['processes']} process(es); mesh {info['mesh']['cells']} cells, "
         f"dofs {info['mesh']['dofs']}.", "",
         f"Wall time: build {info['build [s]']:.1f} s, time loop {info['time loop [s]']:.1f} s "
         f"({info['per step [ms]']['all']:.1f} ms per step: solve {info['per step [ms]']['solve']:.1f}, "
         f"quantities {info['per step [ms]']['quantities']:.1f}, output {info['per step [ms]']['output']:.1f}); "
         f"iterations per step {info['mean iterations per step']:.2f} (max {info['max iterations per step']})"
         + (f"; of the solve, the interface Jacobian set-up {info['interface Jacobian set-up [s]']:.1f} s, "
            f"{info['solve per step without the set-up [ms]']:.1f} ms per step without it"
            if "interface Jacobian set-up [s]" in info else "") + ".", "",
         "Modelling choices: " + ", ".join(f"{k} = {v}" for k, v in info["modelling choices"].items())
         + " (docs/model.md).", ""]
    if results is None:
        L.append("No results: " + info.get("analysis error", "the run stopped before a whole cycle."))
    elif info["protocol"] == "physiological":
        per = results["periodicity"]
        last = per["change per cycle"][-1] if per["change per cycle"] else {}
        L += [f"Periodicity: {per['cycles']} cycles, periodic within {per['tolerance']:g}: "
              f"{_fmt(per['periodic'])}; last change "
              + ", ".join(f"{k} {v:.2e}" for k, v in last.items() if k != "cycle") + ".",
              f"Analysed cycle: {results['analysed cycle'][0]:g}-{results['analysed cycle'][1]:g} s.", ""]
        L += report_physiological(results)
        L += ["", "Expectations (docs/model.md §6): " + "; ".join(f"{k}: {_fmt(v)}" for k, v in results["expectations"].items()) + "."]
    else:
        L.append(f"Started from {info['initial state']['file']} (t = 0 here = t = "
                 f"{info['initial state'].get('time', math.nan):g} s of the physiological run, "
                 f"periodic: {_fmt(bool(info['initial state'].get('periodic')))}); "
                 f"valve threshold p_th = {info['valve threshold p_th [Pa]']:.2f} Pa.")
        L.append("")
        L += report_injection(results, _sibling_injections(outdir))
    L += ["", "How converged these numbers are at this mesh and dt: `partitioned convergence` "
          "refines the protocol in space and in time apart (docs/model.md §6.4).",
          "", "Figures: " + ", ".join(figures), EXPLANATIONS]
    (outdir / "report.md").write_text("\n".join(L) + "\n")
