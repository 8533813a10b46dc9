"""Issue-4 performance figures on the default axisymmetric CNS scene.

After a first cardiac cycle (run monolithically, to reach the physiological
state), the monolithic reference and every partitioned variant run the same
steps from that state, one after the other in this process; the script
prints and writes (CSV + markdown) mean/max coupling iterations, wall time
and its ratio to the monolithic run, the error against it, and the interface
map's dominant eigenvalue with the largest stable constant relaxation factor.

    .venv-py3.11/bin/python benchmarks/cns_coupling.py [--steps 16] [--warmup-cycles 1]
        [--set section.key=value ...] [--output results/benchmarks/cns_coupling]
"""
from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

from partitioned import compare, stability
from partitioned.build import build_problem
from partitioned.config import load_config
from partitioned.scene import Scene
from partitioned.timeloop import make_solver, steps_of

VARIANTS = [("serial", {"type": "iqn-ils", "omega": 0.1, "reuse": 8}),
            ("serial", {"type": "aitken", "omega": 0.1}),
            ("serial", {"type": "constant", "omega": None}),   # omega from the spectrum
            ("parallel", {"type": "iqn-ils", "omega": 0.1, "reuse": 8})]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/cns.toml")
    ap.add_argument("--steps", type=int, default=16)
    ap.add_argument("--warmup-cycles", type=float, default=1.0)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--output", default="results/benchmarks/cns_coupling")
    args = ap.parse_args()
    cfg = load_config(args.config, args.overrides + ["solver.kind=monolithic"])
    t0 = time.perf_counter()
    problem = build_problem(cfg, Scene.from_config(cfg))
    print(f"build (mesh, submeshes, subsolvers, factorisations): {time.perf_counter() - t0:.2f} s")

    warm = copy.deepcopy(cfg)
    warm["time"]["end_time"] = cfg["time"]["start_time"] + args.warmup_cycles * cfg["time"]["cycle_period"]
    mono = make_solver(warm, problem, None)
    t0 = time.perf_counter()
    for k, t in enumerate(steps_of(warm)):
        mono.step(k, t)
        problem.advance(t)
    print(f"warm-up: {len(steps_of(warm))} monolithic steps in {time.perf_counter() - t0:.2f} s")

    cfg["time"]["start_time"] = warm["time"]["end_time"]
    cfg["time"]["end_time"] = cfg["time"]["start_time"] + args.steps * cfg["time"]["dt"]
    t = cfg["time"]["start_time"] + cfg["time"]["dt"]
    lines = []
    omegas = {}
    for scheme in ("serial", "parallel"):
        initial = compare.InitialState(problem)
        solver = make_solver(compare.variant_config(cfg, "partitioned", scheme), problem, None)
        lam = stability.dominant_eigenvalue(solver, t)
        initial.restore()
        omegas[scheme] = stability.largest_stable_omega([lam])
        lines.append(f"{scheme}: dominant interface eigenvalue {lam.real:.4g}{lam.imag:+.3g}i, "
                     f"largest stable constant omega {omegas[scheme]:.3g}")
        print(lines[-1])
    variants = []
    for scheme, acc in VARIANTS:
        acc = dict(acc)
        if acc["omega"] is None:
            acc["omega"] = 0.9 * omegas[scheme]
        variants.append((scheme, acc))
    out = Path(args.output)
    _, rows = compare.compare(cfg, problem, variants, steps=args.steps,
                              relative_tolerance=cfg["solver"]["relative_tolerance"],
                              max_iterations=cfg["solver"]["max_iterations"], outdir=out)
    mono_time = rows[0]["wall_time_s"]
    for r in rows:
        r["time_ratio_to_monolithic"] = r["wall_time_s"] / mono_time
    compare.write_comparison(rows, out, f"{cfg['scene']['name']}: {args.steps} steps after "
                                        f"{args.warmup_cycles:g} cycle(s)")
    (out / "spectrum.txt").write_text("\n".join(lines) + "\n")
    for r in rows:
        print(f"{r['method']:34s} mean its {r['mean_iterations']:6.1f} max {r['max_iterations']:4d} "
              f"time {r['wall_time_s']:7.2f} s ({r['time_ratio_to_monolithic']:5.1f}x)  {r['status'][:90]}")
    print(f"written: {out}/comparison.csv, comparison.md, comparison.png, spectrum.txt")


if __name__ == "__main__":
    main()
