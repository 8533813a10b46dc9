"""Is a MUMPS factorisation bit-reproducible? Factorises one matrix several
times in the same run and solves the same right-hand side with each
factorisation; prints a hash of every solution and the largest relative
difference between them.

    python benchmarks/mumps_reproducibility.py [--n 300] [--repeats 4] [--set ICNTL=VALUE ...]
    mpirun -n 2 python benchmarks/mumps_reproducibility.py

On one process every hash is the same. On two, MUMPS schedules its
factorisation dynamically (which process eliminates which front, and in
which order contributions are summed, depends on timing), so the hashes
differ from factorisation to factorisation at round-off level (docs/outputs.md
quotes the numbers). Hence a resumed two-process run can match an
uninterrupted one only as closely as two uninterrupted two-process runs match
each other. ``--set 13=1`` (no ScaLAPACK root), ``28=1`` (sequential
analysis), ``48=0`` (no tree multithreading) can be tried; none of them made
it reproducible here.

The matrix: a non-symmetric 5-point operator on an n x n grid (diagonally
dominant: no pivoting ties that could themselves explain a difference).
"""
from __future__ import annotations

import argparse
import hashlib

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from subsolvers.linear_solver import DirectSolver


def grid_operator(n: int, comm):
    A = PETSc.Mat().createAIJ((n * n, n * n), nnz=(5, 5), comm=comm)
    r0, r1 = A.getOwnershipRange()
    for i in range(r0, r1):
        x, y = divmod(i, n)
        A[i, i] = 4.1
        for dx, dy, v in ((1, 0, -1.0), (-1, 0, -0.9), (0, 1, -1.1), (0, -1, -1.0)):
            if 0 <= x + dx < n and 0 <= y + dy < n:
                A[i, (x + dx) * n + y + dy] = v
    A.assemble()
    return A


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=300, help="grid points per side (default 300)")
    ap.add_argument("--repeats", type=int, default=4, help="factorisations (default 4)")
    ap.add_argument("--set", dest="icntl", action="append", default=[], metavar="ICNTL=VALUE")
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    options = {f"mat_mumps_icntl_{k}": v for k, v in (s.split("=") for s in args.icntl)}
    A = grid_operator(args.n, comm)
    b = A.createVecLeft()
    r0, r1 = A.getOwnershipRange()
    b.setArray(np.sin(np.arange(r0, r1, dtype=float)))
    solutions = []
    for k in range(args.repeats):
        solver = DirectSolver(A, f"repro{k}", options)
        x = A.createVecRight()
        solver.solve(b, x)
        parts = comm.gather(x.getArray().copy())
        if comm.rank == 0:
            solutions.append(np.concatenate(parts))
        solver.destroy()
    if comm.rank == 0:
        hashes = [hashlib.sha1(s.tobytes()).hexdigest()[:10] for s in solutions]
        ref = solutions[0]
        diff = max(float(np.abs(s - ref).max() / np.abs(ref).max()) for s in solutions)
        print(f"{comm.size} process(es), {args.n ** 2} unknowns, options {options or 'default'}")
        print(f"solution hashes: {' '.join(hashes)}")
        print(f"distinct solutions: {len(set(hashes))} of {len(hashes)}; "
              f"largest relative difference to the first: {diff:.2e}")


if __name__ == "__main__":
    main()
