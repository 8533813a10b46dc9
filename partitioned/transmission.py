"""What the fluid receives on each interface: Dirichlet-Neumann or Robin
(``[solver.transmission]``), and the default Robin weights.

With Robin transmission (``[solver.transmission]``) the fluid takes, instead
of the Dirichlet-Neumann data,

* on Sigma: sigma^f n.n + alpha_Sigma u^f.n = -p^p + alpha_Sigma y.n, with y
  the normal velocity the tissue takes (= u^f.n at the fixed point); BJS on
  the tangential part is unchanged;
* on Gamma^d (Robin-Neumann): sigma^f n + alpha_d u^f = sigma^f_k n + alpha_d u^d_k;

the tissue and the dura keep their data (``subsolvers/fluid.py``,
:class:`~subsolvers.fluid.FluidRobinRows`). Per interface mode, with the
impedances Z_f of the fluid and Z_s of the receiving structure, one sweep
multiplies the error by (docs/robin.md, "Robin transmission")

    rho = (alpha - Z_s) / (alpha + Z_f)                 (Sigma, tissue takes velocity)
    rho = -(Z_f / Z_s) (alpha - Z_s) / (alpha + Z_f)    (Gamma^d, dura takes force)

so the optimal weight of a mode is its structural impedance Z_s, and a weight
above 2 Z_s + Z_f makes that mode diverge.

Default alpha_Sigma (``alpha_sigma = "auto"``): the tissue's undrained normal
impedance at this dt. Within one step of backward Euler the tissue barely
drains (kappa/mu^f ~ 1e-13 m^2/(Pa s)), so its pressure answers a volume
change with the undrained bulk modulus

    K_u = lambda^p + 2 mu^p / 3 + alpha_B^2 / c

(three-field Biot: c p + alpha_B div d = 0 without drainage, so
p = -(alpha_B / c) div d and the total normal stress grows by K_u div d).
A normal interface velocity u.n held for one step over all of Sigma changes
the tissue volume V^p by |Sigma| u.n dt, so the pressure rises by
K_u |Sigma| dt / V^p per unit velocity:

    alpha_Sigma = K_u dt / h_Sigma,      h_Sigma = V^p / |Sigma|     [Pa s/m]

(the largest E^p of the regions present; h_Sigma is measured on the tissue
mesh). This is the impedance of the stiff, volume-changing modes that make the
Dirichlet-Neumann map diverge (docs/robin.md: Z_t ~ K dt / h); shear-like
modes of the tissue (G ~ 500 Pa) have a far smaller impedance and contract
only like alpha / (alpha + Z_f), which the accelerator has to handle.
:func:`partitioned.experiments.robin.scan_weights` measures the spectral radius of the
interface map over a range of weights (``partitioned stability CONFIG
--robin-weights``).

Default alpha_d (``alpha_dura = "auto"``): the generalised-string impedance of
Badia, Nobile & Vergara (J. Comput. Phys. 227:7027, 2008), with the epidural
support as foundation:

    alpha_d = rho^d xi / dt + (E^d xi / ((1 - nu^d^2) R^2) + k^e) dt   [Pa s/m]

(R the dural-sac radius of the geometry).
"""
from __future__ import annotations

from foundation import parameters as P

TISSUE_MODULI = ("parenchyma_youngs_modulus", "brain_stem_youngs_modulus",
                 "spinal_cord_youngs_modulus")


def undrained_modulus(params) -> float:
    """K_u = lambda^p + 2 mu^p/3 + alpha_B^2 / c [Pa] (the stiffest region)."""
    c = params["storage_coefficient"]
    if c <= 0:
        raise ValueError("the undrained modulus is infinite for storage_coefficient = 0: give "
                         "solver.transmission.alpha_sigma as a number")
    E = max(params[k] for k in TISSUE_MODULI)
    lam, mu = P.lame_tissue(E, params["tissue_poisson_ratio"])
    return lam + 2.0 * mu / 3.0 + params["biot_coefficient"] ** 2 / c


def sigma_depth(poroelastic) -> float:
    """h_Sigma = V^p / |Sigma| [m] of a poroelastic subsolver's mesh."""
    import dolfinx.fem
    import ufl
    from mpi4py import MPI
    from petsc4py import PETSc

    from foundation import tags as T
    from subsolvers.base import tag_present
    from subsolvers.coordinates import Coordinates
    mesh, ft = poroelastic.submesh.mesh, poroelastic.submesh.facet_tags
    c = Coordinates(mesh, poroelastic.mode)
    one = dolfinx.fem.Constant(mesh, PETSc.ScalarType(1.0))
    sig = tuple(T.FACET[s] for s in T.SIGMA if tag_present(ft, T.FACET[s]))
    ds = ufl.Measure("ds", domain=mesh, subdomain_data=ft)

    def integral(form):
        return mesh.comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(form)), op=MPI.SUM)
    return integral(one * c.r * ufl.dx) / integral(one * c.r * ds(sig))


