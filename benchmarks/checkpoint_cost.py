"""Cost of one run checkpoint on a scene: write (median of 5) and load time,
file size, dofs per subsolver (docs/outputs.md quotes the default cns).

    python benchmarks/checkpoint_cost.py [CONFIG] [--set section.key=value ...]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from partitioned import checkpoint as ckpt
from partitioned.problem_builder import build_problem
from partitioned.config import load_config
from partitioned.scene import Scene
from partitioned.timeloop import make_solver


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("config", nargs="?", default="configs/cns.toml")
    ap.add_argument("--set", dest="overrides", action="append", default=["solver.kind=monolithic"])
    args = ap.parse_args()
    cfg = load_config(args.config, args.overrides)
    problem = build_problem(cfg, Scene.from_config(cfg))
    solver = make_solver(cfg, problem, None)
    dt = cfg["time"]["dt"]
    solver.solve_step(0, dt)
    problem.accept_step(dt)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            ckpt.save(out, cfg, problem, solver, 1, dt, {"iterations": [1], "participant_time": {}})
            times.append(time.perf_counter() - t0)
        manifest = ckpt.read_manifest(out)
        t0 = time.perf_counter()
        ckpt.load(out, manifest, problem, solver)
        t_load = time.perf_counter() - t0
    dofs = {n: s.W.dofmap.index_map.size_global * s.W.dofmap.index_map_bs
            for n, s in problem.subsolvers.items()}
    print(f"{cfg['scene']['name']} ({cfg['solver']['kind']}): checkpoint {manifest['bytes'] / 1e6:.2f} MB, "
          f"write {sorted(times)[2]:.3f} s (median of 5), load {t_load:.3f} s; dofs {dofs}")


if __name__ == "__main__":
    main()
