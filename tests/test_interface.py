"""Interface transfers between submeshes of one parent are exact 0/1 maps:
a field interpolated on the sender arrives at the receiver's interface nodes
unchanged (to round-off: the node coordinates coincide to ~1e-16, so 1e-12
absolute on O(1) values leaves room for the interpolation's round-off only),
and nowhere else."""
import numpy as np
import pytest
from mpi4py import MPI

import dolfinx.fem

from foundation import compat
from partitioned.links import SIGMA_NAMES
from partitioned.geometry import build_mesh, extract_submesh
from partitioned.interface import Transfer

pytestmark = pytest.mark.fem  # builds meshes and assembles forms


@pytest.fixture(scope="module")
def box():
    bundle = build_mesh("box", "planar", refinement=0)
    return extract_submesh(bundle, ["fluid"]), extract_submesh(bundle, ["porous"])


def _f(x):
    return 1.0 + 3.0 * x[0] + 7.0 * x[1] ** 2


@pytest.mark.parametrize("shape", [None, (2,)], ids=["P1", "P2-vector"])
def test_transfer_copies_interface_values_exactly(box, shape):
    fluid, porous = box
    spec = ("Lagrange", 1) if shape is None else ("Lagrange", 2, shape)
    Vp = compat.function_space(porous.mesh, spec)
    Vf = compat.function_space(fluid.mesh, spec)
    src = dolfinx.fem.Function(Vp)
    if shape is None:
        src.interpolate(_f)
    else:
        src.interpolate(lambda x: np.vstack([_f(x), -2 * _f(x)]))
    T = Transfer(Vp, porous.facet_tags, SIGMA_NAMES, Vf, fluid.facet_tags, SIGMA_NAMES, "test")
    y = T.apply(compat.petsc_vec(src))
    expect = dolfinx.fem.Function(Vf)
    expect.interpolate(_f if shape is None else (lambda x: np.vstack([_f(x), -2 * _f(x)])))
    got, want = y.array_r, compat.petsc_vec(expect).array_r
    assert len(T.rows) > 0 or MPI.COMM_WORLD.size > 1
    assert np.allclose(got[T.rows], want[T.rows], rtol=0, atol=1e-12)
    off = np.setdiff1d(np.arange(len(got)), T.rows)
    assert np.all(got[off] == 0.0)


def test_mismatched_interfaces_are_refused(box):
    fluid, porous = box
    Vp = compat.function_space(porous.mesh, ("Lagrange", 1))
    Vf = compat.function_space(fluid.mesh, ("Lagrange", 1))
    from partitioned.interface import InterfaceMismatch
    with pytest.raises(InterfaceMismatch, match="no coinciding sending node"):
        # the fluid's walls are not on the porous mesh
        Transfer(Vp, porous.facet_tags, SIGMA_NAMES, Vf, fluid.facet_tags, ["wall"], "walls")