def alpha_sigma_default(params, dt: float, depth: float) -> float:
    """alpha_Sigma = K_u dt / h_Sigma [Pa s/m] (module docstring)."""
    return undrained_modulus(params) * dt / depth


def alpha_dura_default(params, dt: float, radius: float) -> float:
    """Generalised-string impedance rho xi/dt + (E xi/((1-nu^2) R^2) + k^e) dt [Pa s/m]."""
    xi = params["dura_thickness"]
    beta = params["dura_youngs_modulus"] * xi / ((1.0 - params["dura_poisson_ratio"] ** 2) * radius ** 2)
    return params["dura_density"] * xi / dt + (beta + P.epidural_support(params)) * dt


def alpha_slip_default(params) -> float:
    """alpha_slip = gamma mu^f / sqrt(kappa) [Pa s/m]: the BJS coefficient
    itself, the impedance of the friction layer (the tissue then sees the
    friction beta/2 in series with it). Measured on the default cns over one
    cycle (docs/coupling.md, "Loosely coupled Robin-Robin schemes"): the
    cord's splitting error is smallest for weights between beta/2 and beta
    and several times larger at rho^f h/dt (~370 Pa s/m, the CSF layer's
    inertial impedance) or 5 beta."""
    import math
    return params["slip_rate_coefficient"] * params["fluid_viscosity"] / math.sqrt(params["permeability"])


def dura_radius(cfg) -> float:
    """R [m]: the generator's dural-sac radius."""
    geo = cfg["geometry"]
    dims = geo["dimensions"]
    if "dura_radius" not in dims:
        raise ValueError(f"generator {geo['generator']!r} has no dura_radius: give "
                         "solver.transmission.alpha_dura as a number")
    return float(dims["dura_radius"])


def weights(cfg, problem, every: bool = False, loose: bool = False) -> dict:
    """{"sigma": alpha or None, "dura": alpha or None} [Pa s/m] of cfg's
    ``[solver.transmission]`` (None: Dirichlet-Neumann; "auto" resolved).
    ``every``: the weight of every interface the scene has, whatever its
    transmission, and "slip" (the Robin-Robin pass is Robin-Robin on all of
    them). ``loose``: the loosely coupled scheme's weights (implies
    ``every``): the auto ones scaled by 1 / (2 eps), eps =
    ``[solver.loose] quasi_static_error``. Under a slow load the serial
    pass leaves the structure's velocity behind the fluid's by Z dt/(2 a)
    relative, Z dt its elastic impedance (the auto alpha_sigma and the
    elastic part of alpha_dura), independently of dt when a ~ dt;
    a = Z dt/(2 eps) bounds that lag by eps (the parallel scheme: 2 eps;
    docs/coupling.md, "Slow loads"; the default eps = 0.5 keeps the
    impedances). Weights given as numbers are used as given."""
    tr = cfg["solver"]["transmission"]
    params, dt = cfg["parameters"], cfg["time"]["dt"]
    subs = problem.subsolvers
    scale = 1.0 / (2.0 * cfg["solver"]["loose"]["quasi_static_error"]) if loose else 1.0
    every = every or loose
    out = {"sigma": None, "dura": None}
    if every:
        tr = {**tr, "sigma": "robin", "dura": "robin"}
    if tr["sigma"] == "robin" and "fluid" in subs and "poroelastic" in subs:
        a = tr["alpha_sigma"]
        out["sigma"] = (scale * alpha_sigma_default(params, dt, sigma_depth(subs["poroelastic"]))
                        if a == "auto" else float(a))
    if every and "fluid" in subs and "poroelastic" in subs:
        a = tr["alpha_slip"]   # scaled alike: the weights' ratios kept (docs/coupling.md)
        out["slip"] = scale * alpha_slip_default(params) if a == "auto" else float(a)
    if tr["dura"] == "robin" and "fluid" in subs and "dura" in subs:
        a = tr["alpha_dura"]
        out["dura"] = (scale * alpha_dura_default(params, dt, dura_radius(cfg))
                       if a == "auto" else float(a))
    return out


def configure_transmission(problem, cfg) -> dict:
    """Set cfg's transmission on the problem (for partitioned solvers built
    next); returns the weights."""
    w = weights(cfg, problem)
    problem.set_transmission(w["sigma"], w["dura"])
    return w
