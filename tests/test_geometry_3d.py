"""The 3D CNS mesh: gmsh -> DOLFINx handover and the revolved volumes."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gmsh")
pytest.importorskip("dolfinx")

from mpi4py import MPI  # noqa: E402

from foundation import compat, tags  # noqa: E402
from partitioned.geometry import (build_mesh, default_dimensions, extract_dura,  # noqa: E402
                                  extract_submesh, mesh_report)
from partitioned.geometry import meshing  # noqa: E402

pytestmark = pytest.mark.fem
ROOT = Path(__file__).resolve().parent.parent
AXI_REF = 0  # axisymmetric reference: within 0.1 % of refinement 1 on every region


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("meshes3d"))


@pytest.fixture(scope="module")
def axi_report(cache):
    return mesh_report(build_mesh("cns", "axisymmetric", refinement=AXI_REF, cache_dir=cache))


def chord_tolerance(refinement):
    """Relative volume (and area) deficit bound of the revolved 3D mesh.

    The axisymmetric measures are exact for the meridian polygon (Pappus per
    triangle). The 3D mesh inscribes each circle of revolution with chords of
    length h; a polygon of chord angle t = h/R has sin(t)/t ~ 1 - t^2/6 of the
    disc's area. The worst case is the thinnest revolved body meshed at the
    spinal size h_sas: the thoracic cord (R = 4 mm), h = h_sas * 2^-refinement
    (the bore of the ventricles is thinner but holds ~1 % of their volume)."""
    d = default_dimensions("cns")
    t = d["h_sas"] * 2.0 ** (-refinement) / d["cord_radius_thoracic"]
    return t * t / 6.0


def rel(a, b):
    return (a - b) / b


def check_scene(bundle, axi_report):
    """Every tag present and every measure within the chord bound of the
    axisymmetric scene's; returns the relative differences."""
    r = mesh_report(bundle)
    tol = chord_tolerance(bundle.refinement)
    diffs = {}
    for name in tags.CELL:
        assert r["cells"][name]["cells"] > 0, name
        diffs[name] = rel(r["cells"][name]["volume"], axi_report["cells"][name]["volume"])
    for name, f in axi_report["facets"].items():
        if name.startswith("axis"):  # the axis is not a boundary in 3D
            assert name not in r["facets"], name
            continue
        assert r["facets"][name]["facets"] > 0, name
        diffs["F_" + name] = rel(r["facets"][name]["measure"], f["measure"])
    bad = {k: v for k, v in diffs.items() if abs(v) > tol}
    assert not bad, (tol, bad)
    return diffs


# ------------------------------------------------------------ the handover
def _cracked_two_tets():
    """Two tets sharing a face whose three nodes are duplicated (a crack),
    node tags with gaps (1..4, 11..14 minus the duplicates' partners), a node
    no element references, and a facet group on the bottom face."""
    import gmsh
    gmsh.model.add("cracked")
    v = gmsh.model.addDiscreteEntity(3)
    f = gmsh.model.addDiscreteEntity(2)
    X = {1: (0, 0, 0), 2: (1, 0, 0), 3: (0, 1, 0), 4: (0, 0, 1),
         11: (1, 0, 0), 12: (0, 1, 0), 13: (0, 0, 1), 14: (1, 1, 1), 20: (5, 5, 5)}
    gmsh.model.mesh.addNodes(3, v, list(X), np.array(list(X.values()), dtype=float).ravel())
    gmsh.model.mesh.addElements(3, v, [4], [[1, 2]], [[1, 2, 3, 4, 11, 12, 13, 14]])
    gmsh.model.mesh.addElements(2, f, [2], [[3]], [[1, 2, 3]])
    gmsh.model.addPhysicalGroup(3, [v], 7)
    gmsh.model.addPhysicalGroup(2, [f], 21)


def test_handover_drops_merges_renumbers():
    import gmsh
    gmsh.initialize()
    gmsh.option.setNumber("General.Terminal", 0)
    try:
        _cracked_two_tets()
        # without the handover DOLFINx refuses the gaps in the node tags
        with pytest.raises(AssertionError):
            compat.model_to_mesh(gmsh.model, MPI.COMM_SELF, 0, 3)
        stats = meshing.handover_model()
        assert stats == {"nodes": 5, "dropped_unreferenced": 1, "merged_duplicates": 3,
                         "elements": 3}
        ntags, _, _ = gmsh.model.mesh.getNodes()
        assert sorted(ntags.tolist()) == [1, 2, 3, 4, 5]
        mesh, ct, ft = compat.model_to_mesh(gmsh.model, MPI.COMM_SELF, 0, 3)
        gmsh.model.remove()
    finally:
        gmsh.finalize()
    assert mesh.topology.index_map(0).size_local == 5
    # merged: the shared face is interior, so 4 + 4 - 2 = 6 exterior faces
    mesh.topology.create_connectivity(2, 3)
    f2c = mesh.topology.connectivity(2, 3)
    nf = mesh.topology.index_map(2).size_local
    assert sum(len(f2c.links(i)) == 1 for i in range(nf)) == 6
    assert list(ct.values) == [7, 7] and list(ft.values) == [21]


