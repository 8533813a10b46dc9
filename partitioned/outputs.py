"""Run outputs, written as the run goes so that an interrupted or failed run
keeps every completed step: quantities of interest (CSV, one row per step,
flushed), fields (VTK, P2 kept exactly — XDMF would silently drop P2 edge
values), and at the end (or on failure) PNG figures and a short summary."""
from __future__ import annotations

import csv
import errno
import json
import math
import os
from pathlib import Path

import numpy as np
from mpi4py import MPI

from foundation import compat


#: output.quantities names -> which recorded quantities they select
QUANTITY_GROUPS = {
    "icp": ("poroelastic.icp",),
    "foramen_magnum_flow": ("fluid.flow_rate_foramen_magnum", "fluid.mean_pressure_foramen_magnum"),
    "level_flows": ("fluid.flow_rate_level_",),
    "level_pressures": ("fluid.mean_pressure_level_",),
    "absorption": ("valve.", "fluid.mean_pressure_absorption", "fluid.absorption"),
    "injection": ("fluid.injection",),
    "dura_displacement": ("dura.",),
    "cord_displacement": ("poroelastic.displacement_", "poroelastic.max_displacement"),
    "volumes": ("fluid.fluid_volume", "poroelastic.tissue_volume_change", "dura.volume_change",
                "poroelastic.mean_pressure_"),
}


def select_quantities(quantities: dict, names) -> dict:
    """The quantities the config's ``output.quantities`` asks for."""
    prefixes = tuple(p for n in names for p in QUANTITY_GROUPS[n])
    return {k: v for k, v in quantities.items() if k.startswith(prefixes)}


class QuantityRecorder:
    """``quantities.csv``: time, step, coupling iterations and every subsolver's
    quantities of interest, one flushed row per step (rank 0 writes).
    ``keep_steps_before=k`` (a resumed run) keeps the rows of steps < k of an
    existing file and appends after them; otherwise the file is started anew."""

    def __init__(self, outdir: Path, comm=MPI.COMM_WORLD, keep_steps_before: int | None = None):
        self.path = Path(outdir) / "quantities.csv"
        self.comm = comm
        self._writer = None
        self._file = None
        self._columns = None
        self._keep = keep_steps_before
        self.opened = False  # this recorder has (re)written the file

    def _open(self, row: dict):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._columns = list(row)
        kept = []
        if self._keep is not None and self.path.exists():
            with open(self.path, newline="") as f:
                old = list(csv.DictReader(f))
            if old and list(old[0]) != self._columns:
                raise ValueError(f"{self.path}: its columns {list(old[0])} differ from this "
                                 f"run's {self._columns}")
            kept = [r for r in old if int(r["step"]) < self._keep]
        self._file = open(self.path, "w", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self._columns, extrasaction="ignore")
        self.opened = True
        self._writer.writeheader()
        self._writer.writerows(kept)

    def record(self, row: dict):
        if self.comm.rank != 0:
            return
        if self._writer is None:
            self._open(row)
        self._writer.writerow(row)
        self._file.flush()

    def close(self):
        if self._file is not None:
            self._file.close()
            self._file = None
            self._writer = None


def read_quantities(path: Path) -> dict[str, np.ndarray]:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


#: every field in ``fields/<subsolver>.pvd``: name -> (unit, meaning). Pressures
#: are deviations from the rest pressure p_0 (the quantities add p_0 back).
#: Axisymmetric vectors are (r, z) components, written as VTK's (x, y).
FIELD_UNITS = {
    "fluid": {"velocity": ("m/s", "CSF velocity u^f"),
              "pressure": ("Pa", "CSF pressure p^f - p_0")},
    "poroelastic": {"displacement": ("m", "tissue displacement d^p"),
                    "pore_pressure": ("Pa", "pore (ISF) pressure p^p - p_0"),
                    "total_pressure": ("Pa", "total pressure phi = alpha p^p - lambda div d^p")},
    "dura": {"dura_velocity": ("m/s", "dura velocity u^d"),
             "dura_displacement": ("m", "dura displacement d^d")},
}


