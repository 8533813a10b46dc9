"""Issue-4 performance figures on the default axisymmetric CNS scene.

Each method runs the scene from rest for ``--warmup-cycles`` cardiac cycles
and then ``--steps`` more steps, one after the other in this process on the
same subsolvers. Reported for the steps after the warm-up: mean/max coupling
iterations, wall time and its ratio to the monolithic run over the same
steps, and the difference to the monolithic solution; plus the interface
map's dominant eigenvalue and the largest stable constant relaxation factor.
Constant relaxation and Aitken are given that factor; a method that fails
is reported with its error.

    .venv-py3.11/bin/python benchmarks/cns_coupling.py [--steps 16] [--warmup-cycles 1]
        [--set section.key=value ...] [--output results/benchmarks/cns_coupling]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from partitioned import compare, stability
from partitioned.build import build_problem
from partitioned.config import load_config
from partitioned.scene import Scene
from partitioned.timeloop import make_solver, steps_of
from partitioned.verify import write_table

def run(cfg, problem, initial, n_warm, log_dir=None):
    """(iterations per step, seconds per step, solutions) of a whole run."""
    initial.restore()
    solver = make_solver(cfg, problem, log_dir)
    its, secs, sols = [], [], []
    for k, t in enumerate(steps_of(cfg)):
        t0 = time.perf_counter()
        try:
            its.append(solver.step(k, t).iterations)
        except Exception as exc:  # a failing method is a result
            return its, secs, sols, f"step {k}: {type(exc).__name__}: {str(exc)[:160]}"
        problem.advance(t)
        secs.append(time.perf_counter() - t0)
        if k >= n_warm:
            sols.append({n: s.solution.x.array.copy() for n, s in problem.subsolvers.items()})
    return its, secs, sols, "ok"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/cns.toml")
    ap.add_argument("--steps", type=int, default=16)
    ap.add_argument("--warmup-cycles", type=float, default=1.0)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--output", default="results/benchmarks/cns_coupling")
    args = ap.parse_args()
    cfg = load_config(args.config, args.overrides)
    n_warm = int(round(args.warmup_cycles * cfg["time"]["cycle_period"] / cfg["time"]["dt"]))
    cfg["time"]["end_time"] = cfg["time"]["start_time"] + (n_warm + args.steps) * cfg["time"]["dt"]
    problem = build_problem(cfg, Scene.from_config(cfg))
    initial = compare.InitialState(problem)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)

    lines, omegas = [], {}
    t1 = cfg["time"]["start_time"] + cfg["time"]["dt"]
    for scheme in ("serial", "parallel"):
        solver = make_solver(compare.variant_config(cfg, "partitioned", scheme), problem, None)
        lam = stability.dominant_eigenvalue(solver, t1)
        initial.restore()
        omegas[scheme] = stability.largest_stable_omega([lam])
        lines.append(f"{scheme}: dominant interface eigenvalue {lam.real:.4g}{lam.imag:+.3g}i, "
                     f"largest stable constant omega {omegas[scheme]:.3g}")
        print(lines[-1], flush=True)

    methods = [("monolithic", compare.variant_config(cfg, "monolithic")),
               # IQN-ILS as the config sets it (configs/cns.toml: keep every column)
               ("serial/iqn-ils", compare.variant_config(cfg, "partitioned", "serial")),
               ("serial/aitken", compare.variant_config(cfg, "partitioned", "serial", {
                   "type": "aitken", "omega": 0.9 * omegas["serial"], "max_omega": omegas["serial"]})),
               ("serial/constant", compare.variant_config(cfg, "partitioned", "serial", {
                   "type": "constant", "omega": 0.9 * omegas["serial"]}))]
    rows, ref = [], None
    for name, mcfg in methods:
        mcfg["solver"]["max_iterations"] = 3000
        mcfg["solver"]["divergence_factor"] = 1e12
        log = out / name.replace("/", "_") if name != "monolithic" else None
        if log:
            log.mkdir(exist_ok=True)
        its, secs, sols, status = run(mcfg, problem, initial, n_warm, log)
        after = slice(n_warm, None)
        row = {"method": name, "status": status, "first_step_iterations": its[0] if its else 0,
               "warmup_mean_iterations": float(np.mean(its[:n_warm])) if len(its) >= n_warm else float("nan"),
               "mean_iterations_after_warmup": float(np.mean(its[after])) if len(its) > n_warm else float("nan"),
               "max_iterations_after_warmup": int(max(its[after])) if len(its) > n_warm else 0,
               "seconds_after_warmup": float(np.sum(secs[after])) if len(secs) > n_warm else float("nan"),
               "seconds_total": float(np.sum(secs))}
        if name == "monolithic":
            ref = (row["seconds_after_warmup"], sols)
        elif status == "ok":
            row["time_ratio_to_monolithic"] = row["seconds_after_warmup"] / ref[0]
            row["max_rel_difference"] = max(
                float(np.linalg.norm(a[n] - b[n]) / max(np.linalg.norm(b[n]), 1e-300))
                for a, b in zip(sols, ref[1]) for n in b)
        rows.append(row)
        print(row, flush=True)
    write_table(rows, out / "cns_coupling")
    (out / "spectrum.txt").write_text("\n".join(lines) + "\n")
    print(f"written: {out}/cns_coupling.csv, cns_coupling.md, spectrum.txt")


if __name__ == "__main__":
    main()
