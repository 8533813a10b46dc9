"""gmsh (OCC) generators of the idealised geometries.

Every generator works the same way:

1. build the geometry with the OCC kernel -- for the axisymmetric generators a
   meridian profile in the half-plane ``x = r >= 0, y = z`` that is, for
   ``mode="3d"``, revolved about the axis and turned so that the
   cranio-caudal axis becomes ``x[2]``;
2. ``fragment`` all pieces into one conforming model;
3. mesh it with an analytic mesh-size function;
4. classify every mesh *entity* afterwards from its own elements (majority
   vote of the element centroids against the analytic shapes for cells; the
   neighbouring cell classes and node coordinates for facets) and put it in
   the physical group whose tag/name is taken from :mod:`foundation.tags`.

Classifying after meshing makes the result independent of the entity
numbering OCC happens to produce.  All lengths are SI metres.
"""
from __future__ import annotations

import math

import numpy as np

from foundation import generator_tables, tags

# Bump when a generator changes its output: part of the cache key.
GENERATOR_VERSION = "5"

LEVELS = tuple(lv for lv in tags.SPINAL_LEVELS)  # cross-sections (L2 = injection)

# the generators' modes, dimensions and options: foundation/generator_tables.py
DEFAULTS = {g: generator_tables.dimensions(g) for g in generator_tables.GENERATORS}
OPTIONS = {g: {name: entry[0] for name, entry in table["options"].items()}
           for g, table in generator_tables.TABLE.items()}
OPTION_DEFAULTS = {g: generator_tables.options(g) for g in generator_tables.GENERATORS}
MODES = {g: table["modes"] for g, table in generator_tables.TABLE.items()}


def default_dimensions(generator: str) -> dict:
    """All overridable dimensions of ``generator`` (SI)."""
    if generator not in DEFAULTS:
        raise ValueError(f"unknown generator {generator!r}; valid: {sorted(DEFAULTS)}")
    return dict(DEFAULTS[generator])


def resolve(generator, mode, dimensions, options):
    """Validated (dims, opts) with defaults filled in."""
    if generator not in DEFAULTS:
        raise ValueError(f"unknown generator {generator!r}; valid: {sorted(DEFAULTS)}")
    if mode not in MODES[generator]:
        raise ValueError(f"generator {generator!r} has no mode {mode!r}; valid: {MODES[generator]}")
    dims = default_dimensions(generator)
    for k, v in (dimensions or {}).items():
        if k not in dims:
            raise ValueError(f"unknown dimension {k!r} for {generator!r}; valid: {sorted(dims)}")
        dims[k] = float(v)
    opts = dict(OPTION_DEFAULTS[generator])
    for k, v in (options or {}).items():
        if k not in OPTIONS[generator]:
            raise ValueError(f"unknown option {k!r} for {generator!r}; valid: {sorted(OPTIONS[generator])}")
        if v not in OPTIONS[generator][k]:
            raise ValueError(f"option {k!r} = {v!r} invalid; valid: {OPTIONS[generator][k]}")
        opts[k] = v
    return dims, opts


