"""Run outputs, written as the run goes so that an interrupted or failed run
keeps every completed step: quantities of interest (CSV, one row per step,
flushed), fields (VTK, P2 kept exactly — XDMF would silently drop P2 edge
values), and at the end (or on failure) PNG figures and a short summary."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
from mpi4py import MPI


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
    quantities of interest, one flushed row per step (rank 0 writes)."""

    def __init__(self, outdir: Path, comm=MPI.COMM_WORLD, append: bool = False):
        self.path = Path(outdir) / "quantities.csv"
        self.comm = comm
        self._writer = None
        self._file = None
        self._columns = None
        self._append = append and self.path.exists()

    def record(self, row: dict):
        if self.comm.rank != 0:
            return
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._columns = list(row)
            self._file = open(self.path, "a" if self._append else "w", newline="")
            self._writer = csv.DictWriter(self._file, fieldnames=self._columns, extrasaction="ignore")
            if not self._append:
                self._writer.writeheader()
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


class FieldWriter:
    """VTK output of each subsolver's fields every ``interval`` steps."""

    def __init__(self, outdir: Path, subsolvers: dict, interval: int):
        self.interval = interval
        self.files = {}
        if interval <= 0:
            return
        import dolfinx.io
        for name, sub in subsolvers.items():
            path = Path(outdir) / "fields" / f"{name}.pvd"
            path.parent.mkdir(parents=True, exist_ok=True)
            self.files[name] = (dolfinx.io.VTKFile(sub.W.mesh.comm, str(path), "w"), sub)

    def write(self, step: int, t: float):
        if self.interval <= 0 or step % self.interval:
            return
        for f, sub in self.files.values():
            for func in sub.fields():
                f.write_function(func, t)

    def close(self):
        for f, _ in self.files.values():
            f.close()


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
        else:
            lines.append(f"* **{k}**: {_fmt(v)}")
    (outdir / "summary.md").write_text("\n".join(lines) + "\n")


def _fmt(v):
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return str(v)
