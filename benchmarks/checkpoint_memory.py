"""Peak memory of writing and reading a checkpoint that holds a large
interface-Newton Krylov store, as multiples of the store: no FEM, the real
``partitioned.checkpoint`` save/load with a stand-in scheme whose state is a
store of ``--pairs`` pairs (Z, Q) of ``--entries`` interface values, split
over the ranks like the real one (Fortran-ordered column blocks, marked
``couplers.state.rows``).

    python benchmarks/checkpoint_memory.py [--entries 95000] [--pairs 1000]
    mpirun -n 2 python benchmarks/checkpoint_memory.py ...

Peak resident memory (VmHWM, reset before each phase through
/proc/self/clear_refs) above the resident memory before it, per rank. The
3D scene at refinement -2 has 95,000 interface values on 1 process and a
4,000-pair store (6.1 GB): docs/3d.md.
"""
from __future__ import annotations

import argparse
import gc
import tempfile
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from couplers.state import rows
from partitioned import checkpoint as ckpt


def _rss_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def _measured(action):
    """(seconds, peak resident MB above the start) of ``action()``."""
    Path("/proc/self/clear_refs").write_text("5")   # VmHWM := VmRSS
    base = _rss_kb("VmRSS")
    t0 = time.perf_counter()
    action()
    return time.perf_counter() - t0, (_rss_kb("VmHWM") - base) / 1024


class _Scheme:
    def __init__(self, store):
        self.store, self.loaded = store, None

    def state_dict(self):
        return {"steps": 80, "stores": [("linear", {n: rows(a) for n, a in self.store.items()})]}

    def load_state_dict(self, d):
        self.loaded = d


class _Solver:
    def __init__(self, n, offset, pairs):
        rng = np.random.default_rng(offset)
        store = {n_: np.asfortranarray(rng.standard_normal((n, pairs))) for n_ in ("Z", "Q")}
        self.scheme = _Scheme(store)
        self._x = np.column_stack([np.arange(offset, offset + n) * 1e-4, np.zeros(n), np.zeros(n)])

    def interface_keys(self):
        return np.zeros((len(self._x), 2), np.int32), self._x


class _Problem:
    subsolvers, valve, time = {}, None, 0.0
    comm = MPI.COMM_WORLD


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--entries", type=int, default=95_000, help="interface values in all")
    ap.add_argument("--pairs", type=int, default=1000, help="pairs in the store")
    ap.add_argument("--directory", default=None, help="where to write (default: a temporary one)")
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    share = np.array_split(np.arange(args.entries), comm.size)[comm.rank]
    solver = _Solver(share.size, int(share[0]) if share.size else 0, args.pairs)
    store_mb = sum(a.nbytes for a in solver.scheme.store.values()) / 2 ** 20
    cfg = {"solver": {"kind": "partitioned"}, "scene": {"name": "checkpoint_memory"}}
    with tempfile.TemporaryDirectory(dir=args.directory) as d:
        d = comm.bcast(d, root=0)
        out = Path(d)
        t_save, m_save = _measured(lambda: ckpt.save(out, cfg, _Problem(), solver, 80, 1.0, {}))
        manifest = ckpt.read_manifest(out)
        solver.scheme.store = None   # as in a resumed run: the store is what the load brings
        gc.collect()                 # (views of it in a reference cycle would keep it)
        t_load, m_load = _measured(lambda: ckpt.load(out, manifest, _Problem(), solver))
        comm.Barrier()
    got = solver.scheme.loaded["stores"][0][1]
    assert got["Z"].shape == (share.size, args.pairs) and got["Z"].flags.f_contiguous
    lines = comm.gather(f"rank {comm.rank}: store {store_mb:,.0f} MiB; write {t_save:.1f} s, "
                        f"peak +{m_save:,.0f} MiB ({m_save / store_mb:.2f} x the store); "
                        f"read {t_load:.1f} s, peak +{m_load:,.0f} MiB "
                        f"({m_load / store_mb:.2f} x the store)", root=0)
    if comm.rank == 0:
        print(f"{args.entries:,} interface values, {args.pairs:,} pairs, {comm.size} process(es), "
              f"file {manifest['bytes'] / 2 ** 20:,.0f} MiB")
        print("\n".join(lines))


if __name__ == "__main__":
    main()
