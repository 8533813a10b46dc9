"""Tests of the coupling schemes (`couplers`) on small algebraic coupled systems
(the accelerations are tested in test_acceleration.py, the QR in test_qr.py).

Every system is linear and affine per participant, so its fixed point is the
solution of one assembled linear system, computed here with a dense direct
solve.  Systems are built non-dimensionally (``ẑ = M̂ ẑ + b̂``) and then
mapped to physical units with per-field scales ``z_f = D_f ẑ_f`` (e.g.
1e3 Pa against 1e-6 m/s), so the coupling sees badly mixed magnitudes while
the conditioning of the problem stays under control.
"""
from __future__ import annotations

import csv
import json
import logging
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from couplers import (IQNILS, IQNIMVJ, Aitken, ConstantRelaxation, Convergence,
                      CouplingDiverged, CouplingNotConverged, CouplingScheme, IterationLog,
                      Participant)

SELF = MPI.COMM_SELF
REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- systems
class LinearSystem:
    """Participants ``z_w = Σ_r A_wr z_r + b_w(t)`` for each written field w.

    ``spec``: list of (name, reads, writes).  ``blocks``: non-dimensional
    ``Â[(w, r)]``; ``bhat``/``chat``: non-dimensional RHS, ``b̂ + sin(t) ĉ``.
    ``scales``: physical scale ``D_f`` of every field.
    """

    def __init__(self, spec, sizes, scales, blocks, bhat, chat=None):
        self.spec, self.sizes, self.scales = spec, sizes, scales
        self.blocks, self.bhat = blocks, bhat
        self.chat = chat or {f: np.zeros_like(v) for f, v in bhat.items()}
        self.t = 0.0
        self.fields = [f for _, _, ws in spec for f in ws]

    def rhs(self, w, t):
        return self.scales[w] * (self.bhat[w] + np.sin(t) * self.chat[w])

    def solve_fn(self, reads, writes):
        def solve(data):
            out = {}
            for w in writes:
                z = self.rhs(w, self.t).copy()
                for r in reads:
                    if (w, r) in self.blocks:
                        z += (self.scales[w] / self.scales[r]) * (self.blocks[(w, r)] @ data[r])
                out[w] = z
            return out
        return solve

    def participants(self, overrides=None):
        overrides = overrides or {}

        def begin(step, time):
            self.t = time
        return [Participant(name, reads, writes, overrides.get(name, self.solve_fn(reads, writes)),
                            on_step_begin=begin if i == 0 else None)
                for i, (name, reads, writes) in enumerate(self.spec)]

    def mhat(self):
        off = np.cumsum([0] + [self.sizes[f] for f in self.fields])
        idx = {f: slice(off[i], off[i + 1]) for i, f in enumerate(self.fields)}
        M = np.zeros((off[-1], off[-1]))
        for (w, r), B in self.blocks.items():
            M[idx[w], idx[r]] = B
        return M, idx

    def exact(self, t=0.0):
        M, idx = self.mhat()
        b = np.concatenate([self.bhat[f] + np.sin(t) * self.chat[f] for f in self.fields])
        z = np.linalg.solve(np.eye(len(b)) - M, b)
        return {f: self.scales[f] * z[idx[f]] for f in self.fields}

    def initial(self):
        return {f: np.zeros(self.sizes[f]) for f in self.fields}


SPEC3 = [("fluid", ["p", "ud"], ["vf", "t"]), ("porous", ["vf"], ["p"]), ("dura", ["t"], ["ud"])]
SIZES3 = {"vf": 40, "t": 25, "p": 30, "ud": 20}
SCALES3 = {"vf": 1e-6, "t": 1e2, "p": 1e3, "ud": 1e-5}   # m/s, Pa, Pa, m/s
# a 0D participant (valve: one outflow rate 'q', owned by rank 0 only under MPI)
SPEC4 = [("fluid", ["p", "ud", "q"], ["vf", "t"]), ("porous", ["vf"], ["p"]),
         ("dura", ["t"], ["ud"]), ("valve", ["vf"], ["q"])]
