"""Run by tests/test_equivalence.py under 1 and 2 processes: the monolithic
reference and interface Newton (serial: both Jacobians; parallel: assembled) on a scene
at the seed's parameters, writing each step's quantities of interest
(global reductions, so independent of the partition) to a JSON file."""
import json
import sys

from mpi4py import MPI

from partitioned import compare
from partitioned.build import build_problem
from partitioned.config import load_config
from partitioned.scene import Scene


def main(path, out, *overrides):
    cfg = load_config(path, list(overrides))
    problem = build_problem(cfg, Scene.from_config(cfg))
    variants = [("serial", {"type": "interface-newton", "jacobian": "assembled"}),
                ("serial", {"type": "interface-newton", "jacobian": "matrix-free"}),
                ("parallel", {"type": "interface-newton", "jacobian": "assembled"})]
    runs, rows = compare.compare(cfg, problem, variants, steps=3, relative_tolerance=1e-12,
                                 max_iterations=10)
    if MPI.COMM_WORLD.rank == 0:
        with open(out, "w") as f:
            json.dump({"rows": rows, "quantities": {r.method: r.quantities for r in runs},
                       "iterations": {r.method: r.iterations for r in runs}}, f, default=float)


if __name__ == "__main__":
    main(*sys.argv[1:])
