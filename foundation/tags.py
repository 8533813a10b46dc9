"""Names and integer values of every region and boundary the seed names.

Cell tags mark the material/anatomical regions, facet tags the boundaries,
interfaces and the cross-sections used for quantities of interest. A *region*
in the seed's sense may span several cell tags: the injection and absorption
subdomains are cut out of the spinal and cranial SAS, so their cells carry
their own tag and still count as SAS.
"""
from __future__ import annotations

# ----------------------------------------------------------------- cell tags
CELL = {
    "ventricles": 1,          # Omega^{f,v}
    "cranial_sas": 2,         # Omega^{f,c} (trabecular resistance lives here)
    "spinal_sas": 3,          # Omega^{f,s}
    "injection": 4,           # Omega^{f,injt}, inside the spinal SAS at L2
    "absorption": 5,          # Omega^{f,absp}, inside the upper cranial SAS
    "cisterns": 6,            # basal cisterns (cisterna magna, pontine cistern): cranial
                              # CSF above the foramen magnum without trabeculae (not in the
                              # seed, whose Omega^{f,c} is trabecular everywhere; docs/model.md)
    "parenchyma": 11,         # Omega^{p,b}
    "brain_stem": 12,
    "spinal_cord": 13,        # Omega^{p,s}
}

# Regions as unions of cell tags.
REGIONS = {
    "fluid": ("ventricles", "cranial_sas", "spinal_sas", "injection", "absorption", "cisterns"),
    "porous": ("parenchyma", "brain_stem", "spinal_cord"),
    "ventricles": ("ventricles",),
    "cranial_sas": ("cranial_sas", "absorption"),
    "spinal_sas": ("spinal_sas", "injection"),
    "cisterns": ("cisterns",),
    "injection": ("injection",),
    "absorption": ("absorption",),
    "parenchyma": ("parenchyma",),
    "brain_stem": ("brain_stem",),
    "spinal_cord": ("spinal_cord",),
}

# ---------------------------------------------------------------- facet tags
FACET = {
    "rigid_wall": 21,         # Gamma^r, cranial dura on the skull (no-slip)
    "dura": 22,               # Gamma^d, spinal dura (fluid boundary)
    "dura_end": 23,           # Gamma^e, caudal end of the dural sac (no-slip)
    "sigma_ventricles": 31,   # Sigma^v
    "sigma_cranial": 32,      # Sigma^c, SAS / parenchyma (not the stem)
    "sigma_brain_stem": 33,   # Sigma^b
    "sigma_spinal": 34,       # Sigma^s, lateral SAS / cord
    "sigma_truncation": 35,   # Sigma^t, caudal cut of the cord
    "axis_fluid": 41,         # r = 0 boundary of the fluid (axisymmetric only)
    "axis_porous": 42,        # r = 0 boundary of the tissue (axisymmetric only)
    "open_cranial": 51,       # open (traction) ends of truncated segments
    "open_caudal": 52,
    "cord_cranial_end": 53,   # cranial cut of the cord in a spinal segment
    "wall": 54,               # rigid outer wall of test channels/boxes
    "porous_outer": 55,       # free or clamped outer boundary of test boxes
    # Cross-sections through the fluid (interior facets), for fluxes/means.
    "foramen_magnum": 60,
    "level_C2": 61, "level_C3": 62, "level_C5": 63, "level_C6": 64,
    "level_T1": 65, "level_T5": 66, "level_T10": 67, "level_L1": 68,
    "level_L3": 69,
}

SIGMA = ("sigma_ventricles", "sigma_cranial", "sigma_brain_stem",
         "sigma_spinal", "sigma_truncation")
SPINAL_LEVELS = ("C2", "C3", "C5", "C6", "T1", "T5", "T10", "L1", "L3")
# Position below the foramen magnum [m] (docs/model.md §1); L2 is the injection site.
LEVEL_DEPTH = {"C2": 0.030, "C3": 0.050, "C5": 0.084, "C6": 0.101, "T1": 0.136,
               "T5": 0.225, "T10": 0.345, "L1": 0.427, "L2": 0.461, "L3": 0.496}


def cell_values(region: str) -> tuple[int, ...]:
    """Cell tag values making up a region (a region name or a single tag)."""
    names = REGIONS.get(region, (region,))
    return tuple(CELL[n] for n in names)