def _lagrange_degree(V) -> int:
    """Degree k of a Lagrange space from its interpolation points per cell
    (binomial(k + tdim, tdim) of them on simplices)."""
    n = compat.interpolation_points(V).shape[0]
    tdim = V.mesh.topology.dim
    for k in range(1, 6):
        if math.comb(k + tdim, tdim) == n:
            return k
    raise ValueError(f"not a Lagrange space on simplices: {n} interpolation points per cell")


class _VTKGroup:
    """One subsolver's fields on one element, as DOLFINx's VTKFile requires of
    the functions of one file. Fields on different spaces (Taylor-Hood: P2
    velocity, P1 pressure) are interpolated into fresh Lagrange spaces of
    the highest degree present: exact for P1 in P2 (to round-off), so the
    VTK file holds the P2 field at every node and the P1 field unchanged."""

    def __init__(self, subsolver):
        self.subsolver = subsolver
        fields = subsolver.fields()
        self.names = [f.name for f in fields]
        self.targets = None
        if len({id(f.function_space) for f in fields}) == 1:
            return   # one space already (the dura): written as it is
        import dolfinx.fem
        mesh = fields[0].function_space.mesh
        k = max(_lagrange_degree(f.function_space) for f in fields)
        made = {}
        self.targets = []
        for f in fields:
            bs = f.function_space.dofmap.index_map_bs
            if bs not in made:
                made[bs] = compat.function_space(mesh, ("Lagrange", k) + (((bs,),) if bs > 1 else ()))
            self.targets.append(dolfinx.fem.Function(made[bs], name=f.name))
        # VTKFile lays out points by the first space's dofs and (on 2D meshes)
        # copies the other spaces' values unpermuted: the dof numbering must agree
        tables = [compat.dof_table(V.dofmap) for V in made.values()]
        if any(t.shape != tables[0].shape or not np.array_equal(t, tables[0]) for t in tables[1:]):
            raise RuntimeError("VTK output: the Lagrange spaces of one file number their "
                               "nodes differently; VTKFile would misplace the values")

    def current(self) -> list:
        """The subsolver's fields now, ready for one VTKFile.write_function."""
        fields = self.subsolver.fields()
        if self.targets is None:
            return fields
        for src, dst in zip(fields, self.targets):
            dst.interpolate(src)
            dst.x.scatter_forward()
        return self.targets


class FieldWriter:
    """``fields/<subsolver>.pvd``: every ``interval`` steps one file per
    subsolver and time holding all its named fields (:data:`FIELD_UNITS`),
    P2 fields at every node (VTK Lagrange cells; XDMF would drop the edge
    values). The ``.pvd`` index is rewritten after every write, so it lists
    every written time even if the run is killed. A resumed run (``first_step
    > 0``) keeps the datasets up to ``keep_until`` [s] and writes its own
    files beside them (``fields/<subsolver>/s<first_step>_*.pvtu``): nothing
    of the earlier attempt is overwritten."""

    def __init__(self, outdir: Path, subsolvers: dict, interval: int, first_step: int = 0,
                 keep_until: float | None = None, comm=MPI.COMM_WORLD):
        self.interval = interval
        self.comm = comm
        self.files = {}
        if interval <= 0:
            return
        import dolfinx.io
        fields_dir = Path(outdir) / "fields"
        for name, sub in subsolvers.items():
            group = _VTKGroup(sub)
            units = FIELD_UNITS.get(name, {})
            unknown = [n for n in group.names if n not in units]
            if unknown:
                raise RuntimeError(f"{name}: output field(s) {unknown} have no unit in "
                                   "partitioned.outputs.FIELD_UNITS")
            index = fields_dir / f"{name}.pvd"
            segment = fields_dir / name / f"s{first_step}_.pvd"
            datasets = []
            if keep_until is not None and comm.rank == 0:  # times past it are recomputed
                datasets = [d for d in _read_pvd(index) if d[0] <= keep_until]
            if comm.rank == 0:  # the index lists only this run's times from the start
                segment.parent.mkdir(parents=True, exist_ok=True)
                _write_pvd(index, datasets)
            comm.barrier()
            vtk = dolfinx.io.VTKFile(sub.W.mesh.comm, str(segment), "w")
            self.files[name] = {"vtk": vtk, "group": group, "index": index, "segment": segment,
                                "datasets": datasets, "count": 0}

    def write(self, step: int, t: float):
        if self.interval <= 0 or step % self.interval:
            return
        for entry in self.files.values():
            entry["vtk"].write_function(entry["group"].current(), t)
            # the file VTKFile just wrote: <stem><6-digit counter>.pvtu
            seg = entry["segment"]
            pvtu = seg.with_name(f"{seg.stem}{entry['count']:06d}.pvtu")
            entry["count"] += 1
            if self.comm.rank == 0:
                if not pvtu.exists():  # VTKFile ignores failed writes (e.g. a full disk)
                    raise OSError(errno.EIO, f"VTKFile wrote no {pvtu} for t = {t} s", str(pvtu))
                entry["datasets"].append((t, pvtu.relative_to(entry["index"].parent).as_posix()))
                _write_pvd(entry["index"], entry["datasets"])

    def close(self):
        for entry in self.files.values():
            entry["vtk"].close()