def test_handover_rejects_facets_off_cells():
    import gmsh
    gmsh.initialize()
    gmsh.option.setNumber("General.Terminal", 0)
    try:
        gmsh.model.add("stray")
        v = gmsh.model.addDiscreteEntity(3)
        f = gmsh.model.addDiscreteEntity(2)
        gmsh.model.mesh.addNodes(3, v, [1, 2, 3, 4, 5], [0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 2, 2, 2])
        gmsh.model.mesh.addElements(3, v, [4], [[1]], [[1, 2, 3, 4]])
        gmsh.model.mesh.addElements(2, f, [2], [[2]], [[1, 2, 5]])
        gmsh.model.addPhysicalGroup(3, [v], 7)
        gmsh.model.addPhysicalGroup(2, [f], 21)
        with pytest.raises(ValueError, match="belong to no cell"):
            meshing.handover_model()
    finally:
        gmsh.finalize()


# --------------------------------------------------------------- 3D cns
@pytest.fixture(scope="module")
def cns3d(cache):
    return build_mesh("cns", "3d", refinement=-2, cache_dir=cache)


def test_cns_3d_coarsest(cns3d, axi_report, cache):
    check_scene(cns3d, axi_report)
    fluid = extract_submesh(cns3d, ["fluid"])
    assert fluid.mesh.topology.index_map(3).size_global == sum(
        np.isin(cns3d.cell_tags.values, tags.cell_values("fluid")))
    dura = extract_dura(cns3d)
    assert set(np.unique(dura.facet_tags.values)) == {tags.FACET["rigid_wall"], tags.FACET["dura_end"]}
    # the cached mesh goes through the same handover and gives the same mesh
    again = build_mesh("cns", "3d", refinement=-2, cache_dir=cache)
    assert again.from_cache
    assert np.array_equal(again.mesh.geometry.x, cns3d.mesh.geometry.x)
    assert np.array_equal(again.facet_tags.values, cns3d.facet_tags.values)


@pytest.mark.slow
def test_cns_3d_refinement_minus_one(cns3d, axi_report, cache):
    """Refinement -1 (~250k tets, ~25 s): meshes, every tag, and the chord
    error shrinks at second order (x1/4 expected; x1/2 asserted, gmsh's
    unstructured sizes do not halve exactly) where it is above round-off."""
    coarse = check_scene(cns3d, axi_report)
    fine = check_scene(build_mesh("cns", "3d", refinement=-1, cache_dir=cache), axi_report)
    for k, v in coarse.items():
        if abs(v) > 5e-3:
            assert abs(fine[k]) < 0.5 * abs(v), (k, v, fine[k])


@pytest.mark.slow
def test_cns_3d_flow_rates_along_the_axis(cns3d):
    """The fluid's flow rates through the cross-sections are along x[2], the
    3D generators' cranio-caudal axis: u = e_z gives each cross-section's
    area (P2 holds the constant exactly; 1e-10 covers the quadrature sums),
    a velocity along x[1] gives 0 (they used to be along x[1]: ~0 in 3D)."""
    from partitioned.problem_builder import build_problem
    from partitioned.config import load_config
    from partitioned.scene import Scene
    cfg = load_config(str(ROOT / "configs" / "cns_3d.toml"),
                      ["physics.dura=false"])  # no dura: less to assemble
    fluid = build_problem(cfg, Scene.from_config(cfg), cns3d).subsolvers["fluid"]
    areas = mesh_report(cns3d)["facets"]
    for axis, expect in ((2, 1.0), (1, 0.0)):
        fluid.solution.sub(0).interpolate(
            lambda x, a=axis: np.vstack([np.full(x.shape[1], float(k == a)) for k in range(3)]))
        fluid.solution.x.scatter_forward()
        q = fluid.quantities()
        for name in ("foramen_magnum", "level_C2", "level_T10"):
            assert abs(q[f"flow_rate_{name}"] - expect * areas[name]["measure"]) \
                <= 1e-10 * areas[name]["measure"], (axis, name, q[f"flow_rate_{name}"])
