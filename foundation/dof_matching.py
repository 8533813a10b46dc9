"""Finding stored dofs again on another partition of the same mesh.

A checkpoint stores every dof with a label (sub-field or interface field,
component) and its coordinates, because dof numbers depend on how the mesh
was partitioned: a run on 2 processes numbers them differently from a run
on 1, and even two runs on 2 processes may (the graph partitioner is not
deterministic). Labels and coordinates do not change, so they identify a
dof across runs."""
from __future__ import annotations

import numpy as np


def match_labelled_points(stored_labels, stored_coords, labels, coords, what: str) -> np.ndarray:
    """``order`` with ``stored[order[i]]`` the stored dof of dof ``i`` here.

    ``*_labels``: (n, 2) integer labels, ``*_coords``: (n, 3) coordinates [m].
    Dofs match when their labels are equal and their coordinates lie within
    1e-6 x the smallest distance between two dofs of one label (round-off of
    coordinates computed on different cells is far below that; a different
    mesh is far above). Raises ValueError, prefixed by ``what``, when the
    counts, labels or coordinates do not match one to one."""
    from scipy.spatial import cKDTree
    lab_s = np.asarray(stored_labels).reshape(-1, 2)
    xyz_s = np.asarray(stored_coords, dtype=np.float64).reshape(-1, 3)
    labels = np.asarray(labels).reshape(-1, 2)
    coords = np.asarray(coords, dtype=np.float64).reshape(-1, 3)
    if lab_s.shape[0] != labels.shape[0]:
        raise ValueError(f"{what} does not match this mesh ({lab_s.shape[0]} stored dofs, "
                         f"{labels.shape[0]} here)")
    keys_s = [tuple(k) for k in np.unique(lab_s, axis=0)]
    keys = [tuple(k) for k in np.unique(labels, axis=0)]
    if keys_s != keys:
        raise ValueError(f"{what} does not match this space (labels {keys_s} stored, "
                         f"{keys} here)")
    sel_s = [np.flatnonzero((lab_s == k).all(axis=1)) for k in keys]
    sel = [np.flatnonzero((labels == k).all(axis=1)) for k in keys]
    h = np.inf   # the mesh size: the smallest distance between two dofs of one label
    for j in sel:
        if j.size > 1:
            h = min(h, float(cKDTree(coords[j]).query(coords[j], k=2)[0][:, 1].min()))
    if not np.isfinite(h) or h <= 0.0:
        h = max(1.0, float(np.abs(coords).max(initial=0.0)))
    tol = 1e-6 * h
    order = np.empty(labels.shape[0], dtype=np.int64)
    for k, js, j in zip(keys, sel_s, sel):
        if js.size != j.size:
            raise ValueError(f"{what} does not match this mesh (label {k}: {js.size} stored "
                             f"dofs, {j.size} here)")
        dist, idx = cKDTree(xyz_s[js]).query(coords[j])
        if dist.size and (dist.max() > tol or np.unique(idx).size != idx.size):
            raise ValueError(f"{what} does not match this mesh (label {k}: dof distance "
                             f"{dist.max():.3e} m, tolerance {tol:.3e} m = 1e-6 x the smallest "
                             "dof spacing)")
        order[j] = js[idx]
    return order