# ======================================================================= cns
class CNSProfile:
    """Analytic description of the meridian profile of the closed CNS.

    Coordinates (r, z), brain centre at the origin, z up.  The ventricles are
    joined to the SAS by a narrow channel running *along the axis* up to the
    vertex: revolved, it is a thin bore and the parenchyma stays one connected
    (ring-shaped) body.  A channel leaving the ventricle sideways would, once
    revolved, be a disc-shaped slit cutting the brain into two pieces.
    """

    def __init__(self, d, opts=None):
        self.d = d
        self.cisterns = (opts or OPTION_DEFAULTS["cns"])["cisterns"] == "basal"
        a, c, t = d["brain_r"], d["brain_z"], d["sas_thickness"]
        self.a, self.c, self.A, self.C = a, c, a + t, c + t
        self.z_fm = -(c + d["fm_below_brain"])
        self.z_tr = self.z_fm - d["transition_length"]
        self.z_end = self.z_fm - d["dura_length"]
        self.z_cord_end = self.z_fm - d["cord_length"]
        self.z_stem_top = -c + 0.01 * c / 0.062
        self.z_cis = self.z_fm + d["cistern_height"]
        th = -math.acos(d["funnel_r"] / self.A)
        self.P_j = (d["funnel_r"], self.C * math.sin(th))
        self.theta_j = th
        ta = math.radians(d["absorption_angle"])
        self.abs_line = ((a * math.cos(ta), c * math.sin(ta)),
                         (self.A * math.cos(ta), self.C * math.sin(ta)))
        zi = self.z_fm - d["injection_depth"]
        self.z_inj = (zi - 0.5 * d["injection_height"], zi + 0.5 * d["injection_height"])
        self.level_z = {lv: self.z_fm - tags.LEVEL_DEPTH[lv] for lv in LEVELS}
        self.cord_pts = [(0.0, self.z_fm), (d["stem_radius_fm"], self.z_fm),
                         (d["cord_radius_cervical"], self.z_tr),
                         (d["cord_radius_cervical"], self.z_fm - d["cord_taper_start"]),
                         (d["cord_radius_thoracic"], self.z_fm - d["cord_taper_end"]),
                         (d["cord_radius_thoracic"], self.z_cord_end),
                         (0.0, self.z_cord_end)]
        self.stem_pts = [(0.0, self.z_stem_top), (d["stem_radius_top"], self.z_stem_top),
                         (d["stem_radius_fm"], self.z_fm), (0.0, self.z_fm)]
        self.check()

    # -- radii as functions of z (vectorised)
    def cord_radius(self, z):
        pts = self.cord_pts[1:-1]
        zs = np.array([p[1] for p in pts])[::-1]
        rs = np.array([p[0] for p in pts])[::-1]
        r = np.interp(z, zs, rs)
        return np.where((z <= self.z_fm) & (z >= self.z_cord_end), r, 0.0)

    def stem_radius(self, z):
        r0, r1 = self.d["stem_radius_top"], self.d["stem_radius_fm"]
        s = (z - self.z_stem_top) / (self.z_fm - self.z_stem_top)
        return np.where((z >= self.z_fm) & (z <= self.z_stem_top), r0 + s * (r1 - r0), 0.0)

    def funnel_radius(self, z) -> float:
        """r of the skull/funnel line (P_j -> foramen magnum) at height z."""
        (r0, z0), r1 = self.P_j, self.d["fm_radius"]
        return float(r0 + (z - z0) / (self.z_fm - z0) * (r1 - r0))

    def dura_radius(self, z):
        d = self.d
        return np.interp(z, [self.z_end, self.z_tr, self.z_fm], [d["dura_radius"], d["dura_radius"], d["fm_radius"]])

    def check(self):
        d = self.d
        problems = []
        if not d["ventricle_center_z"] + d["ventricle_z"] < self.c:
            problems.append("ventricles reach the brain surface")
        if not d["channel_radius"] < d["ventricle_r"]:
            problems.append("channel wider than the ventricles")
        if not d["cord_radius_cervical"] < d["dura_radius"] or not d["cord_radius_thoracic"] < d["dura_radius"]:
            problems.append("cord wider than the dura")
        if not d["stem_radius_fm"] < d["fm_radius"]:
            problems.append("stem wider than the foramen magnum")
        if not d["cord_length"] < d["dura_length"]:
            problems.append("cord longer than the dural sac")
        if not d["funnel_r"] < self.A or not d["fm_radius"] < d["funnel_r"]:
            problems.append("need fm_radius < funnel_r < brain_r + sas_thickness")
        # funnel line must clear the brain
        s = np.linspace(0, 1, 200)
        r = self.P_j[0] + s * (d["fm_radius"] - self.P_j[0])
        z = self.P_j[1] + s * (self.z_fm - self.P_j[1])
        if np.any((r / self.a) ** 2 + (z / self.c) ** 2 <= 1.0):
            problems.append("funnel line cuts the brain (increase funnel_r or fm_below_brain)")
        if self.cisterns and not (0 < d["cistern_height"] and self.z_cis < -self.c
                                  and self.z_cis < self.P_j[1]):
            problems.append("cistern_height must be > 0 and put the cisterns' top below the "
                            f"brain and the skull/funnel junction (< {-self.c - self.z_fm:g} m "
                            "above the foramen magnum)")
        zi = self.z_fm - d["injection_depth"]
        if not self.z_end < zi - d["injection_height"] / 2 or zi + d["injection_height"] / 2 > self.z_tr:
            problems.append("injection band outside the spinal canal")
        if problems:
            raise ValueError("invalid cns dimensions: " + "; ".join(problems))

    # -- classification
    def classify_cells(self, r, z):
        d = self.d
        out = np.empty(r.shape, dtype=object)
        in_vent = (r / d["ventricle_r"]) ** 2 + ((z - d["ventricle_center_z"]) / d["ventricle_z"]) ** 2 < 1
        in_brain = (r / self.a) ** 2 + (z / self.c) ** 2 < 1
        in_chan = in_brain & (r < d["channel_radius"]) & (z > d["ventricle_center_z"])
        in_stem = ~in_brain & (r < self.stem_radius(z))
        in_cord = r < self.cord_radius(z)
        (p0, p1) = self.abs_line
        side = (p1[0] - p0[0]) * (z - p0[1]) - (p1[1] - p0[1]) * (r - p0[0])
        out[:] = "spinal_sas"
        cran = z > self.z_fm
        out[cran] = "cranial_sas"
        out[cran & (side > 0)] = "absorption"   # left of the outward ray = above
        if self.cisterns:
            out[cran & (z < self.z_cis)] = "cisterns"
        out[(z > self.z_inj[0]) & (z < self.z_inj[1])] = "injection"
        out[in_cord] = "spinal_cord"
        out[in_stem] = "brain_stem"
        out[in_brain] = "parenchyma"
        out[in_vent | in_chan] = "ventricles"
        return out

    def classify_facet(self, cells, r, z, tol):
        fluid = [c for c in cells if c in tags.REGIONS["fluid"]]
        porous = [c for c in cells if c in tags.REGIONS["porous"]]
        on_axis = np.max(np.abs(r)) < tol
        flat = np.ptp(z) < tol
        if len(cells) == 1:
            if on_axis:
                return "axis_fluid" if fluid else "axis_porous"
            if not fluid:
                return None
            if flat and abs(z.mean() - self.z_end) < tol:
                return "dura_end"
            return "rigid_wall" if z.mean() > self.z_fm + tol else "dura"
        if fluid and porous:
            p = porous[0]
            if p == "parenchyma":
                return "sigma_ventricles" if fluid[0] == "ventricles" else "sigma_cranial"
            if p == "brain_stem":
                return "sigma_brain_stem"
            if flat and abs(z.mean() - self.z_cord_end) < tol:
                return "sigma_truncation"
            return "sigma_spinal"
        if len(fluid) == 2 and flat:
            zm = z.mean()
            if abs(zm - self.z_fm) < tol:
                return "foramen_magnum"
            for lv, zl in self.level_z.items():
                if abs(zm - zl) < tol:
                    return f"level_{lv}"
        return None

    def size(self, r, z):
        d = self.d
        hs, hc, hmax = d["h_sas"], d["h_channel"], d["h_max"]
        rho_b = math.sqrt((r / self.a) ** 2 + (z / self.c) ** 2)
        db = abs(rho_b - 1.0) * self.c
        rho_v = math.sqrt((r / d["ventricle_r"]) ** 2 + ((z - d["ventricle_center_z"]) / d["ventricle_z"]) ** 2)
        dv = abs(rho_v - 1.0) * d["ventricle_z"]
        h = min(hmax, hs + 0.3 * db, hs + 0.3 * dv)
        if z > d["ventricle_center_z"] and z < self.C + hs:
            h = min(h, hc + 0.5 * max(r - d["channel_radius"], 0.0))
        if z < self.z_fm + 0.01:
            h = min(h, hs)
        return h

    # -- gmsh construction of the profile in the xy plane
    def build(self, occ):
        d = self.d
        big = 10.0
        half = occ.addRectangle(0, -big, 0, big, 2 * big)

        def half_disk(zc, rx, rz):
            t = occ.addDisk(0, zc, 0, rx, rz) if rx >= rz else _rotated_disk(occ, zc, rx, rz)
            h = occ.addRectangle(0, -big, 0, big, 2 * big)
            out, _ = occ.intersect([(2, t)], [(2, h)])
            return out[0][1]

        # outer boundary: skull arc + funnel + dura + caudal cap + axis
        arc = occ.addEllipse(0, 0, 0, self.A, self.C, angle1=self.theta_j, angle2=math.pi / 2)
        occ.synchronize()
        import gmsh
        b = gmsh.model.getBoundary([(1, arc)], combined=False, oriented=False)
        pts = [t for _, t in b]
        # identify start (P_j) and end (top)
        def coord(p):
            return gmsh.model.getValue(0, p, [])
        p_top = max(pts, key=lambda p: coord(p)[1])
        p_j = min(pts, key=lambda p: coord(p)[1])
        q = [occ.addPoint(0, self.z_end, 0), occ.addPoint(d["dura_radius"], self.z_end, 0),
             occ.addPoint(d["dura_radius"], self.z_tr, 0), occ.addPoint(d["fm_radius"], self.z_fm, 0)]
        seq = [p_top] + q + [p_j]
        lines = [occ.addLine(seq[i], seq[i + 1]) for i in range(len(seq) - 1)]
        loop = occ.addCurveLoop(lines + [arc])
        domain = occ.addPlaneSurface([loop])
        occ.remove([(2, half)], recursive=True)

        brain = half_disk(0.0, self.a, self.c)
        vent = half_disk(d["ventricle_center_z"], d["ventricle_r"], d["ventricle_z"])
        rect = occ.addRectangle(0, d["ventricle_center_z"], 0, d["channel_radius"],
                                self.c + 0.5 * d["sas_thickness"] - d["ventricle_center_z"])
        brain2 = occ.addDisk(0, 0, 0, self.a, self.c)
        chan, _ = occ.intersect([(2, rect)], [(2, brain2)])
        stem_poly = _polygon(occ, self.stem_pts)
        brain3 = occ.addDisk(0, 0, 0, self.a, self.c)
        stem, _ = occ.cut([(2, stem_poly)], [(2, brain3)])
        cord = _polygon(occ, self.cord_pts)

        lines = [_line(occ, (d["stem_radius_fm"], self.z_fm), (d["fm_radius"], self.z_fm))]
        lines.append(_line(occ, *self.abs_line))
        if self.cisterns:   # the cisterns' top: stem surface -> funnel wall
            lines.append(_line(occ, (float(self.stem_radius(np.array(self.z_cis))), self.z_cis),
                               (self.funnel_radius(self.z_cis), self.z_cis)))
        zs = list(self.level_z.values()) + list(self.z_inj)
        for zl in zs:
            r0 = float(self.cord_radius(np.array(zl)))
            lines.append(_line(occ, (r0, zl), (float(self.dura_radius(np.array(zl))), zl)))
        tools = [(2, brain), (2, vent)] + chan + stem + [(2, cord)] + [(1, l) for l in lines]
        occ.fragment([(2, domain)], tools)
        occ.synchronize()


