"""The mesh generators' modes, dimensions and options: one table, pure data.

``partitioned/geometry/generators.py`` meshes with these values and the
config schema (``partitioned/config.py``, ``GENERATOR_SCHEMA``) builds its
keys of ``[geometry.dimensions]`` and ``[geometry.options]`` from them, so
a loaded config holds the generator's complete set.

TABLE: generator -> {"modes": (mode, ...),
                     "dimensions": {name: (default, unit, description)},
                     "options": {name: (choices, default, description)}}.
Dimensions are SI metres (the absorption angle is in degrees); the mesh
sizes ``h*`` hold at refinement 0 and mesh_size 1.
"""
from __future__ import annotations

from foundation import tags

TABLE = {
    "cns": {
        "modes": ("axisymmetric", "3d"),
        "dimensions": {
            # brain spheroid (incl. ventricles), centre at the origin
            "brain_r": (0.075, "m", "radial semi-axis of the brain spheroid (incl. the ventricles)"),
            "brain_z": (0.062, "m", "axial semi-axis of the brain spheroid"),
            "sas_thickness": (0.00325, "m", "thickness of the cranial SAS, uniform at the axes"),
            # ventricles: an ellipse on the axis
            "ventricle_r": (0.025, "m", "radial semi-axis of the ventricles"),
            "ventricle_z": (0.0105, "m", "axial semi-axis of the ventricles"),
            "ventricle_center_z": (0.005, "m", "height of the ventricles' centre above the brain's centre"),
            "channel_radius": (0.0015, "m", "radius of the channel from the ventricles to the "
                               "vertex SAS, on the axis"),
            "funnel_r": (0.034, "m", "radius at which the skull meets the funnel line"),
            "fm_radius": (0.016, "m", "radius of the foramen magnum (area ~ 8 cm^2)"),
            "fm_below_brain": (0.023, "m", "depth of the foramen magnum below the brain's bottom"),
            "stem_radius_top": (0.012, "m", "radius of the brain stem at its top"),
            "stem_radius_fm": (0.010, "m", "radius of the brain stem at the foramen magnum"),
            "transition_length": (0.020, "m", "length below the foramen magnum over which the dura "
                                  "narrows from fm_radius to dura_radius and the stem becomes the cord"),
            "cord_radius_cervical": (0.005, "m", "radius of the cervical cord"),
            "cord_radius_thoracic": (0.004, "m", "radius of the thoracic cord"),
            "cord_taper_start": (0.100, "m", "depth below the foramen magnum where the cord "
                                 "starts to taper from the cervical to the thoracic radius"),
            "cord_taper_end": (0.250, "m", "depth below the foramen magnum where the taper ends"),
            "cord_length": (0.450, "m", "length of the cord below the foramen magnum, "
                            "truncated there (Sigma^t)"),
            # tuned: spinal SAS ~ 100 mL
            "dura_radius": (0.0081, "m", "radius of the spinal dural sac"),
            "dura_length": (0.600, "m", "length of the dural sac below the foramen magnum, "
                            "closed by Gamma^e"),
            "injection_depth": (tags.LEVEL_DEPTH["L2"], "m", "depth of the injection band's "
                                "centre below the foramen magnum (L2)"),
            "injection_height": (0.010, "m", "height of the injection band"),
            "absorption_angle": (60.0, "deg", "the cranial SAS above this elevation is the "
                                 "absorption region"),
            # 20 mm keeps the cut 3 mm clear of the brain's lowest point
            # (fm_below_brain = 23 mm)
            "cistern_height": (0.020, "m", "basal cisterns (option cisterns = 'basal'): the "
                               "cranial CSF below this height above the foramen magnum"),
            # a third of the SAS thickness, half the channel radius
            "h_sas": (0.00325 / 3.0, "m", "mesh size in the SAS"),
            "h_channel": (0.0015 / 2.0, "m", "mesh size in the ventricle channel"),
            "h_max": (0.008, "m", "largest mesh size"),
        },
        "options": {
            "cisterns": (("basal", "none"), "basal", "basal: the cranial CSF just above the "
                         "foramen magnum is Omega^{f,cis} (no trabeculae); none: the seed's "
                         "trabecular SAS throughout"),
        },
    },
    "spinal_canal": {
        "modes": ("axisymmetric", "3d"),
        "dimensions": {
            "length": (0.1, "m", "length of the segment"),
            "cord_radius": (0.005, "m", "radius of the cord"),
            "dura_radius": (0.008, "m", "radius of the dura"),
            "cord_gap": (0.01, "m", "SAS below the cord's truncation (Sigma^t faces CSF)"),
            "h": (0.001, "m", "mesh size"),
        },
        "options": {
            "ends": (("closed", "open", "cranial_open"), "closed", "closed: a rigid wall "
                     "cranially, Gamma^e caudally; open: both ends open; cranial_open: a "
                     "segment below the foramen magnum, open cranially, Gamma^e caudally"),
        },
    },
    "box": {
        "modes": ("planar", "3d"),
        "dimensions": {
            "width": (0.01, "m", "width of the box"),
            "depth": (0.01, "m", "depth of the box (3d)"),
            "fluid_height": (0.005, "m", "height of the fluid layer on top (0: none)"),
            "porous_height": (0.005, "m", "height of the porous layer below it (0: none)"),
            "h": (0.001, "m", "mesh size"),
        },
        "options": {
            "fluid_region": (("spinal_sas", "cranial_sas"), "spinal_sas",
                             "region (cell tag) of the fluid layer"),
            "porous_region": (("spinal_cord", "parenchyma", "brain_stem"), "spinal_cord",
                              "region (cell tag) of the porous layer"),
            "fluid_top": (("wall", "open"), "wall", "top of the fluid layer: a rigid wall or open"),
        },
    },
    "channel": {
        "modes": ("axisymmetric", "planar", "3d"),
        "dimensions": {
            "length": (0.05, "m", "length of the channel"),
            "radius": (0.005, "m", "outer radius of the channel"),
            "r_inner": (0.0, "m", "inner radius (0: a pipe, else an annulus)"),
            "h": (0.0005, "m", "mesh size"),
        },
        "options": {
            "fluid_region": (("spinal_sas", "cranial_sas"), "spinal_sas",
                             "region (cell tag) of the fluid"),
        },
    },
}

GENERATORS = tuple(TABLE)
#: every mode some generator offers, in the table's order
MODES = tuple(dict.fromkeys(mode for entry in TABLE.values() for mode in entry["modes"]))


def dimensions(generator: str) -> dict:
    """The generator's default dimensions as a plain mapping name -> value."""
    return {name: entry[0] for name, entry in TABLE[generator]["dimensions"].items()}


def options(generator: str) -> dict:
    """The generator's default options as a plain mapping name -> value."""
    return {name: entry[1] for name, entry in TABLE[generator]["options"].items()}
