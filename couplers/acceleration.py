"""Accelerations of the coupling fixed-point iteration ``x ← x̃(x)``.

All accelerations share :class:`Acceleration`, which owns the per-step life
cycle and the per-field scaling of the interface vector; quasi-Newton methods
share :class:`BaseQNAcceleration` (difference matrices V, W, their economic
QR factorisation, filtering, reuse of past steps), so a method such as
IQN-ILS is only the small rule that turns the factorisation into an update
(:class:`IQNILS`); IQN-IMVJ would be another such subclass (it would keep a
multi-vector Jacobian across steps instead of reusing columns).

Life cycle, driven by :class:`couplers.CouplingScheme` (one step = one time
window)::

    acc.bind(layout, reducer, convergence)      # once
    acc.begin_step()
    for each coupling iteration k:
        acc.observe(x_k, x̃_k, r_k)             # r_k = x̃_k - x_k
        if converged: break
        x_{k+1} = acc.update()
    acc.end_step(converged)

Vectors are this rank's owned entries of the packed interface vector
(:class:`couplers.layout.FieldLayout`), in the fields' own units; every dot
product is reduced over the communicator.
"""
from __future__ import annotations

import math

import numpy as np

from ._comm import Reducer
from .qr import DistributedQR

#: scale used for a field that is exactly zero and has a zero tolerance
_TINY = 1e-300

_SCALINGS = ("residual", "value", "frozen", "none")


