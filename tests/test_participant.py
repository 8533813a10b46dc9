"""Tests of a coupling participant (couplers/participant.py): the checks of its
declaration and of what its solve and homogeneous pass return, each a clear
error naming the participant."""
from __future__ import annotations

import numpy as np
import pytest

from couplers import Participant


def test_declaration_is_checked():
    with pytest.raises(ValueError, match="'fluid' writes no field"):
        Participant("fluid", ["p"], [], lambda d: {})
    with pytest.raises(ValueError, match="'fluid': duplicate field in reads"):
        Participant("fluid", ["p", "p"], ["vf"], lambda d: {})
    with pytest.raises(ValueError, match="'fluid': duplicate field in writes"):
        Participant("fluid", ["p"], ["vf", "vf"], lambda d: {})


def test_solve_sees_only_what_it_reads_and_must_return_what_it_writes():
    seen = {}

    def solve(data):
        seen.update(data)
        return {"vf": 2 * data["p"]}
    p = Participant("fluid", ["p"], ["vf"], solve)
    out = p({"p": np.array([1.0, 2.0]), "ud": np.zeros(3)})
    assert set(seen) == {"p"}
    assert out["vf"].dtype == np.float64 and np.array_equal(out["vf"], [2.0, 4.0])
    with pytest.raises(TypeError, match="'fluid' returned list, not dict"):
        Participant("fluid", ["p"], ["vf"], lambda d: [1.0])({"p": np.zeros(1)})
    with pytest.raises(ValueError, match=r"'fluid' returned fields \['t'\]; declared writes \['vf'\]"):
        Participant("fluid", ["p"], ["vf"], lambda d: {"t": d["p"]})({"p": np.zeros(1)})


def test_homogeneous_pass_is_checked_per_block_of_directions():
    def homogeneous(data, at):
        return {"vf": 3 * data["p"]}
    p = Participant("fluid", ["p"], ["vf"], lambda d: {"vf": d["p"]}, homogeneous=homogeneous)
    V = np.arange(6.0).reshape(3, 2)          # 3 entries, 2 directions
    assert np.array_equal(p.apply_homogeneous({"p": V}, at={})["vf"], 3 * V)
    with pytest.raises(TypeError, match="'dura' has no homogeneous"):
        Participant("dura", ["t"], ["ud"], lambda d: d).apply_homogeneous({"t": V}, at={})
    lacking = Participant("fluid", ["p"], ["vf"], lambda d: d, homogeneous=lambda d, at: {})
    with pytest.raises(ValueError, match=r"homogeneous pass lacks \['vf'\]"):
        lacking.apply_homogeneous({"p": V}, at={})
    flat = Participant("fluid", ["p"], ["vf"], lambda d: d,
                       homogeneous=lambda d, at: {"vf": d["p"][:, 0]})
    with pytest.raises(ValueError, match=r"returned 'vf' of shape \(3,\), expected \(n, 2\)"):
        flat.apply_homogeneous({"p": V}, at={})
