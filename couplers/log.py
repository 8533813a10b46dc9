"""Machine-readable, incremental logs of the coupling iterations."""
from __future__ import annotations

import csv
import math
import os
from pathlib import Path


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    return str(v)


class IterationLog:
    """Two CSV files, written (and flushed) row by row as the run goes.

    * ``path`` — one row per coupling iteration: ``step, time, iteration``,
      then for every coupled field ``f`` the absolute residual norm
      ``res_abs:f`` (field units) and the relative one ``res_rel:f`` (=
      ``||r_f|| / ||x̃_f||``), the quasi-Newton columns ``qn_used``,
      ``qn_filtered``, ``qn_dropped`` (in the update made after this
      iteration), ``omega`` (relaxation factor used, empty/nan when a QN
      update was made), and ``wall:<participant>`` (seconds in that
      participant's ``solve``, on rank 0).
    * ``<stem>_steps.csv`` beside it — one row per step: ``step, time,
      iterations, converged`` (1/0), ``status`` (converged | max_iterations |
      diverged | not_converged), the last residual norms ``res_abs:f``, and
      ``wall:<participant>`` totals over the step.

    Existing files are appended to (after checking that the columns match),
    so a restarted run continues its logs; ``truncate_after_step=n`` first
    removes rows of steps > n (those a killed run wrote past its last
    checkpoint).  Only rank 0 of the scheme's communicator writes.
    """

    def __init__(self, path, truncate_after_step=None):
        self.path = Path(path)
        self.steps_path = self.path.with_name(self.path.stem + "_steps.csv")
        self.truncate_after_step = truncate_after_step
        self._files = {}
        self._writers = {}
        self.iteration_columns = None
        self.step_columns = None
        self.active = True

    def open(self, fields, participants, rank=0):
        """Called by the scheme: fix the columns and open both files."""
        self.active = rank == 0
        self.iteration_columns = (["step", "time", "iteration"]
                                  + [c for f in fields for c in (f"res_abs:{f}", f"res_rel:{f}")]
                                  + ["qn_used", "qn_filtered", "qn_dropped", "omega"]
                                  + [f"wall:{p}" for p in participants])
        self.step_columns = (["step", "time", "iterations", "converged", "status"]
                             + [f"res_abs:{f}" for f in fields]
                             + [f"wall:{p}" for p in participants])
        if not self.active:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for key, path, cols in (("it", self.path, self.iteration_columns),
                                ("step", self.steps_path, self.step_columns)):
            if key in self._files:
                continue
            self._files[key] = self._open_one(path, cols)
            self._writers[key] = csv.writer(self._files[key], lineterminator="\n")
        return self

    def _open_one(self, path, cols):
        if path.exists() and path.stat().st_size > 0:
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            if rows[0] != cols:
                raise ValueError(f"{path}: existing log has columns {rows[0]}, "
                                 f"this run writes {cols}")
            if self.truncate_after_step is not None:
                keep = [rows[0]] + [r for r in rows[1:]
                                    if r and int(r[0]) <= self.truncate_after_step]
                tmp = path.with_name(path.name + ".tmp")
                with open(tmp, "w", newline="") as fh:
                    csv.writer(fh, lineterminator="\n").writerows(keep)
                os.replace(tmp, path)
            return open(path, "a", newline="")
        fh = open(path, "w", newline="")
        csv.writer(fh, lineterminator="\n").writerow(cols)
        fh.flush()
        return fh

    def _write(self, key, cols, row):
        if not self.active:
            return
        self._writers[key].writerow([_fmt(row.get(c)) for c in cols])
        self._files[key].flush()

    def write_iteration(self, row: dict):
        self._write("it", self.iteration_columns, row)

    def write_step(self, row: dict):
        self._write("step", self.step_columns, row)

    def close(self):
        for fh in self._files.values():
            fh.close()
        self._files.clear()
        self._writers.clear()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
