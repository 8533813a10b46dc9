"""Exact interface transfers between subsolvers' auxiliary spaces.

All submeshes are cut from one conforming parent mesh, so interface nodes
(vertices and P2 edge nodes) of two submeshes coincide to round-off and every
transfer is a 0/1 matrix between dof sets, built once: owned interface nodes
of the receiving space, their coordinates, an allgather of the sending
space's interface nodes (small: interface only) and a KD-tree. The matrices
are PETSc AIJ with global indices, so the same code runs on any number of
processes.
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc
from scipy.spatial import cKDTree

import dolfinx.fem

from foundation import tags as T


class InterfaceMismatch(RuntimeError):
    """Interface nodes of two submeshes do not coincide."""


def interface_nodes(V, facet_tags, names):
    """Owned local node (block) indices of V on the facets tagged with any of
    ``names``; all owned nodes when ``names`` is None."""
    n_owned = V.dofmap.index_map.size_local
    if names is None:
        return np.arange(n_owned, dtype=np.int32)
    mesh = V.mesh
    fdim = mesh.topology.dim - 1
    values = [T.FACET[n] for n in names]
    facets = facet_tags.indices[np.isin(facet_tags.values, values)]
    mesh.topology.create_connectivity(fdim, mesh.topology.dim)
    nodes = dolfinx.fem.locate_dofs_topological(V, fdim, facets)
    return np.asarray(nodes[nodes < n_owned], dtype=np.int32)


def _global_nodes(V, local_nodes):
    return np.asarray(V.dofmap.index_map.local_to_global(np.asarray(local_nodes, dtype=np.int32)),
                      dtype=np.int64)


class Transfer:
    """``y_to = M @ y_from``: copies interface values from space ``V_from``
    (on one submesh) into ``V_to`` (on another). ``rows`` are the local
    (unrolled) indices of the receiving vector that the map fills: the data
    a coupling field carries.
    """

    def __init__(self, V_from, tags_from, names_from, V_to, tags_to, names_to, what: str):
        comm = V_to.mesh.comm
        bs = V_to.dofmap.index_map_bs
        if V_from.dofmap.index_map_bs != bs:
            raise ValueError(f"{what}: block sizes differ ({V_from.dofmap.index_map_bs} vs {bs})")
        src = interface_nodes(V_from, tags_from, names_from)
        dst = interface_nodes(V_to, tags_to, names_to)
        x_src = V_from.tabulate_dof_coordinates()[src]
        g_src = _global_nodes(V_from, src)
        x_all = np.vstack(comm.allgather(x_src))
        g_all = np.concatenate(comm.allgather(g_src))
        x_dst = V_to.tabulate_dof_coordinates()[dst]
        scale = max(np.ptp(x_all, axis=0).max() if len(x_all) else 1.0, 1e-300)
        if len(x_all):
            dist, idx = cKDTree(x_all).query(x_dst, k=1)
        else:
            dist, idx = np.full(len(x_dst), np.inf), np.zeros(len(x_dst), dtype=int)
        bad = dist > 1e-9 * scale
        n_bad = comm.allreduce(int(bad.sum()), op=MPI.SUM)
        if n_bad:
            raise InterfaceMismatch(f"{what}: {n_bad} receiving interface nodes have no "
                                    f"coinciding sending node (submeshes not conforming?)")
        g_dst = _global_nodes(V_to, dst)
        n_to = V_to.dofmap.index_map.size_local * bs
        n_from = V_from.dofmap.index_map.size_local * bs
        M = PETSc.Mat().createAIJ(((n_to, None), (n_from, None)), nnz=(1, 1), comm=comm)
        M.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
        for c in range(bs):
            rows = (g_dst * bs + c).astype(PETSc.IntType)
            cols = (g_all[idx] * bs + c).astype(PETSc.IntType)
            for r, col in zip(rows, cols):
                M.setValue(r, col, 1.0)
        M.assemble()
        self.M = M
        rows = (dst[:, None] * bs + np.arange(bs)[None, :]).ravel()
        order = np.argsort(rows, kind="stable")
        self.rows = rows[order].astype(np.int32)
        #: per entry of ``rows``: its component and its node's coordinates [m]
        #: (what identifies the entry on any partition: checkpoints)
        self.row_components = np.tile(np.arange(bs, dtype=np.int32), len(dst))[order]
        self.row_coordinates = np.repeat(np.asarray(x_dst, dtype=np.float64).reshape(-1, 3),
                                         bs, axis=0)[order]
        self.what = what

    def apply(self, y_from):
        """The receiving-space vector holding the transferred values."""
        y = self.M.createVecLeft()
        self.M.mult(y_from, y)
        return y