class Acceleration:
    """Base class of all accelerations.

    ``scaling`` ("residual" | "value" | "none") sets the per-field scaling
    applied before any dot product: at the first iteration of every step each
    field ``f`` gets the scale ``s_f = max(||r_f^0||, floor_f)`` ("residual")
    or ``max(||x̃_f^0||, floor_f)`` ("value"), fixed for the whole step, and
    the method works with ``r_f / s_f``; ``floor_f = max(absolute_f,
    relative_f·||x̃_f^0||)`` is the field's convergence threshold at the
    start of the step (below it the field's residual does not matter), so a
    near-zero field (tiny Darcy velocities) is never blown up and Pascals are
    never mixed unscaled with metres per second.
    """

    type_name = "base"

    def __init__(self, scaling="none"):
        if scaling not in _SCALINGS:
            raise ValueError(f"scaling must be one of {_SCALINGS}, not {scaling!r}")
        self.scaling = scaling
        self.layout = None
        self.reducer = Reducer(None)
        self.convergence = None
        self._iteration = 0          # iteration within the current step
        self._steps_begun = 0        # steps begun so far (restart state)
        self._inv_scale = None       # per-entry 1/s_f of the current step
        self.scales = {}             # per-field scales of the current step
        self._floored = set()        # fields whose scale is still their floor
        self._rescaled = False
        self._x = self._xt = self._r = None

    # ----------------------------------------------------------- life cycle
    def bind(self, layout, reducer: Reducer, convergence=None):
        self.layout = layout
        self.reducer = reducer
        self.convergence = convergence

    @property
    def first_step(self) -> bool:
        """True during the very first step of the run."""
        return self._steps_begun <= 1

    def begin_step(self):
        self._steps_begun += 1
        self._iteration = 0
        self._x = self._xt = self._r = None

    def observe(self, x, xt, r):
        """Record the iterate ``x``, the participants' output ``x̃`` and ``r``."""
        self._rescaled = False
        if self._iteration == 0 and not (self.scaling == "frozen" and self.scales):
            self._set_scales(xt, r)
            self._rescaled = True
        elif self._floored:
            self._rescaled = self._raise_floored_scales(xt, r)
        self._x, self._xt, self._r = x, xt, r
        self._iteration += 1

    def update(self) -> np.ndarray:
        """The next iterate from the last observed one."""
        raise NotImplementedError

    def end_step(self, converged: bool):
        pass

    def info(self) -> dict:
        """Per-iteration figures for the log: columns filtered/dropped when the
        last observed iteration entered the model, and the columns used and
        ω (nan for a quasi-Newton update) in the update made from it (0 / nan
        if none was made)."""
        return {"omega": math.nan, "qn_used": 0, "qn_filtered": 0, "qn_dropped": 0}

    # -------------------------------------------------------------- scaling
    def _bases_and_floors(self, xt, r):
        nr, nxt = self.layout.field_norms_many([r, xt], self.reducer)
        base = nxt if self.scaling == "value" else nr
        floors = {}
        for f in self.layout.fields:
            floors[f] = _TINY
            if self.convergence is not None:
                floors[f] = max(_TINY, self.convergence.absolute_of(f),
                                self.convergence.relative_of(f) * nxt[f])
        return base, floors

    def _set_scales(self, xt, r):
        lay = self.layout
        self._floored = set()
        if self.scaling == "none":
            self.scales = {f: 1.0 for f in lay.fields}
        else:
            base, floors = self._bases_and_floors(xt, r)  # "frozen": residual, once
            self.scales = {f: max(base[f], floors[f]) for f in lay.fields}
            # a field fed only by others is still zero at the first iteration
            # of the very first step: its scale waits for its first real value
            self._floored = {f for f in lay.fields if base[f] <= floors[f]}
        self._inv_scale = 1.0 / lay.expand(self.scales)

    def _raise_floored_scales(self, xt, r) -> bool:
        """Give fields still at their floor the scale of their first residual
        above it; True if any scale changed (the model must be rebuilt)."""
        base, floors = self._bases_and_floors(xt, r)
        raised = {f for f in self._floored if base[f] > floors[f]}
        for f in raised:
            self.scales[f] = base[f]
        self._floored -= raised
        if raised:
            self._inv_scale = 1.0 / self.layout.expand(self.scales)
        return bool(raised)

    def scaled(self, v):
        return v * self._inv_scale

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything needed to continue bit-identically (call between steps)."""
        return {"type": self.type_name, "steps_begun": self._steps_begun,
                "scales": dict(self.scales), "floored": sorted(self._floored)}

    def load_state_dict(self, d: dict):
        if d.get("type") != self.type_name:
            raise ValueError(f"state of a {d.get('type')!r} acceleration "
                             f"loaded into {self.type_name!r}")
        self._steps_begun = int(d["steps_begun"])
        self.scales = dict(d.get("scales", {}))
        self._floored = set(d.get("floored", ()))
        if self.scales and self.layout is not None:
            self._inv_scale = 1.0 / self.layout.expand(self.scales)


class ConstantRelaxation(Acceleration):
    """``x ← x + ω r`` with a fixed ω (ω = 1: plain fixed-point iteration)."""

    type_name = "constant"

    def __init__(self, omega=1.0):
        super().__init__(scaling="none")
        self.omega = float(omega)

    def update(self):
        return self._x + self.omega * self._r

    def info(self):
        return dict(super().info(), omega=self.omega)


class Aitken(Acceleration):
    """Aitken's dynamic relaxation ``x ← x + ω_k r_k`` with
    ``ω_k = -ω_{k-1} (r_{k-1} · (r_k - r_{k-1})) / ||r_k - r_{k-1}||²``
    (dot products of the scaled residuals), kept in ``(0, max_omega]``.

    A negative secant factor is replaced by its magnitude: a negative ω
    amplifies every mode whose eigenvalue is below 1, and Jacobi (parallel)
    schemes, whose interface spectra are symmetric about 0 for two
    participants, produce such factors all the time and then stagnate (seen
    on the Stokes-Biot box: no convergence in 2000 iterations signed,
    ~175 iterations with the magnitude).

    The first ω of the very first step is ``initial_omega``; the first ω of
    every later step is the last ω of the previous step, capped at
    ``max_omega``.
    """

    type_name = "aitken"

    def __init__(self, initial_omega=0.5, max_omega=1.0, scaling="residual"):
        super().__init__(scaling=scaling)
        if not (0 < abs(initial_omega) and max_omega > 0):
            raise ValueError("Aitken needs initial_omega != 0 and max_omega > 0")
        self.initial_omega = float(initial_omega)
        self.max_omega = float(max_omega)
        self.omega = self._cap(self.initial_omega)
        self._prev_r = None

    def _cap(self, w):
        return min(abs(w), self.max_omega)

    def begin_step(self):
        super().begin_step()
        self._prev_r = None
        self.omega = self._cap(self.omega)

    def observe(self, x, xt, r):
        super().observe(x, xt, r)
        if self._prev_r is not None:  # both scaled now: scales may have been raised
            rs, prev = self.scaled(r), self.scaled(self._prev_r)
            dr = rs - prev
            num, den = self.reducer.sum(np.array([np.dot(prev, dr), np.dot(dr, dr)]))
            if den > 0 and np.isfinite(num) and np.isfinite(den):
                w = -self.omega * num / den
                if w != 0.0 and np.isfinite(w):
                    self.omega = self._cap(w)
        self._prev_r = r.copy()

    def update(self):
        return self._x + self.omega * self._r

    def info(self):
        return dict(super().info(), omega=self.omega)

    def state_dict(self):
        return dict(super().state_dict(), omega=self.omega)

    def load_state_dict(self, d):
        super().load_state_dict(d)
        self.omega = float(d["omega"])


class BaseQNAcceleration(Acceleration):
    """Common machinery of the interface quasi-Newton methods.

    Columns ``V_i = r_k - r_{k-1}`` (differences of residuals) and ``W_i =
    x̃_k - x̃_{k-1}`` (differences of the participants' outputs) are
    collected from the current step and the last ``reuse`` steps (stored in
    physical units).  The least squares works on the scaled ``V`` (see
    :class:`Acceleration`), whose economic QR is rebuilt from the stored
    columns at the first iteration of each step (newest column first, so a
    filter prefers recent information) and updated by insertion/deletion
    during the step.

    Filters: ``"QR2"`` drops a new column whose part orthogonal to the kept
    ones is below ``filter_threshold`` × its norm; ``"QR1"`` drops columns
    with ``|R_ii| < filter_threshold·||R||_F``; ``"none"`` only drops columns
    that are numerically dependent (ratio < 1e-13).  Beyond ``max_columns``
    the oldest columns are dropped.

    With no column available (the first iteration of the very first step,
    and of every step when ``reuse=0``), constant relaxation with
    ``initial_omega`` is used.

    Subclasses implement :meth:`qn_update`.
    """

    type_name = "qn-base"

    def __init__(self, initial_omega=0.5, reuse=0, max_columns=50, filter="QR2",
                 filter_threshold=1e-2, scaling="residual"):
        super().__init__(scaling=scaling)
        if filter not in ("QR1", "QR2", "none"):
            raise ValueError(f"filter must be 'QR1', 'QR2' or 'none', not {filter!r}")
        if reuse < 0 or max_columns < 1:
            raise ValueError("need reuse >= 0 and max_columns >= 1")
        self.initial_omega = float(initial_omega)
        self.reuse = int(reuse)
        self.max_columns = int(max_columns)
        self.filter = filter
        self.filter_threshold = float(filter_threshold)
        # column store, in the order of the QR columns: dicts with
        # v, w (local arrays, physical units), step (index of the step), serial
        self._cols = []
        self._serial = 0            # creation counter (age of a column)
        self._qr = None
        self._prev_r = self._prev_xt = None
        self.total_filtered = 0
        self.total_dropped = 0
        self._it_filtered = 0
        self._it_dropped = 0
        self._last_used = 0
        self._last_omega = math.nan

    def bind(self, layout, reducer, convergence=None):
        super().bind(layout, reducer, convergence)
        self._qr = DistributedQR(layout.size, reducer)

    # ----------------------------------------------------------- columns
    def _insert(self, col) -> bool:
        thr = self.filter_threshold if self.filter == "QR2" else 0.0
        if not self._qr.append(self.scaled(col["v"]), thr):
            self._it_filtered += 1
            return False
        self._cols.append(col)
        if self.filter == "QR1":
            while True:
                k = self._qr.qr1_candidate(self.filter_threshold)
                if k is None:
                    break
                self._qr.delete(k)
                del self._cols[k]
                self._it_filtered += 1
        return True

    def _drop_oldest(self):
        while len(self._cols) > self.max_columns:
            k = min(range(len(self._cols)), key=lambda i: self._cols[i]["serial"])
            self._qr.delete(k)
            del self._cols[k]
            self._it_dropped += 1

    def _rebuild(self):
        stored = sorted(self._cols, key=lambda c: -c["serial"])  # newest first
        self._cols = []
        self._qr.reset(self.layout.size)
        for col in stored:
            if len(self._cols) >= self.max_columns:
                self._it_dropped += 1
                continue
            self._insert(col)

    @property
    def columns(self) -> int:
        """Number of columns currently in the model."""
        return len(self._cols)

    # -------------------------------------------------------- life cycle
    def begin_step(self):
        super().begin_step()
        step = self._steps_begun - 1
        if self.scaling == "frozen":
            # the scaled model stays valid: drop expired columns from the QR
            # instead of rebuilding it (the cost that grows with the columns)
            for k in reversed(range(len(self._cols))):
                if self._cols[k]["step"] < step - self.reuse:
                    self._qr.delete(k)
                    del self._cols[k]
        else:
            self._cols = [c for c in self._cols if c["step"] >= step - self.reuse]
        self._prev_r = self._prev_xt = None

    def observe(self, x, xt, r):
        first = self._iteration == 0
        super().observe(x, xt, r)
        self._it_filtered = 0
        self._it_dropped = 0
        if self._rescaled:
            self._rebuild()     # new scaling of this step (or of a late field)
        if not first:
            col = {"v": r - self._prev_r, "w": xt - self._prev_xt,
                   "step": self._steps_begun - 1, "serial": self._serial}
            self._serial += 1
            if self._insert(col):
                self._drop_oldest()
        self.total_filtered += self._it_filtered
        self.total_dropped += self._it_dropped
        self._prev_r, self._prev_xt = r.copy(), xt.copy()
        self._last_used = 0
        self._last_omega = math.nan

    def update(self):
        self._last_used = len(self._cols)
        if not self._cols:
            self._last_omega = self.initial_omega
            return self._x + self.initial_omega * self._r
        self._last_omega = math.nan
        return self.qn_update(self._x, self._xt, self._r)

    def qn_update(self, x, xt, r) -> np.ndarray:
        """The quasi-Newton iterate from the current model (``self._qr`` of the
        scaled V, ``self.W()``); implemented by the concrete method."""
        raise NotImplementedError

    def W(self) -> np.ndarray:
        """Local rows of W, columns in QR order (physical units)."""
        return np.column_stack([c["w"] for c in self._cols])

    def info(self):
        return {"omega": self._last_omega, "qn_used": self._last_used,
                "qn_filtered": self._it_filtered, "qn_dropped": self._it_dropped}

    # ------------------------------------------------------------ state
    def state_dict(self):
        d = super().state_dict()
        d.update(cols=[{"v": c["v"].copy(), "w": c["w"].copy(), "step": c["step"],
                        "serial": c["serial"]} for c in self._cols],
                 serial=self._serial, total_filtered=self.total_filtered,
                 total_dropped=self.total_dropped)
        if self.scaling == "frozen":  # the factors themselves: rebuilding rounds differently
            d.update(Q=self._qr.Q.copy(), R=self._qr.R.copy())
        return d

    def load_state_dict(self, d):
        super().load_state_dict(d)
        self._cols = [{"v": np.array(c["v"], dtype=np.float64),
                       "w": np.array(c["w"], dtype=np.float64),
                       "step": int(c["step"]), "serial": int(c["serial"])} for c in d["cols"]]
        if self.layout is not None:
            for c in self._cols:
                if c["v"].size != self.layout.size:
                    raise ValueError("stored QN columns do not match the interface size")
        self._serial = int(d["serial"])
        self.total_filtered = int(d["total_filtered"])
        self.total_dropped = int(d["total_dropped"])
        if "Q" in d:   # frozen scaling: the model continues as it was
            self._qr.Q, self._qr.R = np.array(d["Q"]), np.array(d["R"])
        # otherwise Q, R are rebuilt at the next step's first iteration (new scales)


class IQNILS(BaseQNAcceleration):
    """Interface quasi-Newton with an inverse Jacobian from least squares
    (IQN-ILS, Degroote et al. 2009).

    ``c = argmin ||D⁻¹(V c + r_k)||`` via the QR of the scaled ``V``, then
    ``x_{k+1} = x̃_k + W c``.

    Parameters: ``initial_omega`` (relaxation when no column exists),
    ``reuse`` (q, number of past steps whose columns are kept),
    ``max_columns``, ``filter`` ("QR2" | "QR1" | "none"), ``filter_threshold``
    (relative), ``scaling`` ("residual" | "value" | "none").
    """

    type_name = "iqn-ils"

    def qn_update(self, x, xt, r):
        b = self._qr.project(self.scaled(r))
        c = self._qr.solve(-b)
        return xt + self.W() @ c


# ------------------------------------------------------------------ factory
_KEYS = {"type", "omega", "max_omega", "reuse", "max_columns", "filter",
         "filter_threshold", "scaling", "jacobian", "block_size", "gmres_rtol",
         "gmres_max_iterations", "max_recycled"}
ALLOWED_KEYS = {
    "constant": {"type", "omega"},
    "aitken": {"type", "omega", "max_omega", "scaling"},
    "iqn-ils": {"type", "omega", "reuse", "max_columns", "filter", "filter_threshold",
                "scaling"},
    # interface-newton always scales "frozen" (a recycled Krylov basis must stay orthonormal)
    "interface-newton": {"type", "jacobian", "block_size", "gmres_rtol", "gmres_max_iterations",
                         "max_recycled"},
}


def make_acceleration(cfg: dict) -> Acceleration:
    """Build an acceleration from a config section.

    Keys: ``type`` ("constant" | "aitken" | "iqn-ils"), ``omega`` (constant
    ω, or initial ω of Aitken/IQN-ILS), ``max_omega`` (Aitken), ``reuse``,
    ``max_columns``, ``filter``, ``filter_threshold``, ``scaling``.  Unknown
    keys, or keys that do not apply to the type, raise ``ValueError``.
    """
    cfg = dict(cfg)
    unknown = sorted(set(cfg) - _KEYS)
    if unknown:
        raise ValueError(f"unknown acceleration key(s) {unknown}; allowed: {sorted(_KEYS)}")
    kind = str(cfg.get("type", "")).lower()
    if kind not in ALLOWED_KEYS:
        raise ValueError(f"acceleration type must be one of {sorted(ALLOWED_KEYS)}, "
                         f"not {cfg.get('type')!r}")
    bad = sorted(set(cfg) - ALLOWED_KEYS[kind])
    if bad:
        raise ValueError(f"key(s) {bad} do not apply to acceleration type {kind!r}")
    if kind == "interface-newton":
        from .newton import InterfaceNewton
        return InterfaceNewton(**{k: v for k, v in cfg.items() if k != "type"})
    if kind == "constant":
        return ConstantRelaxation(omega=cfg.get("omega", 1.0))
    if kind == "aitken":
        kw = {"initial_omega": cfg.get("omega", 0.5), "max_omega": cfg.get("max_omega", 1.0)}
        if "scaling" in cfg:
            kw["scaling"] = cfg["scaling"]
        return Aitken(**kw)
    kw = {"initial_omega": cfg.get("omega", 0.5)}
    for k in ("reuse", "max_columns", "filter", "filter_threshold", "scaling"):
        if k in cfg:
            kw[k] = cfg[k]
    return IQNILS(**kw)
