"""Cost of one run checkpoint on a scene after ``--steps`` steps: write
(median of 5) and load time, file size, dofs per subsolver, and the Python
memory (numpy included, traced by tracemalloc) a write and a load take
beyond the run's own: docs/outputs.md quotes the default cns, and a
partitioned interface-Newton run shows what its Krylov store costs.

    python benchmarks/checkpoint_cost.py [CONFIG] [--steps N] [--set section.key=value ...]
"""
from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
from pathlib import Path

from partitioned import checkpoint as ckpt
from partitioned.problem_builder import build_problem
from partitioned.config import load_config
from partitioned.scene import Scene
from partitioned.stepping import solve_steps
from partitioned.timeloop import make_solver


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("config", nargs="?", default="configs/cns.toml")
    ap.add_argument("--steps", type=int, default=1, help="steps before the checkpoint")
    ap.add_argument("--set", dest="overrides", action="append", default=["solver.kind=monolithic"])
    args = ap.parse_args()
    cfg = load_config(args.config, args.overrides)
    problem = build_problem(cfg, Scene.from_config(cfg))
    solver = make_solver(cfg, problem, None)
    dt = cfg["time"]["dt"]
    t = args.steps * dt
    for _ in solve_steps(solver, problem, [(k + 1) * dt for k in range(args.steps)]):
        pass
    loop = {"iterations": [1] * args.steps, "participant_time": {}}

    def traced(action):   # (seconds, peak MB of Python memory above the start)
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        t0 = time.perf_counter()
        action()
        took = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] - base
        tracemalloc.stop()
        return took, peak / 1e6

    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            ckpt.save(out, cfg, problem, solver, args.steps, t, loop)
            times.append(time.perf_counter() - t0)
        _, save_mb = traced(lambda: ckpt.save(out, cfg, problem, solver, args.steps, t, loop))
        manifest = ckpt.read_manifest(out)
        t_load, load_mb = traced(lambda: ckpt.load(out, manifest, problem, solver))
    dofs = {n: s.W.dofmap.index_map.size_global * s.W.dofmap.index_map_bs
            for n, s in problem.subsolvers.items()}
    print(f"{cfg['scene']['name']} ({cfg['solver']['kind']}): checkpoint {manifest['bytes'] / 1e6:.2f} MB, "
          f"write {sorted(times)[2]:.3f} s (median of 5), load {t_load:.3f} s; dofs {dofs}")
    print(f"memory beyond the run's (Python/numpy, traced): write {save_mb:.1f} MB, "
          f"load {load_mb:.1f} MB")


if __name__ == "__main__":
    main()