SIZES4 = dict(SIZES3, q=1)
SCALES4 = dict(SCALES3, q=1e-8)                          # m^3/s
SPEC2 = [("fluid", ["p"], ["vf"]), ("porous", ["vf"], ["p"])]
SIZES2 = {"vf": 40, "p": 30}
SCALES2 = {"vf": 1e-6, "p": 1e3}


def random_system(spec, sizes, scales, strength=0.5, seed=0, time_varying=False):
    """Random blocks for every (written, read) pair, scaled so that the
    assembled non-dimensional operator has spectral norm ``strength``; then
    Jacobi and Gauss–Seidel both contract (rate <= strength)."""
    rng = np.random.default_rng(seed)
    blocks = {}
    for _, reads, writes in spec:
        for w in writes:
            for r in reads:
                blocks[(w, r)] = rng.standard_normal((sizes[w], sizes[r]))
    fields = [f for _, _, ws in spec for f in ws]
    bhat = {f: rng.standard_normal(sizes[f]) for f in fields}
    chat = {f: rng.standard_normal(sizes[f]) for f in fields} if time_varying else None
    sys_ = LinearSystem(spec, sizes, scales, blocks, bhat, chat)
    M, _ = sys_.mhat()
    s = strength / np.linalg.norm(M, 2)
    for k in blocks:
        blocks[k] *= s
    return sys_


def added_mass_system(n=30, lam=(0.3, 3.0), seed=1, scales=SCALES2):
    """Two participants whose serial (Gauss–Seidel) operator is
    ``G = -U diag(λ) U^T`` with λ in ``lam``: spectral radius max(λ) > 1, so
    plain fixed-point iteration diverges (like the added-mass instability),
    while relaxation with ω < 2/(1+max λ) converges."""
    rng = np.random.default_rng(seed)
    Q1, _ = np.linalg.qr(rng.standard_normal((n, n)))
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    S = -U @ np.diag(np.linspace(lam[0], lam[1], n)) @ U.T
    blocks = {("vf", "p"): Q1, ("p", "vf"): S @ Q1.T}
    bhat = {"vf": rng.standard_normal(n), "p": rng.standard_normal(n)}
    return LinearSystem(SPEC2, {"vf": n, "p": n}, scales, blocks, bhat)


def rel_err(values, exact):
    return {f: np.linalg.norm(values[f] - exact[f]) / np.linalg.norm(exact[f]) for f in exact}


def scheme_for(system, kind, acc, conv=None, log=None, **kw):
    conv = conv or Convergence(relative=1e-10, absolute=0.0, max_iterations=200)
    return CouplingScheme(system.participants(kw.pop("overrides", None)), kind=kind,
                          acceleration=acc, convergence=conv, comm=SELF, log=log,
                          initial=system.initial(), **kw)


# settings of these tests (the constructors take every setting explicitly)
QN = dict(omega=0.5, reuse=0, max_columns=50, filter="QR3", filter_threshold=1e-2,
          scaling="residual")


def iqn(**kw):
    return IQNILS(**{**QN, **kw})


def imvj(restart="none", chunk_size=4, **kw):
    return IQNIMVJ(**{**QN, **kw}, restart=restart, chunk_size=chunk_size)


def aitken(omega, max_omega, scaling="residual"):
    return Aitken(omega=omega, max_omega=max_omega, scaling=scaling)