def _read_pvd(path: Path) -> list:
    """(time, file) of every DataSet of a ``.pvd`` (empty if there is none)."""
    import xml.etree.ElementTree as ET
    if not Path(path).exists():
        return []
    root = ET.parse(path).getroot()
    return [(float(d.get("timestep")), d.get("file")) for d in root.iter("DataSet")]


def _write_pvd(path: Path, datasets: list):
    """A ParaView collection: one DataSet per time (all fields in one file)."""
    lines = ['<?xml version="1.0"?>', '<VTKFile type="Collection" version="1.0">', "  <Collection>"]
    lines += [f'    <DataSet timestep="{t!r}" part="0" file="{f}" />' for t, f in datasets]
    lines += ["  </Collection>", "</VTKFile>", ""]
    tmp = Path(path).with_suffix(".pvd.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, path)


def _panel(key: str):
    """(panel title, factor to its unit) of a recorded quantity, or None."""
    if key.endswith("_ml_per_s"):
        return "flow rate [mL/s]", 1.0
    if "flow_rate" in key:
        return "flow rate [mL/s]", 1e6
    if "pressure" in key or key.endswith(".icp"):
        return "pressure [Pa]", 1.0
    if "displacement" in key:
        return "displacement [mm]", 1e3
    if "volume_change" in key:
        return "volume change [mL]", 1e6
    if key == "iterations":
        return "coupling iterations", 1.0
    return None


def plot_quantities(csv_path: Path, png_path: Path, title: str = ""):
    """The recorded quantities against time, one panel per physical kind."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    q = read_quantities(csv_path) if Path(csv_path).exists() else {}
    if not q or len(q["time"]) < 2:
        return None
    panels = {}
    for k in q:
        where = _panel(k)
        if where is not None:
            panels.setdefault(where[0], []).append((k, where[1]))
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.4 * len(panels)), sharex=True, squeeze=False)
    for ax, (name, keys) in zip(axes[:, 0], panels.items()):
        for k, factor in keys[:10]:
            ax.plot(q["time"], q[k] * factor, label=k)
        ax.set_ylabel(name, fontsize=8)
        ax.legend(fontsize=6, loc="best", ncol=2)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path


def write_summary(outdir: Path, info: dict):
    """``summary.md`` (for people) and ``summary.json`` (for scripts)."""
    outdir = Path(outdir)
    (outdir / "summary.json").write_text(json.dumps(info, indent=2, default=float))
    lines = [f"# {info.get('scene', 'run')}", ""]
    for k, v in info.items():
        if isinstance(v, dict):
            lines.append(f"* **{k}**:")
            lines += [f"  * {kk}: {_fmt(vv)}" for kk, vv in v.items()]
        elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
            lines.append(f"* **{k}**:")
            lines += ["  * " + ", ".join(f"{kk}: {_fmt(vv)}" for kk, vv in e.items()) for e in v]
        else:
            lines.append(f"* **{k}**: {_fmt(v)}")
    (outdir / "summary.md").write_text("\n".join(lines) + "\n")


def _fmt(v):
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return str(v)
