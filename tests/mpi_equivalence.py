"""Run by tests/test_equivalence.py under 1 and 2 processes: the monolithic
reference and partitioned variants of a scene, writing each step's
quantities of interest (global reductions, so independent of the partition)
to a JSON file. Run as a script: the serial IQN-ILS variant;
``tests/mpi_newton.py`` calls :func:`write_comparison` with interface Newton."""
import json
import sys

from mpi4py import MPI

from partitioned import compare
from partitioned.build import build_problem
from partitioned.config import load_config
from partitioned.scene import Scene


def write_comparison(path, out, overrides, variants, max_iterations):
    """Three steps of ``variants`` against the monolithic solve, tolerance 1e-12."""
    cfg = load_config(path, list(overrides))
    problem = build_problem(cfg, Scene.from_config(cfg))
    runs, rows = compare.compare(cfg, problem, variants, steps=3, relative_tolerance=1e-12,
                                 max_iterations=max_iterations)
    if MPI.COMM_WORLD.rank == 0:
        with open(out, "w") as f:
            json.dump({"rows": rows, "quantities": {r.method: r.quantities for r in runs},
                       "iterations": {r.method: r.iterations for r in runs}}, f, default=float)


def main(path, out, *overrides):
    write_comparison(path, out, overrides, [("serial", {"type": "iqn-ils", "omega": 0.1})], 500)


if __name__ == "__main__":
    main(*sys.argv[1:])