ACCELERATIONS = {
    "constant1": lambda: ConstantRelaxation(1.0),
    "constant07": lambda: ConstantRelaxation(0.7),
    "aitken": lambda: aitken(0.5, 2.0),
    "aitken-noscale": lambda: aitken(0.5, 2.0, scaling="none"),
    "iqn-qr2": lambda: iqn(reuse=0, filter="QR2"),
    "iqn-qr3": lambda: iqn(reuse=1, filter="QR3"),
    "iqn-qr1": lambda: iqn(reuse=1, filter="QR1", filter_threshold=1e-8),
    "iqn-none-value": lambda: iqn(reuse=2, filter="none", scaling="value"),
    "imvj": lambda: imvj(),
    "imvj-rsls": lambda: imvj(restart="RS-LS", chunk_size=2),
}


# --------------------------------------------------------------------------- tests
@pytest.mark.parametrize("kind", ["serial", "parallel"])
@pytest.mark.parametrize("acc", sorted(ACCELERATIONS))
@pytest.mark.parametrize("n_part", [2, 3, 4])
def test_converges_to_exact_solution(kind, acc, n_part):
    if n_part == 4:
        system = random_system(SPEC4, SIZES4, SCALES4, seed=4, time_varying=True)
    elif n_part == 3:
        system = random_system(SPEC3, SIZES3, SCALES3, seed=3, time_varying=True)
    else:
        system = random_system(SPEC2, SIZES2, SCALES2, seed=2, time_varying=True)
    sch = scheme_for(system, kind, ACCELERATIONS[acc]())
    for step, t in enumerate([0.3, 0.6, 0.9]):
        rep = sch.solve_step(step, t)
        assert rep.converged
        # Tolerance: convergence asks ||r_f|| <= 1e-10 ||x̃_f|| per field.  In
        # non-dimensional units the operator I - M̂ has ||(I-M̂)^-1|| <= 1/(1-0.5)
        # = 2, and every field carries an O(1) share of ẑ, so the error per
        # field is at most ~2·sqrt(#fields)·1e-10 relative; 1e-8 leaves a
        # factor > 10 of margin and still fails for any wrong fixed point.
        err = rel_err(sch.values, system.exact(t))
        assert max(err.values()) < 1e-8, err


def test_extrapolation_starts_from_linear_prediction():
    system = random_system(SPEC3, SIZES3, SCALES3, strength=0.5, seed=53, time_varying=True)
    its = {}
    for ex in (0, 1):
        sch = scheme_for(system, "serial", iqn(omega=0.5), extrapolation=ex,
                         conv=Convergence(1e-8, 0.0, max_iterations=100))
        its[ex] = [sch.solve_step(k, 0.05 * k).iterations for k in range(6)]
        assert max(rel_err(sch.values, system.exact(0.25)).values()) < 1e-6
    assert sum(its[1][2:]) < sum(its[0][2:]), its


def test_gauss_seidel_divergent_system_diverges_with_constant_relaxation():
    system = added_mass_system()
    # the serial operator's spectral radius is > 1 by construction; check it
    G = system.blocks[("p", "vf")] @ system.blocks[("vf", "p")]
    assert max(abs(np.linalg.eigvals(G))) > 2.5
    sch = scheme_for(system, "serial", ConstantRelaxation(1.0),
                     conv=Convergence(1e-10, 0.0, max_iterations=100, divergence_factor=1e6))
    with pytest.raises(CouplingDiverged) as e:
        sch.solve_step(0, 0.0)
    msg = str(e.value)
    assert "step 0" in msg and f"iteration {e.value.iteration}" in msg and "'p'" in msg
    assert e.value.field == "p" and e.value.step == 0 and e.value.iteration > 5

    for acc in (iqn(omega=0.1), aitken(0.1, max_omega=1.0)):
        sch = scheme_for(system, "serial", acc)
        rep = sch.solve_step(0, 0.0)
        assert rep.converged
        # same argument as above; here ||(I-G)^-1|| <= 1/1.3 in nondim units
        assert max(rel_err(sch.values, system.exact()).values()) < 1e-8


