"""Field output that ParaView opens: one VTK file per subsolver and time
holding all its fields under their names, read back with VTK's own XML
reader and compared with the solution at the written times."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from partitioned.problem_builder import build_problem
from partitioned.config import load_config
from partitioned.monolithic import MonolithicSolver
from partitioned.outputs import FIELD_UNITS, FieldWriter, _read_pvd
from partitioned.scene import Scene

pytestmark = pytest.mark.fem

ROOT = Path(__file__).resolve().parents[1]
STEPS, INTERVAL = 4, 2


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """The spinal segment (CSF, cord, dura; axisymmetric), monolithic, fields
    every 2 steps; returns (directory, {time: {subsolver: [(name, dof
    coordinates, values, components)]}}) of the solution at written times."""
    out = tmp_path_factory.mktemp("fields")
    cfg = load_config(ROOT / "configs" / "spinal_segment.toml",
                      ["geometry.refinement=-1", "solver.kind=monolithic"])
    problem = build_problem(cfg, Scene.from_config(cfg))
    solver = MonolithicSolver(problem)
    writer = FieldWriter(out, problem.subsolvers, INTERVAL)
    solution = {}
    for k in range(STEPS):
        t = (k + 1) * cfg["time"]["dt"]
        solver.solve_step(k, t)
        problem.accept_step(t)
        writer.write(k, t)
        if k % INTERVAL == 0:
            solution[t] = {n: [(f.name, f.function_space.tabulate_dof_coordinates(), f.x.array.copy(),
                                f.function_space.dofmap.index_map_bs) for f in s.fields()]
                           for n, s in problem.subsolvers.items()}
    writer.close()
    return out, solution


def _read(path):
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLPUnstructuredGridReader
    r = vtkXMLPUnstructuredGridReader()
    r.SetFileName(str(path))
    r.Update()
    grid = r.GetOutput()
    pd = grid.GetPointData()
    arrays = {pd.GetArrayName(i): vtk_to_numpy(pd.GetArray(i)) for i in range(pd.GetNumberOfArrays())}
    return vtk_to_numpy(grid.GetPoints().GetData()), arrays


def test_one_file_per_time_with_every_named_field(written):
    out, solution = written
    for name, units in FIELD_UNITS.items():
        datasets = _read_pvd(out / "fields" / f"{name}.pvd")
        assert [t for t, _ in datasets] == list(solution), name  # one dataset per time
        for _, f in datasets:
            _, arrays = _read(out / "fields" / f)
            assert set(units) <= set(arrays), (name, sorted(arrays))
            assert not [a for a in arrays if re.fullmatch(r"\w+_\d+", a)]  # no fluid_0 & co.


def test_values_at_every_node_equal_the_solution(written):
    """Every dof of every field (P2 velocities and displacements at vertices
    and edge midpoints, P1 pressures at vertices) is found at a VTK point
    with its value: relative 1e-13 of the field's maximum, since VTKFile
    writes ASCII with 16 significant digits and P1 -> P2 interpolation is
    exact but for a few roundings."""
    out, solution = written
    for t, subs in solution.items():
        for name, fields in subs.items():
            file = dict(_read_pvd(out / "fields" / f"{name}.pvd"))[t]
            points, arrays = _read(out / "fields" / file)
            tree = cKDTree(points)
            for fname, X, values, bs in fields:
                dist, idx = tree.query(X)
                assert dist.max() < 1e-12, (name, fname)
                got = arrays[fname].reshape(len(points), -1)
                v = values.reshape(-1, bs)
                assert got.shape[1] == (1 if bs == 1 else 3)
                scale = np.abs(v).max()
                assert scale > 0, (name, fname)  # a field that moved
                assert np.abs(got[idx, :bs] - v).max() <= 1e-13 * scale, (name, fname, t)
                # and the other way: every VTK point on a dof (all of them for P2)
                # holds that dof's value, repeated points included
                back, j = cKDTree(X).query(points)
                on = back < 1e-12
                assert on.all() or bs == 1, (name, fname)
                assert np.abs(got[on, :bs] - v[j[on]]).max() <= 1e-13 * scale, (name, fname, t)
                if bs > 1:  # axisymmetric (r, z) padded with a zero third component
                    assert not got[:, bs:].any()
            # the P2 nodes and nothing else: as many distinct points as vector
            # nodes (DOLFINx 0.5.2 repeats each point once per vector component,
            # with equal values: the match above found one of them)
            vector = [f for f in fields if f[3] > 1][0]
            distinct = np.unique(points.round(12), axis=0)
            assert len(distinct) == len(vector[2]) // vector[3], (name, len(points))


def test_docs_list_every_field_with_its_unit():
    text = (ROOT / "docs" / "outputs.md").read_text()
    for name, units in FIELD_UNITS.items():
        for field, (unit, _) in units.items():
            assert re.search(rf"`{field}`\s*\|\s*{re.escape(unit)}\s*\|", text), (name, field, unit)
