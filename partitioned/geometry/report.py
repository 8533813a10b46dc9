"""Mesh statistics (volumes, areas, quality) and output files."""
from __future__ import annotations

import json
import math
import os

import numpy as np
from mpi4py import MPI

from foundation import compat, tags


def vertex_to_node(mesh) -> np.ndarray:
    """Local vertex index -> geometry node index (P1 geometry)."""
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim, 0)
    c2v = mesh.topology.connectivity(tdim, 0)
    dm = compat.geometry_dofmap(mesh)
    nv = mesh.topology.index_map(0).size_local + mesh.topology.index_map(0).num_ghosts
    out = np.full(nv, -1, dtype=np.int64)
    k = tdim + 1
    out[np.asarray(c2v.array).reshape(-1, k)] = dm[:, :k]
    return out


def entity_vertices(mesh, dim) -> np.ndarray:
    """(num local entities of dim, dim+1) vertex indices."""
    mesh.topology.create_entities(dim)
    mesh.topology.create_connectivity(dim, 0)
    return np.asarray(mesh.topology.connectivity(dim, 0).array).reshape(-1, dim + 1)


def simplex_measure(P: np.ndarray, axisymmetric: bool) -> np.ndarray:
    """P: (n, k+1, 3) vertex coordinates; k-volume (times 2 pi r_centroid)."""
    k = P.shape[1] - 1
    if k == 0:
        m = np.ones(P.shape[0])
    else:
        E = P[:, 1:, :] - P[:, :1, :]
        Gm = np.einsum("nik,njk->nij", E, E)
        m = np.sqrt(np.abs(np.linalg.det(Gm))) / math.factorial(k)
    if axisymmetric:
        m = m * 2.0 * math.pi * P[:, :, 0].mean(axis=1)
    return m


def simplex_quality(P: np.ndarray) -> np.ndarray:
    """Shape measure in (0, 1], 1 for the regular simplex."""
    k = P.shape[1] - 1
    if k < 2:
        return np.ones(P.shape[0])
    m = simplex_measure(P, False)
    l2 = np.zeros(P.shape[0])
    for i in range(k + 1):
        for j in range(i + 1, k + 1):
            l2 += np.sum((P[:, i] - P[:, j]) ** 2, axis=1)
    if k == 2:
        return 4.0 * math.sqrt(3.0) * m / l2
    return 12.0 * (3.0 * m) ** (2.0 / 3.0) / l2


def _owned(mesh, dim):
    return mesh.topology.index_map(dim).size_local


def mesh_report(bundle) -> dict:
    """Cells/volume per cell tag and region, facets/measure per facet tag,
    minimum element quality; MPI-reduced (identical on every rank)."""
    mesh = bundle.mesh
    comm = mesh.comm
    tdim = mesh.topology.dim
    fdim = tdim - 1
    axi = bundle.mode == "axisymmetric"
    X = mesh.geometry.x
    v2n = vertex_to_node(mesh)
    ncl = _owned(mesh, tdim)
    cv = entity_vertices(mesh, tdim)[:ncl]
    Pc = X[v2n[cv]]
    vol = simplex_measure(Pc, axi)
    qual = simplex_quality(Pc)

    ct = bundle.cell_tags
    ci, cvals = np.asarray(ct.indices), np.asarray(ct.values)
    keep = ci < ncl
    ci, cvals = ci[keep], cvals[keep]
    cells = {}
    for name, val in tags.CELL.items():
        sel = ci[cvals == val]
        n = comm.allreduce(int(sel.size), op=MPI.SUM)
        if n == 0:
            continue
        cells[name] = {"tag": val, "cells": n,
                       "volume": comm.allreduce(float(vol[sel].sum()), op=MPI.SUM)}
    regions = {}
    for rname, members in tags.REGIONS.items():
        present = [m for m in members if m in cells]
        if present:
            regions[rname] = {"cells": sum(cells[m]["cells"] for m in present),
                              "volume": sum(cells[m]["volume"] for m in present)}

    ft = bundle.facet_tags
    fi, fvals = np.asarray(ft.indices), np.asarray(ft.values)
    nfl = _owned(mesh, fdim)
    keep = fi < nfl
    fi, fvals = fi[keep], fvals[keep]
    fv = entity_vertices(mesh, fdim)
    facets = {}
    extents = {}
    for name, val in tags.FACET.items():
        sel = fi[fvals == val]
        n = comm.allreduce(int(sel.size), op=MPI.SUM)
        if n == 0:
            continue
        P = X[v2n[fv[sel]]]
        facets[name] = {"tag": val, "facets": n,
                        "measure": comm.allreduce(float(simplex_measure(P, axi).sum()) if sel.size else 0.0,
                                                  op=MPI.SUM)}
        pts = P.reshape(-1, 3)
        lo = pts.min(axis=0) if pts.size else np.full(3, np.inf)
        hi = pts.max(axis=0) if pts.size else np.full(3, -np.inf)
        extents[name] = (np.array([comm.allreduce(float(v), op=MPI.MIN) for v in lo]),
                         np.array([comm.allreduce(float(v), op=MPI.MAX) for v in hi]))

    rep = {
        "generator": bundle.generator, "mode": bundle.mode,
        "refinement": bundle.refinement, "mesh_size": getattr(bundle, "mesh_size", 1.0),
        "dimensions": dict(bundle.dimensions),
        "num_cells": mesh.topology.index_map(tdim).size_global,
        "num_vertices": mesh.topology.index_map(0).size_global,
        "min_quality": comm.allreduce(float(qual.min()) if qual.size else 1.0, op=MPI.MIN),
        "mean_quality": comm.allreduce(float(qual.sum()), op=MPI.SUM)
        / max(mesh.topology.index_map(tdim).size_global, 1),
        "cells": cells, "regions": regions, "facets": facets,
    }
    if bundle.generator == "cns" and all(k in regions for k in ("parenchyma", "ventricles", "spinal_sas", "cranial_sas")):
        rep["derived"] = _cns_derived(rep, extents, bundle.mode)
    return rep