@pytest.mark.parametrize("make", [lambda: aitken(0.3, 1.5),
                                  lambda: imvj(omega=0.3, reuse=1),
                                  lambda: imvj(omega=0.3, restart="RS-LS", chunk_size=2),
                                  lambda: iqn(omega=0.3, reuse=2, max_columns=12, filter="QR1"),
                                  lambda: iqn(omega=0.3, reuse=1, filter="QR2"),
                                  lambda: iqn(omega=0.3, reuse=2, max_columns=12, scaling="frozen")])
@pytest.mark.parametrize("kind", ["serial", "parallel"])
def test_restart_is_bit_identical(make, kind):
    system = random_system(SPEC3, SIZES3, SCALES3, strength=0.8, seed=17, time_varying=True)
    conv = lambda: Convergence(1e-9, 0.0, max_iterations=200)  # noqa: E731
    ref = scheme_for(system, kind, make(), conv=conv())
    reps_ref = [ref.solve_step(k, 0.1 * k) for k in range(4)]
    a = scheme_for(system, kind, make(), conv=conv())
    reps = [a.solve_step(k, 0.1 * k) for k in range(2)]
    state = pickle.loads(pickle.dumps(a.state_dict()))
    b = scheme_for(system, kind, make(), conv=conv())
    b.load_state_dict(state)
    reps += [b.solve_step(k, 0.1 * k) for k in range(2, 4)]
    assert [r.iterations for r in reps] == [r.iterations for r in reps_ref]
    assert [r.residuals for r in reps] == [r.residuals for r in reps_ref]
    for f in ref.values:
        assert np.array_equal(ref.values[f], b.values[f])


def test_nan_from_participant_raises_naming_it(tmp_path):
    system = random_system(SPEC3, SIZES3, SCALES3, seed=19)
    base = system.solve_fn(["t"], ["ud"])
    calls = {"n": 0}

    def dura(data):
        calls["n"] += 1
        out = base(data)
        if calls["n"] == 3:
            out["ud"][4] = np.nan
        return out
    log = IterationLog(tmp_path / "it.csv")
    sch = scheme_for(system, "serial", iqn(omega=0.5), log=log, overrides={"dura": dura})
    with pytest.raises(CouplingDiverged) as e:
        sch.solve_step(0, 0.0)
    assert e.value.participant == "dura" and e.value.field == "ud"
    assert "'dura'" in str(e.value) and "iteration 2" in str(e.value) and "step 0" in str(e.value)
    # the two completed iterations and the failed step's summary are on disk
    rows = list(csv.DictReader(open(tmp_path / "it.csv")))
    assert [r["iteration"] for r in rows] == ["0", "1"]
    steps = list(csv.DictReader(open(tmp_path / "it_steps.csv")))
    assert steps[0]["status"] == "diverged" and steps[0]["converged"] == "0"


def test_max_iterations_error_and_warn(caplog):
    system = random_system(SPEC3, SIZES3, SCALES3, strength=0.9, seed=23)
    conv = Convergence(1e-12, 0.0, max_iterations=4, on_max_iterations="error")
    sch = scheme_for(system, "serial", ConstantRelaxation(0.5), conv=conv)
    with pytest.raises(CouplingNotConverged) as e:
        sch.solve_step(3, 0.1)
    assert e.value.step == 3 and e.value.iteration == 3 and set(e.value.residuals) == {"p", "ud"}
    assert "step 3" in str(e.value)

    conv = Convergence(1e-12, 0.0, max_iterations=4, on_max_iterations="warn")
    sch = scheme_for(system, "serial", ConstantRelaxation(0.5), conv=conv)
    with caplog.at_level(logging.WARNING, logger="couplers"):
        rep = sch.solve_step(0, 0.0)
        rep2 = sch.solve_step(1, 0.1)
    assert not rep.converged and rep.iterations == 4 and rep.status == "max_iterations"
    assert rep2.iterations == 4
    assert any("not converged" in r.getMessage() for r in caplog.records)