def _rotated_disk(occ, zc, rx, rz):
    t = occ.addDisk(0, zc, 0, rz, rx)
    occ.rotate([(2, t)], 0, zc, 0, 0, 0, 1, math.pi / 2)
    return t


def _polygon(occ, pts):
    p = [occ.addPoint(x, y, 0) for x, y in pts]
    ls = [occ.addLine(p[i], p[(i + 1) % len(p)]) for i in range(len(p))]
    return occ.addPlaneSurface([occ.addCurveLoop(ls)])


def _line(occ, a, b):
    return occ.addLine(occ.addPoint(a[0], a[1], 0), occ.addPoint(b[0], b[1], 0))


# ============================================================ spinal canal
class CanalProfile:
    """A straight spinal segment z in [0, L]: cord r < r_c for z > cord_gap
    (cut at the top: cord_cranial_end; truncated above the caudal cap, so
    that Sigma^t faces CSF as in the seed), SAS, dura."""

    def __init__(self, d, opts):
        self.d, self.ends = d, opts["ends"]
        if not 0 < d["cord_radius"] < d["dura_radius"]:
            raise ValueError("need 0 < cord_radius < dura_radius")
        if not 0 < d["cord_gap"] < d["length"]:
            raise ValueError("need 0 < cord_gap < length")

    def build(self, occ):
        d = self.d
        occ.fragment([(2, occ.addRectangle(0, d["cord_gap"], 0, d["cord_radius"],
                                           d["length"] - d["cord_gap"]))],
                     [(2, occ.addRectangle(0, 0, 0, d["dura_radius"], d["length"]))])
        occ.synchronize()

    def classify_cells(self, r, z):
        out = np.empty(r.shape, dtype=object)
        out[:] = "spinal_sas"
        out[(r < self.d["cord_radius"]) & (z > self.d["cord_gap"])] = "spinal_cord"
        return out

    def classify_facet(self, cells, r, z, tol):
        L = self.d["length"]
        flat = np.ptp(z) < tol
        if len(cells) == 2:
            if len(set(cells)) != 2:
                return None
            return "sigma_truncation" if flat and abs(z.mean() - self.d["cord_gap"]) < tol \
                else "sigma_spinal"
        if np.max(np.abs(r)) < tol:
            return "axis_fluid" if cells[0] == "spinal_sas" else "axis_porous"
        top = flat and abs(z.mean() - L) < tol
        bot = flat and abs(z.mean()) < tol
        if cells[0] == "spinal_cord":
            return "cord_cranial_end" if top else None
        if top:  # "cranial_open": a segment below the foramen magnum, closed caudally
            return "rigid_wall" if self.ends == "closed" else "open_cranial"
        if bot:
            return "open_caudal" if self.ends == "open" else "dura_end"
        return "dura"

    def size(self, r, z):
        return self.d["h"]


