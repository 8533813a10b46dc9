"""Idealised, fully tagged CNS geometries (gmsh OCC) for the partitioned solvers.

Generators (see :mod:`.generators`; their dimensions and options:
:mod:`foundation.generator_tables`): ``cns`` (closed full CNS, axisymmetric or
3D), ``spinal_canal`` (a spinal segment), ``box`` and ``channel`` (small test
geometries).  Every region and boundary carries the tags of
:mod:`foundation.tags`.
"""
from foundation.generator_tables import GENERATORS  # noqa: F401
from .generators import default_dimensions, GENERATOR_VERSION, MODES  # noqa: F401
from .meshing import build_mesh, MeshBundle  # noqa: F401
from .report import mesh_report, format_report, write_mesh_outputs  # noqa: F401
from .submesh import extract_submesh, extract_dura, SubmeshBundle  # noqa: F401

__all__ = ["GENERATORS", "default_dimensions", "build_mesh", "MeshBundle", "mesh_report",
           "format_report", "write_mesh_outputs", "extract_submesh", "extract_dura",
           "SubmeshBundle"]