def test_min_iterations():
    system = random_system(SPEC2, SIZES2, SCALES2, strength=0.01, seed=29)
    conv = Convergence(1e-3, 0.0, min_iterations=4, max_iterations=50)
    rep = scheme_for(system, "serial", ConstantRelaxation(1.0), conv=conv).solve_step(0, 0.0)
    assert rep.iterations == 4


def test_logs_written_with_expected_columns_and_appended_on_restart(tmp_path):
    system = random_system(SPEC3, SIZES3, SCALES3, seed=31, time_varying=True)
    path = tmp_path / "out" / "coupling.csv"
    sch = scheme_for(system, "serial", iqn(omega=0.5, reuse=1), log=IterationLog(path))
    reps = [sch.solve_step(k, 0.1 * k) for k in range(3)]
    state = sch.state_dict()
    sch.log.close()
    rows = list(csv.DictReader(open(path)))
    cols = list(rows[0].keys())
    assert cols[:3] == ["step", "time", "iteration"]
    for c in ["res_abs:p", "res_rel:p", "res_abs:ud", "res_rel:ud", "qn_used", "qn_filtered",
              "qn_dropped", "omega", "wall:fluid", "wall:porous", "wall:dura"]:
        assert c in cols
    assert len(rows) == sum(r.iterations for r in reps)
    assert float(rows[0]["omega"]) == 0.5      # relaxation on the very first iteration
    assert int(rows[1]["qn_used"]) == 1
    steps_path = tmp_path / "out" / "coupling_steps.csv"
    steps = list(csv.DictReader(open(steps_path)))
    assert [s["step"] for s in steps] == ["0", "1", "2"]
    assert {"time", "iterations", "converged", "wall:fluid", "wall:dura"} <= set(steps[0])
    assert [int(s["iterations"]) for s in steps] == [r.iterations for r in reps]
    assert all(s["converged"] == "1" for s in steps)

    # restart from step 1's checkpoint after a "killed" step 2: truncate, append
    sch2 = scheme_for(system, "serial", iqn(omega=0.5, reuse=1),
                      log=IterationLog(path, truncate_after_step=2))
    sch2.load_state_dict(state)
    sch2.solve_step(3, 0.3)
    sch2.log.close()
    steps = list(csv.DictReader(open(steps_path)))
    assert [s["step"] for s in steps] == ["0", "1", "2", "3"]
    rows2 = list(csv.DictReader(open(path)))
    assert rows2[:len(rows)] == rows and rows2[-1]["step"] == "3"


def test_configuration_errors():
    system = random_system(SPEC3, SIZES3, SCALES3, seed=37)
    ps = system.participants()
    with pytest.raises(ValueError, match="at least two"):
        CouplingScheme(ps[:1], comm=SELF, initial=system.initial())
    with pytest.raises(ValueError, match="initial values missing"):
        CouplingScheme(ps, comm=SELF, initial={"p": np.zeros(30)})
    with pytest.raises(ValueError, match="written by both"):
        CouplingScheme(ps + [Participant("x", ["p"], ["ud"], lambda d: d)], comm=SELF,
                       initial=system.initial())
    with pytest.raises(ValueError, match="reads 'vf' before it is written"):
        CouplingScheme(ps, comm=SELF, initial={"t": np.zeros(25)},
                       order=[["dura"], ["porous"], ["fluid"]])
    with pytest.raises(ValueError, match="unknown fields"):
        CouplingScheme(ps, comm=SELF, initial=system.initial(),
                       convergence=Convergence(relative={"*": 1e-6, "nope": 1.0}))


def test_explicit_order_groups():
    """Serial order with the 'fluid' in the second group: x = fields read by
    the first group, and the fixed point is the same."""
    system = random_system(SPEC3, SIZES3, SCALES3, seed=41)
    sch = scheme_for(system, "serial", iqn(omega=0.5), order=[["porous", "dura"], ["fluid"]])
    assert sch.coupled_fields == ["vf", "t"]
    assert sch.solve_step(0, 0.0).converged
    assert max(rel_err(sch.values, system.exact()).values()) < 1e-8


