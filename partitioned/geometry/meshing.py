"""build_mesh: gmsh on rank 0, an on-disk .msh cache, DOLFINx mesh + tags."""
from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI

from foundation import compat, tags
from . import generators as G

# number of gmsh mesh generations in this process (the cache test reads it)
GMSH_RUNS = 0
LAST_TIMING: dict = {}
LAST_HANDOVER: dict = {}  # what handover_model dropped/merged in this process (rank 0)


@dataclass
class MeshBundle:
    mesh: object
    cell_tags: object
    facet_tags: object
    mode: str
    generator: str
    dimensions: dict
    refinement: int
    msh_path: str
    mesh_size: float = 1.0
    options: dict = field(default_factory=dict)
    from_cache: bool = False

    @property
    def axisymmetric(self) -> bool:
        return self.mode == "axisymmetric"


def default_cache_dir() -> str:
    return os.path.join(os.path.expanduser("~"), ".cache", "partitioned", "meshes")


def _code_version() -> str:
    """GENERATOR_VERSION plus a hash of the generating source code."""
    h = hashlib.sha256(G.GENERATOR_VERSION.encode())
    for mod in (G.__file__, __file__):
        with open(mod, "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:16]


def cache_key(generator, mode, dims, refinement, mesh_size, opts) -> str:
    import gmsh
    payload = json.dumps({"g": generator, "m": mode, "d": dims, "r": int(refinement),
                          "s": float(mesh_size), "o": opts, "v": _code_version(),
                          "gmsh": gmsh.__version__}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def build_mesh(generator, mode, dimensions=None, refinement=0, mesh_size=1.0,
               options=None, comm=MPI.COMM_WORLD, cache_dir=None) -> MeshBundle:
    """Build (or read from the cache) a tagged mesh; see the package docstring."""
    global GMSH_RUNS
    dims, opts = G.resolve(generator, mode, dimensions, options)
    G.make_profile(generator, mode, dims, opts)  # validate dims on every rank
    gdim = 3 if mode == "3d" else 2
    cache_dir = cache_dir or default_cache_dir()
    path = os.path.join(cache_dir, f"{generator}-{mode}-r{refinement}-"
                        f"{cache_key(generator, mode, dims, refinement, mesh_size, opts)}.msh")
    from_cache = False
    err = None
    own = False
    import gmsh
    if comm.rank == 0:
        try:
            own = not (hasattr(gmsh, "isInitialized") and gmsh.isInitialized())
            if own:
                gmsh.initialize()
            gmsh.option.setNumber("General.Terminal", 0)
            gmsh.model.add(f"partitioned-{generator}")
            if os.path.exists(path):
                gmsh.merge(path)
                from_cache = True
            else:
                t0 = time.perf_counter()
                _generate(generator, mode, dims, opts, refinement, mesh_size)
                GMSH_RUNS += 1
                LAST_TIMING.clear()
                LAST_TIMING.update(gmsh_seconds=time.perf_counter() - t0)
                os.makedirs(cache_dir, exist_ok=True)
                tmp = f"{path}.{os.getpid()}.tmp.msh"
                gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
                gmsh.write(tmp)
                os.replace(tmp, path)
                # read back, so a fresh mesh and a cached one are identical
                # (the .msh text is not bit-exact for every coordinate)
                gmsh.model.remove()
                gmsh.model.add(f"partitioned-{generator}")
                gmsh.merge(path)
            # fresh and cached alike: only what the physical groups reference
            LAST_HANDOVER.clear()
            LAST_HANDOVER.update(handover_model())
        except Exception as e:  # report on all ranks instead of hanging
            import traceback
            traceback.print_exc()
            err = e
    err_msg = comm.bcast(None if err is None else repr(err), root=0)
    if err_msg is not None:
        if comm.rank == 0:
            _gmsh_cleanup(own)
            raise err
        raise RuntimeError(f"mesh generation failed on rank 0: {err_msg}")
    from_cache = comm.bcast(from_cache, root=0)
    model = gmsh.model if comm.rank == 0 else None
    mesh, ct, ft = compat.model_to_mesh(model, comm, 0, gdim)
    if comm.rank == 0:
        _gmsh_cleanup(own)
    ct.name, ft.name = "cell_tags", "facet_tags"
    mesh.topology.create_connectivity(gdim - 1, gdim)
    return MeshBundle(mesh, ct, ft, mode, generator, dims, int(refinement), path,
                      float(mesh_size), opts, from_cache)


# Coincident nodes closer than this (relative to the model's extent) are one
# node: the .msh text keeps 16 significant digits, so true duplicates differ
# by ~1e-16 of the extent, while the smallest edge of any generator here is
# > 1e-5 of it (0.1 mm in a 1 m model); 1e-9 is far from both.
DUPLICATE_TOLERANCE = 1e-9


def handover_model() -> dict:
    """Replace gmsh's current model by a discrete one that holds exactly what
    its physical groups reference, numbered 1..N, for ``model_to_mesh``.

    DOLFINx's ``extract_geometry`` (0.5.2 and 0.9) takes *every* node of the
    model and asserts that the tags are exactly 1..N.  A revolved, fragmented
    model violates that by luck: nodes of entities outside every physical
    group (measured: 134 at 3D cns refinement -1, among them 29 coincident
    pairs on the revolution seam) are dropped when the .msh is written, which
    leaves gaps in the tags of the read-back (cached) model.  Here nodes
    referenced by no cell are dropped, coincident referenced nodes are merged
    (a crack otherwise), and nodes and elements are renumbered in order.
    Facet nodes that no cell references are an error.  Returns counts."""
    import gmsh
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree
    m = gmsh.model
    groups = []  # (dim, tag, name, [(element type, node tags)])
    for dim, pg in m.getPhysicalGroups():
        parts = []
        for ent in m.getEntitiesForPhysicalGroup(dim, pg):
            types, _, nodes = m.mesh.getElements(dim, ent)
            parts += [(int(t), np.asarray(n, dtype=np.int64)) for t, n in zip(types, nodes)]
        groups.append((dim, pg, m.getPhysicalName(dim, pg), parts))
    if not groups:
        raise ValueError("gmsh model has no physical groups: nothing to hand to DOLFINx")
    tdim = max(g[0] for g in groups)
    ntags, coords, _ = m.mesh.getNodes()
    ntags = np.asarray(ntags, dtype=np.int64)
    row = np.full(int(ntags.max()) + 1, -1, dtype=np.int64)
    row[ntags] = np.arange(len(ntags))
    X = np.asarray(coords).reshape(-1, 3)
    ref = np.unique(np.concatenate([n for g in groups if g[0] == tdim for _, n in g[3]]))
    other = np.concatenate([n for g in groups if g[0] != tdim for _, n in g[3]] or [ref])
    if np.any(row[ref] < 0):
        raise ValueError("gmsh elements reference nodes the model does not hold")
    stray = np.setdiff1d(other, ref)
    if stray.size:
        raise ValueError(f"{stray.size} nodes of lower-dimensional physical groups belong to no cell")
    Xr = X[row[ref]]
    tol = DUPLICATE_TOLERANCE * float(np.ptp(Xr, axis=0).max())
    pairs = np.array(sorted(cKDTree(Xr).query_pairs(tol)), dtype=np.int64).reshape(-1, 2)
    n = len(ref)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    # labels are numbered in order of first appearance: node k of ref -> label[k]
    nnew, label = connected_components(graph, directed=False)
    first = np.full(nnew, n, dtype=np.int64)
    np.minimum.at(first, label, np.arange(n))
    new_of_tag = np.zeros(row.shape[0], dtype=np.int64)
    new_of_tag[ref] = label + 1
    name = m.getCurrent()
    m.remove()
    m.add(name)
    # one discrete entity per (group, element type); all nodes on the first cell entity
    ent_tag = {d: 0 for d in range(tdim + 1)}
    elem_tag = 1
    entities = []
    for dim, pg, pname, parts in sorted(groups, key=lambda g: -g[0]):
        ents = []
        by_type: dict[int, list] = {}
        for etype, nodes in parts:
            by_type.setdefault(etype, []).append(nodes)
        for etype, chunks in by_type.items():
            ent_tag[dim] += 1
            e = m.addDiscreteEntity(dim, ent_tag[dim])
            if not entities:
                m.mesh.addNodes(dim, e, np.arange(1, nnew + 1), Xr[first].ravel())
            nodes = new_of_tag[np.concatenate(chunks)]
            npe = m.mesh.getElementProperties(etype)[3]
            ne = len(nodes) // npe
            m.mesh.addElements(dim, e, [etype], [np.arange(elem_tag, elem_tag + ne)], [nodes])
            elem_tag += ne
            ents.append(e)
            entities.append((dim, e))
        m.addPhysicalGroup(dim, ents, pg)
        if pname:
            m.setPhysicalName(dim, pg, pname)
    return {"nodes": nnew, "dropped_unreferenced": int(len(ntags) - n),
            "merged_duplicates": int(n - nnew), "elements": int(elem_tag - 1)}


def _gmsh_cleanup(own):
    import gmsh
    try:
        gmsh.model.remove()
    except Exception:
        pass
    if own:
        gmsh.finalize()


# --------------------------------------------------------------- generation
def _generate(generator, mode, dims, opts, refinement, mesh_size):
    """Build and mesh.  In 3D the profile is revolved once by 2*pi; a profile
    off the axis (annular channel) is revolved as two glued half turns
    instead, since the seam face of a full turn makes the 3D mesher fail
    (PLC error).  (Half turns in turn fail for the coarse 3D cns.)"""
    strategy = None
    if mode == "3d" and generator != "box":
        strategy = "halves" if generator == "channel" and dims["r_inner"] > 0 else "full"
    _generate_once(generator, mode, dims, opts, refinement, mesh_size, strategy)


def _generate_once(generator, mode, dims, opts, refinement, mesh_size, strategy):
    import gmsh
    occ = gmsh.model.occ
    prof = G.make_profile(generator, mode, dims, opts)
    prof.build(occ)
    tdim = 3 if mode == "3d" else 2
    if strategy is not None:
        surfs = gmsh.model.getEntities(2)
        vols = []
        if strategy == "full":
            out = occ.revolve(surfs, 0, 0, 0, 0, 1, 0, 2 * math.pi)
            vols = [e for e in out if e[0] == 3]
            occ.remove(surfs, recursive=False)
        else:
            copy = occ.copy(surfs)
            occ.rotate(copy, 0, 0, 0, 0, 1, 0, math.pi)
            for ss in (surfs, copy):
                out = occ.revolve(ss, 0, 0, 0, 0, 1, 0, math.pi)
                vols += [e for e in out if e[0] == 3]
        occ.synchronize()
        if len(vols) > 1:
            occ.fragment(vols[:1], vols[1:])
        occ.rotate(gmsh.model.occ.getEntities(3), 0, 0, 0, 1, 0, 0, math.pi / 2)
        occ.synchronize()

    scale = float(mesh_size) * 2.0 ** (-int(refinement))

    def coords_rz(x, y, z):
        if mode == "3d":
            if generator == "box":
                return x, z
            return math.hypot(x, y), z
        return x, y

    def size_cb(dim, tag, x, y, z, lc=None):
        r, zz = coords_rz(x, y, z)
        return scale * prof.size(r, zz)

    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.Algorithm", 6)
    gmsh.option.setNumber("Mesh.Algorithm3D", 1)
    gmsh.model.mesh.setSizeCallback(size_cb)
    gmsh.model.mesh.generate(tdim)
    _classify(prof, mode, generator, tdim)


def _classify(prof, mode, generator, tdim):
    import gmsh
    ntags, ncoords, _ = gmsh.model.mesh.getNodes()
    lookup = np.zeros(int(ntags.max()) + 1, dtype=np.int64)
    lookup[ntags.astype(np.int64)] = np.arange(len(ntags))
    X = ncoords.reshape(-1, 3)
    if mode == "3d":
        if generator == "box":
            R, Z = X[:, 0], X[:, 2]
        else:
            R, Z = np.hypot(X[:, 0], X[:, 1]), X[:, 2]
    else:
        R, Z = X[:, 0], X[:, 1]
    extent = float(max(np.ptp(X[:, 0]), np.ptp(X[:, 1]), np.ptp(X[:, 2])))
    tol = 1e-7 * extent + 1e-12

    cell_name = {}
    for _, ent in gmsh.model.getEntities(tdim):
        types, _, nodes = gmsh.model.mesh.getElements(tdim, ent)
        idx = lookup[np.asarray(nodes[0], dtype=np.int64)]
        nv = len(idx) // (tdim + 1) if len(types) else 0
        idx = idx.reshape(nv, -1)[:, : tdim + 1]
        rc, zc = R[idx].mean(axis=1), Z[idx].mean(axis=1)
        names = prof.classify_cells(rc, zc)
        vals, counts = np.unique(names.astype(str), return_counts=True)
        cell_name[ent] = str(vals[np.argmax(counts)])
    groups: dict[str, list[int]] = {}
    for ent, n in cell_name.items():
        groups.setdefault(n, []).append(ent)
    for n, ents in groups.items():
        gmsh.model.addPhysicalGroup(tdim, ents, tags.CELL[n])
        gmsh.model.setPhysicalName(tdim, tags.CELL[n], n)

    fgroups: dict[str, list[int]] = {}
    for _, ent in gmsh.model.getEntities(tdim - 1):
        up, _ = gmsh.model.getAdjacencies(tdim - 1, ent)
        cells = [cell_name[int(u)] for u in up if int(u) in cell_name]
        if not cells:
            continue
        nt, _, _ = gmsh.model.mesh.getNodes(tdim - 1, ent, includeBoundary=True)
        if len(nt) == 0:
            continue
        idx = lookup[np.asarray(nt, dtype=np.int64)]
        name = prof.classify_facet(cells, R[idx], Z[idx], tol)
        if name is not None:
            fgroups.setdefault(name, []).append(ent)
    for n, ents in fgroups.items():
        gmsh.model.addPhysicalGroup(tdim - 1, ents, tags.FACET[n])
        gmsh.model.setPhysicalName(tdim - 1, tags.FACET[n], n)