def _cns_derived(rep, ext, mode):
    reg = rep["regions"]
    out = {"brain_volume": reg["parenchyma"]["volume"] + reg["ventricles"]["volume"],
           "ventricle_volume": reg["ventricles"]["volume"],
           "cranial_sas_volume": reg["cranial_sas"]["volume"],
           "spinal_sas_volume": reg["spinal_sas"]["volume"],
           "csf_volume": reg["fluid"]["volume"]}
    if "rigid_wall" in ext and "sigma_cranial" in ext:
        rhi, shi = ext["rigid_wall"][1], ext["sigma_cranial"][1]
        zi = 2 if mode == "3d" else 1
        out["sas_thickness_vertex"] = float(rhi[zi] - shi[zi])
        out["sas_thickness_lateral"] = float(rhi[0] - shi[0])
    if "foramen_magnum" in rep["facets"]:
        out["foramen_magnum_sas_area"] = rep["facets"]["foramen_magnum"]["measure"]
    return out


def format_report(report: dict) -> str:
    """Human-readable table (volumes in mL, areas in cm^2)."""
    L = [f"mesh report: {report['generator']} ({report['mode']}), refinement "
         f"{report['refinement']}, mesh_size {report.get('mesh_size', 1.0)}",
         f"  cells {report['num_cells']}, vertices {report['num_vertices']}, "
         f"min quality {report['min_quality']:.3f}, mean quality {report['mean_quality']:.3f}",
         "", f"  {'cell tag':<20}{'tag':>5}{'cells':>10}{'volume [mL]':>14}"]
    vol_scale, area_scale = 1e6, 1e4
    two_d = report["mode"] == "planar"
    if two_d:
        vol_scale, area_scale = 1e4, 1e2  # planar: area [cm^2], length [cm]
        L[-1] = f"  {'cell tag':<20}{'tag':>5}{'cells':>10}{'area [cm2]':>14}"
    for n, c in report["cells"].items():
        L.append(f"  {n:<20}{c['tag']:>5}{c['cells']:>10}{c['volume'] * vol_scale:>14.3f}")
    L += ["", f"  {'region':<25}{'cells':>10}{'volume':>14}"]
    for n, c in report["regions"].items():
        L.append(f"  {n:<25}{c['cells']:>10}{c['volume'] * vol_scale:>14.3f}")
    unit = "length [cm]" if two_d else "area [cm2]"
    L += ["", f"  {'facet tag':<20}{'tag':>5}{'facets':>10}{unit:>14}"]
    for n, c in report["facets"].items():
        L.append(f"  {n:<20}{c['tag']:>5}{c['facets']:>10}{c['measure'] * area_scale:>14.4f}")
    if "derived" in report:
        L += ["", "  derived:"]
        for k, v in report["derived"].items():
            if "thickness" in k:
                L.append(f"    {k:<28}{v * 1e3:10.3f} mm")
            elif "area" in k:
                L.append(f"    {k:<28}{v * 1e4:10.3f} cm2")
            else:
                L.append(f"    {k:<28}{v * 1e6:10.3f} mL")
    return "\n".join(L) + "\n"