# --------------------------------------------------------------------------- MPI
MPI_SCRIPT = r'''
import json, sys
import numpy as np
from mpi4py import MPI
sys.path.insert(0, {repo!r})
sys.path.insert(0, {tests!r})
from test_couplers import random_system, SPEC3, SIZES3, SCALES3, SPEC4, SIZES4, SCALES4
from test_couplers import iqn, aitken
from couplers import CouplingScheme, Convergence, Participant

comm = MPI.COMM_WORLD
rank, size = comm.Get_rank(), comm.Get_size()


def split(n):
    # uneven contiguous split (rank 0 owns more; a size-1 field only on rank 0)
    cuts = np.round(np.sqrt(np.linspace(0, 1, size + 1)) * n).astype(int)
    return slice(cuts[rank], cuts[rank + 1])


def run(system, sizes, comm_, parts, acc, local):
    init = {{f: np.zeros(sizes[f])[local[f]] for f in sizes}}
    sch = CouplingScheme(parts, kind="serial", acceleration=acc, comm=comm_, initial=init,
                         convergence=Convergence(1e-10, 0.0, max_iterations=100))
    its = [sch.solve_step(k, 0.25 * k).iterations for k in range(3)]
    return sch.values, its


def dist_parts(system, spec, own):
    def distributed(reads, writes):
        full = system.solve_fn(reads, writes)
        def solve(data):
            glob = {{f: np.concatenate(comm.allgather(data[f])) for f in reads}}
            out = full(glob)
            return {{f: out[f][own[f]] for f in writes}}
        return solve
    begin = lambda step, time: setattr(system, "t", time)
    return [Participant(n, r, w, distributed(r, w), on_step_begin=begin if i == 0 else None)
            for i, (n, r, w) in enumerate(spec)]


result = {{}}
for label, spec, sizes, scales in (("3", SPEC3, SIZES3, SCALES3), ("4", SPEC4, SIZES4, SCALES4)):
    system = random_system(spec, sizes, scales, strength=0.8, seed=43, time_varying=True)
    own = {{f: split(n) for f, n in sizes.items()}}
    for name, make in (("iqn", lambda: iqn(omega=0.5, reuse=1)), ("aitken", lambda: aitken(0.5, 1.5))):
        vals, its = run(system, sizes, comm, dist_parts(system, spec, own), make(), own)
        gathered = {{f: np.concatenate(comm.allgather(v)) for f, v in vals.items()}}
        if rank == 0:
            full = {{f: slice(0, n) for f, n in sizes.items()}}
            svals, sits = run(system, sizes, MPI.COMM_SELF, system.participants(), make(), full)
            diff = max(np.linalg.norm(gathered[f] - svals[f]) / np.linalg.norm(svals[f])
                       for f in svals)
            result[label + "-" + name] = {{"diff": diff, "its": its, "serial_its": sits}}
if rank == 0:
    print("RESULT " + json.dumps(result))
'''


@pytest.mark.mpi
def test_mpi_two_ranks_matches_serial(tmp_path):
    script = tmp_path / "mpi_couplers.py"
    script.write_text(MPI_SCRIPT.format(repo=str(REPO), tests=str(REPO / "tests")))
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.run(["mpirun", "--allow-run-as-root", "--oversubscribe", "-n", "2",
                           sys.executable, str(script)],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, proc.stdout + proc.stderr
    res = json.loads(line[0][len("RESULT "):])
    assert len(res) == 4
    for name, r in res.items():
        assert r["its"] == r["serial_its"], (name, r)
        # same algorithm, only the summation order of the reductions differs:
        # round-off level agreement (1e-12 relative)
        assert r["diff"] < 1e-12, (name, r)