# ================================================================= channel
class ChannelProfile:
    """Rigid pipe/annulus r in [r_inner, R], z in [0, L] (Womersley tests)."""

    def __init__(self, d, opts, mode):
        self.d, self.region, self.mode = d, opts["fluid_region"], mode
        if not 0 <= d["r_inner"] < d["radius"]:
            raise ValueError("need 0 <= r_inner < radius")
        if mode == "3d" and d["r_inner"] == 0.0:
            pass

    def build(self, occ):
        d = self.d
        occ.addRectangle(d["r_inner"], 0, 0, d["radius"] - d["r_inner"], d["length"])
        occ.synchronize()

    def classify_cells(self, r, z):
        out = np.empty(r.shape, dtype=object)
        out[:] = self.region
        return out

    def classify_facet(self, cells, r, z, tol):
        if len(cells) != 1:
            return None
        flat = np.ptp(z) < tol
        if flat and abs(z.mean() - self.d["length"]) < tol:
            return "open_cranial"
        if flat and abs(z.mean()) < tol:
            return "open_caudal"
        if self.mode == "axisymmetric" and np.max(np.abs(r)) < tol:
            return "axis_fluid"
        return "wall"

    def size(self, r, z):
        return self.d["h"]


# ===================================================================== box
class BoxGeometry:
    """Planar/3D box: fluid (0 < y < hf) on top of porous (-hp < y < 0)."""

    def __init__(self, d, opts, mode):
        self.d, self.mode = d, mode
        self.fluid, self.porous = opts["fluid_region"], opts["porous_region"]
        self.open_top = opts["fluid_top"] == "open"
        if d["fluid_height"] < 0 or d["porous_height"] < 0 or d["fluid_height"] + d["porous_height"] <= 0:
            raise ValueError("box heights must be >= 0 and not both zero")

    def build(self, occ):
        d = self.d
        hf, hp, w, dp = d["fluid_height"], d["porous_height"], d["width"], d["depth"]
        ents = []
        if self.mode == "3d":
            if hf > 0:
                ents.append((3, occ.addBox(0, 0, 0, w, dp, hf)))
            if hp > 0:
                ents.append((3, occ.addBox(0, 0, -hp, w, dp, hp)))
        else:
            if hf > 0:
                ents.append((2, occ.addRectangle(0, 0, 0, w, hf)))
            if hp > 0:
                ents.append((2, occ.addRectangle(0, -hp, 0, w, hp)))
        if len(ents) == 2:
            occ.fragment(ents[:1], ents[1:])
        occ.synchronize()

    # for the box, "z" is the vertical coordinate (y in 2D, z in 3D)
    def classify_cells(self, r, z):
        out = np.empty(z.shape, dtype=object)
        out[:] = self.fluid
        out[z < 0] = self.porous
        return out

    def classify_facet(self, cells, r, z, tol):
        if len(cells) == 2:
            return "sigma_spinal" if len(set(cells)) == 2 else None
        if cells[0] != self.fluid:
            return "porous_outer"
        top = np.ptp(z) < tol and abs(z.mean() - self.d["fluid_height"]) < tol
        return "open_cranial" if (top and self.open_top) else "wall"

    def size(self, r, z):
        return self.d["h"]


def make_profile(generator, mode, dims, opts):
    if generator == "cns":
        return CNSProfile(dims, opts)
    if generator == "spinal_canal":
        return CanalProfile(dims, opts)
    if generator == "channel":
        return ChannelProfile(dims, opts, mode)
    if generator == "box":
        return BoxGeometry(dims, opts, mode)
    raise ValueError(generator)
