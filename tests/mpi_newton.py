"""Run by tests/test_equivalence.py under 1 and 2 processes: the monolithic
reference and interface Newton (serial: both Jacobians; parallel: assembled) on a scene
at the seed's parameters, writing each step's quantities of interest
(global reductions, so independent of the partition) to a JSON file."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from mpi_equivalence import write_comparison  # noqa: E402

VARIANTS = [("serial", {"type": "interface-newton", "jacobian": "assembled"}),
            ("serial", {"type": "interface-newton", "jacobian": "matrix-free"}),
            ("parallel", {"type": "interface-newton", "jacobian": "assembled"})]

if __name__ == "__main__":
    path, out, *overrides = sys.argv[1:]
    write_comparison(path, out, overrides, VARIANTS, 10)
