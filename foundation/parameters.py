"""Model parameters: the seed's Table 1 in SI units (docs/model.md §3 fixes).

Each entry: name -> (default, unit, symbol, description). Subsolvers take a
plain mapping ``name -> float`` so that each is usable alone; the derived
quantities below are the one place their formulas live.
"""
from __future__ import annotations

import math

TABLE = {
    # CSF
    "fluid_density": (1007.0, "kg/m^3", "rho^f", "CSF density"),
    "fluid_viscosity": (0.8e-3, "Pa s", "mu^f", "CSF dynamic viscosity"),
    # porous tissue
    "parenchyma_youngs_modulus": (1500.0, "Pa", "E^p (BP)", "Young's modulus of the brain parenchyma"),
    "brain_stem_youngs_modulus": (3000.0, "Pa", "E^p (BS)", "Young's modulus of the brain stem"),
    "spinal_cord_youngs_modulus": (3000.0, "Pa", "E^p (SC)", "Young's modulus of the spinal cord"),
    "tissue_poisson_ratio": (0.479, "-", "nu^p", "Poisson's ratio of the tissue skeleton"),
    "biot_coefficient": (1.0, "-", "alpha", "Biot-Willis coefficient"),
    "storage_coefficient": (1.0e-6, "1/Pa", "c", "specific storage coefficient"),
    "permeability": (1.0e-16, "m^2", "kappa", "tissue permeability (100 nm^2)"),
    "slip_rate_coefficient": (1.0, "-", "gamma", "Beavers-Joseph-Saffman slip-rate coefficient"),
    # spinal dura
    "dura_density": (1174.0, "kg/m^3", "rho^d", "density of the spinal dura"),
    "dura_youngs_modulus": (2.0e6, "Pa", "E^d", "Young's modulus of the spinal dura"),
    "dura_poisson_ratio": (0.5, "-", "nu^d", "Poisson's ratio of the dura (plane stress)"),
    "dura_thickness": (0.2e-3, "m", "xi", "thickness of the spinal dura"),
    "dura_shear_correction": (5.0 / 6.0, "-", "k^d", "transverse shear correction factor"),
    # cranial arachnoid trabeculae
    "trabecula_radius": (15e-6, "m", "r", "mean radius of the arachnoid trabeculae"),
    "trabecular_volume_fraction": (0.25, "-", "V_t", "volume fraction of trabeculae in the cranial SAS"),
    "trabecular_stiffness": (1.26e7, "Pa/m", "k^c", "elastic coefficient of the trabeculae (12.6 kPa/mm)"),
    # spinal microstructures
    "spinal_microstructure_stiffness": (1.0e6, "Pa/m", "k^s", "elastic coefficient of nerve roots and ligaments"),
    # epidural fat
    "epidural_fat_youngs_modulus": (1600.0, "Pa", "E^e", "Young's modulus of the epidural fat"),
    "epidural_fat_thickness": (4.0e-3, "m", "l^e", "thickness of the epidural fat"),
    # arachnoid granulations
    "absorption_coefficient": (1.5e-11, "m^3/(s Pa)", "beta", "CSF absorption coefficient"),
    "absorption_threshold": (math.nan, "Pa", "p^{f,th}", "valve opening pressure (absolute); "
                             "nan = max of the mean absorption-region pressure over the last physiological cycle"),
    # initial state
    "rest_pressure": (600.0, "Pa", "p_0^f", "CSF and ISF pressure at rest"),
    # drive of truncated segments
    "open_end_pressure_amplitude": (0.0, "Pa", "P^{open}", "amplitude of the cardiac-shaped CSF "
                                    "pressure wave (deviation) on an open cranial end"),
    # intrathecal injection
    "injection_volume": (1.0e-6, "m^3", "V^injt", "injected volume (1 mL)"),
    "injection_duration": (60.0, "s", "T^injt", "duration of the constant-rate injection"),
    "injection_start": (0.0, "s", "t^injt", "start time of the injection"),
}

DEFAULTS = {name: entry[0] for name, entry in TABLE.items()}


def lame_tissue(E: float, nu: float) -> tuple[float, float]:
    """(lambda^p, mu^p) [Pa] of the tissue skeleton (Table 1 footnote 2)."""
    return E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), E / (2.0 * (1.0 + nu))


def lame_dura(E: float, nu: float) -> tuple[float, float]:
    """Plane-stress (lambda^d, mu^d) [Pa] (docs/model.md §3: footnote 4's nu^p is a typo)."""
    return E * nu / (1.0 - nu ** 2), E / (2.0 * (1.0 + nu))


def trabecular_permeabilities(radius: float, volume_fraction: float) -> tuple[float, float]:
    """(kappa^l, kappa^t) [m^2], longitudinal and transverse (seed eq. after (4))."""
    r, V = radius, volume_fraction
    kl = r ** 2 * (1 - V) ** 2 * (math.pi + 2.157 * V) / (48 * V ** 2)
    kt = math.pi * r ** 2 * (1 - V) * (1 - math.sqrt(V)) ** 2 / (24 * V ** 1.5)
    return kl, kt


def epidural_support(params) -> float:
    """k^e = E^e / l^e [Pa/m]."""
    return params["epidural_fat_youngs_modulus"] / params["epidural_fat_thickness"]
