"""Cell submeshes of regions and the dura surface submesh, with their tags."""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
import dolfinx.mesh

from foundation import compat, tags
from .report import entity_vertices


@dataclass
class SubmeshBundle:
    mesh: object
    cell_tags: object
    facet_tags: object
    parent_cells: np.ndarray     # submesh cell -> parent entity (cell, or facet for the dura)
    vertex_map: np.ndarray       # submesh vertex -> parent vertex
    geometry_map: np.ndarray     # submesh geometry node -> parent geometry node
    mode: str = ""
    generator: str = ""
    dimensions: dict = None
    refinement: int = 0
    extra: dict = field(default_factory=dict)   # e.g. level_positions for the subsolvers


def _meshtags(mesh, dim, idx, vals):
    idx = np.asarray(idx, dtype=np.int32)
    vals = np.asarray(vals, dtype=np.int32)
    order = np.argsort(idx, kind="stable")
    idx, vals = idx[order], vals[order]
    idx, first = np.unique(idx, return_index=True)
    return dolfinx.mesh.meshtags(mesh, dim, idx, vals[first])


def _tag_by_vertices(parent, pdim, p_idx, p_vals, sub, sdim, vertex_map, k=None):
    """Tag ``sdim``-entities of ``sub`` whose parent-vertex sets match (or, with
    ``k``, are k-subsets of) the vertex sets of tagged ``pdim``-entities of the
    parent.  Returns (indices, values)."""
    pv = entity_vertices(parent, pdim)[np.asarray(p_idx, dtype=np.int64)]
    lut = {}
    nsub = sdim + 1
    for verts, val in zip(pv, p_vals):
        for c in combinations(sorted(verts.tolist()), nsub):
            lut.setdefault(c, int(val))
    sv = entity_vertices(sub, sdim)
    mapped = np.sort(vertex_map[sv], axis=1)
    idx, vals = [], []
    for i, row in enumerate(mapped):
        v = lut.get(tuple(row.tolist()))
        if v is not None:
            idx.append(i)
            vals.append(v)
    return np.array(idx, dtype=np.int32), np.array(vals, dtype=np.int32)


def extract_submesh(bundle, region_names) -> SubmeshBundle:
    """Cell submesh of the union of ``region_names`` (tags.REGIONS names or
    single cell tags), with cell tags and all parent facet tags whose facets
    lie in it (interfaces become exterior facets and keep their tag; interior
    cross-sections stay interior)."""
    if isinstance(region_names, str):
        region_names = [region_names]
    mesh = bundle.mesh
    tdim = mesh.topology.dim
    vals = set()
    for r in region_names:
        if r not in tags.REGIONS and r not in tags.CELL:
            raise ValueError(f"unknown region {r!r}; valid: {sorted(set(tags.REGIONS) | set(tags.CELL))}")
        vals.update(tags.cell_values(r))
    ct = bundle.cell_tags
    ci, cv = np.asarray(ct.indices), np.asarray(ct.values)
    cells = np.sort(ci[np.isin(cv, sorted(vals))]).astype(np.int32)
    sub, cmap, vmap, gmap = compat.create_submesh(mesh, tdim, cells)
    ncells = sub.topology.index_map(tdim).size_local + sub.topology.index_map(tdim).num_ghosts
    nparent = mesh.topology.index_map(tdim).size_local + mesh.topology.index_map(tdim).num_ghosts
    pval = np.full(nparent, -1, dtype=np.int32)
    pval[ci] = cv
    sub_cell_tags = _meshtags(sub, tdim, np.arange(ncells), pval[cmap[:ncells]])
    ft = bundle.facet_tags
    sub.topology.create_entities(tdim - 1)
    fi, fvals = _tag_by_vertices(mesh, tdim - 1, ft.indices, ft.values, sub, tdim - 1, vmap)
    sub_facet_tags = _meshtags(sub, tdim - 1, fi, fvals)
    sub.topology.create_connectivity(tdim - 1, tdim)
    sub_cell_tags.name, sub_facet_tags.name = "cell_tags", "facet_tags"
    return SubmeshBundle(sub, sub_cell_tags, sub_facet_tags, cmap, vmap, gmap,
                         bundle.mode, bundle.generator, bundle.dimensions, bundle.refinement)


END_TAGS = ("rigid_wall", "dura_end", "open_cranial", "open_caudal", "wall")


def extract_dura(bundle) -> SubmeshBundle:
    """Surface (3D) or curve (axisymmetric) submesh of the ``dura`` facets.
    Its own facet tags mark where it meets ``rigid_wall`` (cranial attachment)
    and ``dura_end`` (Gamma^e); open ends keep ``open_cranial``/``open_caudal``."""
    mesh = bundle.mesh
    tdim = mesh.topology.dim
    fdim = tdim - 1
    ft = bundle.facet_tags
    fi, fv = np.asarray(ft.indices), np.asarray(ft.values)
    facets = np.sort(fi[fv == tags.FACET["dura"]]).astype(np.int32)
    sub, emap, vmap, gmap = compat.create_submesh(mesh, fdim, facets)
    n = sub.topology.index_map(fdim).size_local + sub.topology.index_map(fdim).num_ghosts
    cell_tags = _meshtags(sub, fdim, np.arange(n), np.full(n, tags.FACET["dura"]))
    sub.topology.create_entities(fdim - 1)
    end_vals = [tags.FACET[t] for t in END_TAGS]
    sel = np.isin(fv, end_vals)
    ei, ev = _tag_by_vertices(mesh, fdim, fi[sel], fv[sel], sub, fdim - 1, vmap)
    facet_tags = _meshtags(sub, fdim - 1, ei, ev)
    cell_tags.name, facet_tags.name = "cell_tags", "facet_tags"
    return SubmeshBundle(sub, cell_tags, facet_tags, emap, vmap, gmap,
                         bundle.mode, bundle.generator, bundle.dimensions, bundle.refinement)