def write_mesh_outputs(bundle, outdir) -> dict:
    """mesh.xdmf (+ tags), mesh.png (2D), report.txt, report.json."""
    import dolfinx.io
    mesh = bundle.mesh
    comm = mesh.comm
    tdim = mesh.topology.dim
    if comm.rank == 0:
        os.makedirs(outdir, exist_ok=True)
    comm.barrier()
    mesh.topology.create_connectivity(tdim - 1, tdim)
    with dolfinx.io.XDMFFile(comm, os.path.join(outdir, "mesh.xdmf"), "w") as xf:
        xf.write_mesh(mesh)
        compat.write_meshtags(xf, mesh, bundle.cell_tags)
        compat.write_meshtags(xf, mesh, bundle.facet_tags)
    rep = mesh_report(bundle)
    if tdim == 2:
        _plot(bundle, os.path.join(outdir, "mesh.png"))
    if comm.rank == 0:
        with open(os.path.join(outdir, "report.txt"), "w") as f:
            f.write(format_report(rep))
        with open(os.path.join(outdir, "report.json"), "w") as f:
            json.dump(rep, f, indent=1, default=_jsonable)
    return rep


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer, np.floating)):
        return o.item()
    raise TypeError(type(o))


def _plot(bundle, path):
    mesh = bundle.mesh
    comm = mesh.comm
    X = mesh.geometry.x
    v2n = vertex_to_node(mesh)
    ncl = _owned(mesh, 2)
    tri = X[v2n[entity_vertices(mesh, 2)[:ncl]]][:, :, :2]
    val = np.zeros(ncl, dtype=np.int32)
    ct = bundle.cell_tags
    keep = np.asarray(ct.indices) < ncl
    val[np.asarray(ct.indices)[keep]] = np.asarray(ct.values)[keep]
    tri_all = comm.gather(tri, root=0)
    val_all = comm.gather(val, root=0)
    if comm.rank != 0:
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Patch
    tri = np.concatenate(tri_all)
    val = np.concatenate(val_all)
    inv = {v: k for k, v in tags.CELL.items()}
    present = sorted(set(val.tolist()))
    cmap = plt.get_cmap("tab10")
    colour = {v: cmap(i % 10) for i, v in enumerate(present)}
    cols = [colour[v] for v in val]
    tall = np.ptp(tri[:, :, 1]) > 3 * np.ptp(tri[:, :, 0]) and bundle.generator == "cns"
    panels = 2 if tall else 1
    fig, axes = plt.subplots(1, panels, figsize=(5 * panels + 2, 8))
    axes = np.atleast_1d(axes)
    for k, ax in enumerate(axes):
        ax.add_collection(PolyCollection(tri, facecolors=cols, edgecolors="k", linewidths=0.05))
        ax.set_aspect("equal")
        ax.set_xlabel("r [m]" if bundle.mode == "axisymmetric" else "x [m]")
        ax.set_ylabel("z [m]" if bundle.mode == "axisymmetric" else "y [m]")
        if k == 0 and tall:
            ax.set_xlim(0, np.max(tri[:, :, 0]) * 1.02)
            zmax = np.max(tri[:, :, 1])
            ax.set_ylim(zmax - 2.4 * np.max(tri[:, :, 0]), zmax + 0.005)
            ax.set_title("cranial part")
        else:
            ax.autoscale_view()
            if tall:
                ax.set_aspect("auto")
                ax.set_title("whole profile (r stretched)")
    axes[-1].legend(handles=[Patch(color=colour[v], label=inv.get(v, str(v))) for v in present],
                    loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize=8)
    fig.suptitle(f"{bundle.generator} ({bundle.mode}), refinement {bundle.refinement}")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
