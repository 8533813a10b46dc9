"""CSF subsolver: unsteady Stokes-Brinkman on Omega^f (seed eqs. CSF-COLM/COM,
Appendix weak-CSF and coupled weak form; docs/architecture.md).

Unknowns x = (u^f, p^f) in the Taylor-Hood space P2 vector / P1; backward Euler
with a fixed dt. One step solves the block rows (base.py)

    A x + sum_k B_k y_k = b(t, u_n)

with the weak form (all integrals carry the coordinate weight ``c.r``; the
factor 2*pi of axisymmetric mode is left out of every row and put back in
physical quantities through ``c.revolution``)

    rho/dt (u, v) + 2 mu (eps(u), eps(v)) + (S u, v)_{Omega^{f,c}}
        - (p, div v) - (q, div u)
        + (gamma mu / sqrt(kappa)) <P_tau u, v>_Sigma                 [A]
        + <p^p n^f, v>_Sigma - (gamma mu/sqrt(kappa)) <P_tau v^p, v>_Sigma   [B y]
    = rho/dt (u_n, v) - (q, s^injt) + <t_open(t) n, v>_open         [b]
      (absorption sink: + (Q^absp / V^absp)(q, chi_absp) moved to B y)

which is symmetric in (u, p) ("-p div v" and "-q div u").  Pressures are
*deviations* from the rest pressure p_0 (docs/model.md §3); the quantities of
interest and the ``absorption_pressure`` output add p_0 back (absolute Pa).

Dirichlet conditions (rows of A are identity rows, rows of every B are zero):
no-slip on rigid_wall, dura_end and wall (and on Sigma / Gamma^d when the
scene makes that neighbour rigid), u_r = 0 on axis_fluid (axisymmetric),
optionally u parallel to the axis on open ends, and u = u^d on Gamma^d.  At a
dof in both Gamma^d and a no-slip set the no-slip condition wins (the dof is
not a Gamma^d dof; the dura must hold zero velocity there too).

Coupling data (names used by the coupler and the monolithic reference):

inputs
  ``porous_pressure``  p^p on Sigma, aux P1 space [Pa, deviation from p_0]
  ``porous_velocity``  v^p = (d^p - d^p_n)/dt on Sigma, aux P2 vector [m/s]
  ``dura_velocity``    u^d on Gamma^d (Dirichlet data), aux P2 vector [m/s]
  ``absorption_rate``  Q^absp >= 0, 0D [m^3/s] (sink s = -Q^absp/V^absp)
outputs
  ``fluid_velocity``       u^f at the Sigma dofs, aux P2 vector [m/s]
  ``dura_reaction``        consistent nodal reaction on Gamma^d, aux P2 vector
                           [N, per radian in axisymmetric mode]
  ``absorption_pressure``  mean absolute p^f over Omega^{f,absp}, 0D [Pa]

Sign of ``dura_reaction``: R = E (K x - b_full), the fluid's own rows at the
Gamma^d dofs (K and b_full assembled without the Gamma^d condition).  R is the
weak form of +sigma^f n^f (n^f the fluid's outward normal), i.e. minus the
force the CSF exerts on the dura (R = -<t^f, v> in the seed's notation).  The
dura adds R to its left side (subtracts it from its rhs): dura rows + R are
then exactly the seed's shared-velocity (monolithic) rows at Gamma^d.
"""
from __future__ import annotations

import math
from typing import Callable, Mapping

import numpy as np
import ufl
from mpi4py import MPI
from petsc4py import PETSc
from scipy.spatial import cKDTree

import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc
import dolfinx.mesh

from foundation import compat
from foundation import parameters as PAR
from foundation import tags as T
from subsolvers.base import (CouplingInput, CouplingOutput, MissingTagError, SubmeshData,
                             Subsolver, assemble_matrix, assemble_vector, require_tags,
                             tag_present, zero_rows)
from subsolvers.coordinates import Coordinates

NO_SLIP_TAGS = ("rigid_wall", "dura_end", "wall")
CROSS_SECTIONS = ("foramen_magnum",) + tuple(f"level_{lv}" for lv in T.SPINAL_LEVELS)


class FluidSolver(Subsolver):
    """Unsteady Stokes-Brinkman CSF subsolver (see module docstring).

    Parameters
    ----------
    submesh : SubmeshData holding only Omega^f with its cell and facet tags.
    mode : "axisymmetric" or "cartesian" (2D or 3D).
    params : mapping name -> float (foundation.parameters names, SI units);
        missing names take the Table 1 defaults. ``fluid_density = 0`` gives
        steady Stokes-Brinkman rows (used by the verification tests).
    dt : time step [s].
    terms : mapping of switches (defaults in brackets: "present" means "on iff
        the mesh carries the tag"):

        * ``trabecular_resistance`` (alias ``brinkman``) [present cranial_sas /
          absorption cells] - needs rigid_wall facets for n^c;
        * ``trabecular_regions`` [("cranial_sas",)]: the regions (names of
          ``foundation.tags.REGIONS``) where the Brinkman drag and n^c live;
          add "cisterns" for the seed's trabecular SAS throughout;
        * ``injection`` [present injection cells]; ``absorption`` [present
          absorption cells] (0D input ``absorption_rate``);
        * ``sigma`` [present sigma_* facets]: True couples to the porous
          solver, False makes Sigma a no-slip wall;
        * ``dura`` [present dura facets]: True takes u^d as Dirichlet data,
          False makes Gamma^d a no-slip wall;
        * ``traction``: {open tag: f(t)} prescribed normal traction
          n.sigma^f.n = f(t) [Pa] on open_cranial/open_caudal (an outside
          pressure deviation P gives f = -P); open ends without an entry are
          traction-free;
        * ``open_parallel_flow`` [False]: velocity components normal to the
          axial direction vanish on the open ends (fully developed inflow/
          outflow; needed for exact Poiseuille/Womersley with the symmetric
          gradient, whose natural condition also sets the shear traction);
        * ``axial_direction`` [1]: index of the caudocranial coordinate
          (flow rates are positive along +x[axial]; set 2 for a 3D geometry
          built with z up);
        * ``pin_pressure`` [False]: pin p = 0 at one deterministic P1 dof
          (the lexicographically smallest vertex) when nothing else fixes
          the pressure level; without it such a scene raises ValueError;
        * ``verification_forcing`` [None]: VERIFICATION ONLY, a pair
          ``(f, {facet tag: g})`` of UFL mesh-vector expressions, adding the
          body force (f, v) and tractions <g, v>_tag to b (time-independent).
    petsc_options : extra options for the direct solver.
    """

    name = "fluid"
    #: output names of the sub-fields of x = (u^f [m/s], p^f [Pa, deviation from p_0])
    field_names = ("velocity", "pressure")

    def __init__(self, submesh: SubmeshData, mode: str, params: Mapping, dt: float,
                 terms: Mapping | None = None, petsc_options=None):
        super().__init__(petsc_options)
        self.submesh = submesh
        self.mesh = mesh = submesh.mesh
        self.comm = mesh.comm
        self.c = c = Coordinates(mesh, mode)
        self.mode = c.mode
        self.dt = float(dt)
        self.params = {**PAR.DEFAULTS, **dict(params)}
        terms = dict(terms or {})
        if "brinkman" in terms and "trabecular_resistance" not in terms:
            terms["trabecular_resistance"] = terms.pop("brinkman")
        self.cell_tags, self.facet_tags = ct, ft = submesh.cell_tags, submesh.facet_tags
        gdim = mesh.geometry.dim
        self.gdim = gdim
        tdim = mesh.topology.dim
        fdim = tdim - 1
        mesh.topology.create_connectivity(fdim, tdim)
        mesh.topology.create_connectivity(tdim, fdim)

        has_cell = lambda name: ct is not None and tag_present(ct, T.CELL[name])  # noqa: E731
        has_facet = lambda name: ft is not None and tag_present(ft, T.FACET[name])  # noqa: E731
        self.has_facet = has_facet

        cranial_present = any(has_cell(n) for n in T.REGIONS["cranial_sas"])
        self.terms = {
            "trabecular_resistance": bool(terms.get("trabecular_resistance", cranial_present)),
            "injection": bool(terms.get("injection", has_cell("injection"))),
            "absorption": bool(terms.get("absorption", has_cell("absorption"))),
            "sigma": bool(terms.get("sigma", any(has_facet(s) for s in T.SIGMA))),
            "dura": bool(terms.get("dura", has_facet("dura"))),
            "open_parallel_flow": bool(terms.get("open_parallel_flow", False)),
            "pin_pressure": bool(terms.get("pin_pressure", False)),
        }
        self.traction_functions: dict[str, Callable[[float], float]] = dict(terms.get("traction", {}))
        #: Q^injt(t) [m^3/s], given by the builder (a time signal, not a fluid property)
        self.injection_rate: Callable[[float], float] | None = terms.get("injection_rate")
        self.axial = int(terms.get("axial_direction", 1))
        self.trabecular_regions = tuple(terms.get("trabecular_regions", ("cranial_sas",)))
        verification = terms.get("verification_forcing")
        known = {"trabecular_resistance", "injection", "absorption", "sigma", "dura",
                 "open_parallel_flow", "pin_pressure", "traction", "axial_direction",
                 "verification_forcing", "trabecular_regions", "injection_rate"}
        unknown = set(terms) - known
        if unknown:
            raise ValueError(f"fluid: unknown terms {sorted(unknown)}; known: {sorted(known)}")

        # ------------------------------------------------ tag requirements
        if self.terms["trabecular_resistance"]:
            if not cranial_present:
                raise MissingTagError("fluid: trabecular_resistance is on but the mesh has no cell "
                                      "tag 'cranial_sas' (value %d)" % T.CELL["cranial_sas"])
            require_tags("fluid (trabecular direction n^c)", ft, ["rigid_wall"], "facet")
        if self.terms["injection"]:
            require_tags("fluid (injection)", ct, ["injection"], "cell")
            if self.injection_rate is None:
                raise ValueError("fluid: the injection term is on but no terms['injection_rate'] "
                                 "(a callable t -> Q^injt [m^3/s]) was given")
        if self.terms["absorption"]:
            require_tags("fluid (absorption)", ct, ["absorption"], "cell")
        if self.terms["dura"]:
            require_tags("fluid (dura coupling)", ft, ["dura"], "facet")
        if c.axisymmetric and _touches_axis(mesh):
            require_tags("fluid (axisymmetric mode, r = 0 reached)", ft, ["axis_fluid"], "facet")
        self.sigma_tags = [s for s in T.SIGMA if has_facet(s)]
        if self.terms["sigma"] and not self.sigma_tags:
            raise MissingTagError("fluid: sigma coupling is on but the mesh has no facet tag "
                                  f"among {T.SIGMA}")
        self.open_tags = [s for s in ("open_cranial", "open_caudal") if has_facet(s)]
        for name in self.traction_functions:
            if name not in self.open_tags:
                raise MissingTagError(f"fluid: a traction is prescribed on {name!r} but the mesh "
                                      "has no such facet tag (open ends: open_cranial, open_caudal)")

        # ------------------------------------------------------- spaces
        P2 = compat.element(mesh, "Lagrange", 2, (gdim,))
        P1 = compat.element(mesh, "Lagrange", 1)
        self.W = W = compat.function_space(mesh, compat.mixed_element([P2, P1]))
        self.V_aux, self._map_u = compat.collapse(W.sub(0))
        self.Q_aux, self._map_p = compat.collapse(W.sub(1))
        self._map_u = np.asarray(self._map_u, dtype=np.int32)
        self._map_p = np.asarray(self._map_p, dtype=np.int32)
        self.solution = dolfinx.fem.Function(W, name="fluid")
        # previous step (u_n, p_n); its PETSc Vec is :attr:`x_n`
        self.previous = dolfinx.fem.Function(W, name="fluid_previous")
        self._n_owned = W.dofmap.index_map.size_local * W.dofmap.index_map_bs

        # ---------------------------------------------------- Dirichlet dofs
        def facets(name):
            if ft is None:
                return np.zeros(0, dtype=np.int32)
            return ft.indices[ft.values == T.FACET[name]].astype(np.int32)

        def vel_dofs(names, sub=None):
            f = np.unique(np.concatenate([facets(n) for n in names] + [np.zeros(0, np.int32)]))
            space = W.sub(0) if sub is None else W.sub(0).sub(sub)
            return dolfinx.fem.locate_dofs_topological(space, fdim, f)

        noslip_names = [n for n in NO_SLIP_TAGS if has_facet(n)]
        if not self.terms["sigma"]:
            noslip_names += self.sigma_tags
        if not self.terms["dura"] and has_facet("dura"):
            noslip_names.append("dura")
        other = [vel_dofs(noslip_names)]
        if c.axisymmetric and has_facet("axis_fluid"):
            other.append(vel_dofs(["axis_fluid"], sub=0))
        if self.terms["open_parallel_flow"] and self.open_tags:
            for k in range(gdim):
                if k != self.axial:
                    other.append(vel_dofs(self.open_tags, sub=k))
        if self.terms["pin_pressure"]:
            other.append(self._pin_dof())
        other = np.unique(np.concatenate(other)).astype(np.int32)
        dura_dofs = np.zeros(0, dtype=np.int32)
        if self.terms["dura"]:
            dura_dofs = np.setdiff1d(vel_dofs(["dura"]), other).astype(np.int32)
        self._other_dofs, self._dura_dofs = other, dura_dofs
        self._all_dofs = np.union1d(other, dura_dofs).astype(np.int32)
        zero = dolfinx.fem.Function(W)
        self._bc_other = dolfinx.fem.dirichletbc(zero, other)
        self._bc_all = dolfinx.fem.dirichletbc(zero, self._all_dofs)
        own = lambda d: d[d < self._n_owned]  # noqa: E731
        self._rows_other, self._rows_dura, self._rows_all = own(other), own(dura_dofs), own(self._all_dofs)

        # ------------------------------------------------- nullspace check
        if not (self.open_tags or self.terms["sigma"] or self.terms["pin_pressure"]):
            raise ValueError(
                "fluid: the pressure is only determined up to a constant (every boundary carries "
                "velocity data: no open end, no Sigma coupling); add an open boundary or set "
                "terms['pin_pressure'] = True")

        # ------------------------------------------------------- the forms
        rho, mu = self.params["fluid_density"], self.params["fluid_viscosity"]
        u, p = ufl.TrialFunctions(W)
        v, q = ufl.TestFunctions(W)
        self._v, self._q = v, q
        r = c.r
        dx = ufl.Measure("dx", domain=mesh, subdomain_data=ct)
        ds = ufl.Measure("ds", domain=mesh, subdomain_data=ft)
        dS = ufl.Measure("dS", domain=mesh, subdomain_data=ft)
        self._dx, self._ds, self._dS = dx, ds, dS
        u3, v3 = c.vector(u), c.vector(v)
        a = (2.0 * mu * ufl.inner(c.sym_grad(u), c.sym_grad(v)) * r * dx
             - p * c.div(v) * r * dx - q * c.div(u) * r * dx)
        m_form = (rho / self.dt) * ufl.inner(u3, v3) * r * dx
        if rho != 0.0:
            a = a + m_form
        if self.terms["trabecular_resistance"]:
            kl, kt = PAR.trabecular_permeabilities(self.params["trabecula_radius"],
                                                   self.params["trabecular_volume_fraction"])
            self.kappa_l, self.kappa_t = kl, kt
            self.n_c = self._trabecular_direction()
            Rt = mu * ((1.0 / kl) * c.normal_projector(self.n_c)
                       + (1.0 / kt) * c.tangent_projector(self.n_c))
            cranial = tuple(v for reg in self.trabecular_regions for v in self._present_cells(reg))
            a = a + ufl.inner(ufl.dot(Rt, u3), v3) * r * dx(cranial)
        n = ufl.FacetNormal(mesh)
        self._n = n
        if self.terms["sigma"]:
            sig = tuple(T.FACET[s] for s in self.sigma_tags)
            k_bjs = (self.params["slip_rate_coefficient"] * mu
                     / math.sqrt(self.params["permeability"]))
            Pt = c.tangent_projector(n)
            a = a + k_bjs * ufl.inner(ufl.dot(Pt, u3), v3) * r * ds(sig)

        self.A = assemble_matrix(a, [self._bc_all])
        self.M = None
        if rho != 0.0:
            self.M = assemble_matrix(m_form)  # rhs operator rho/dt (u_n, v): full columns
            zero_rows(self.M, self._rows_other)  # Gamma^d rows stay: b_full needs them

        # ----------------------------------------------- rhs vectors b(t)
        self._traction_vecs = {}
        for name in self.open_tags:
            if name in self.traction_functions:
                vec = assemble_vector(ufl.inner(n, v) * r * ds(T.FACET[name]))
                self._zero(vec, self._rows_other)
                self._traction_vecs[name] = vec
        self._injection_vec = None
        if self.terms["injection"]:
            inj = self._present_cells("injection")
            self.injection_volume = self._volume(dx(inj))
            vec = assemble_vector(-(1.0 / self.injection_volume) * q * r * dx(inj))
            self._zero(vec, self._rows_all)
            self._injection_vec = vec
        self._verification_vec = None
        if verification is not None:
            f_body, g_tr = verification
            L = ufl.inner(f_body, v) * r * dx
            for name, g in (g_tr or {}).items():
                L = L + ufl.inner(g, v) * r * ds(T.FACET[name])
            vec = assemble_vector(L)
            self._zero(vec, self._rows_other)
            self._verification_vec = vec

        # ------------------------------------------------ coupling blocks
        if self.terms["sigma"]:
            sig = tuple(T.FACET[s] for s in self.sigma_tags)
            sig_facets = np.unique(np.concatenate([facets(s) for s in self.sigma_tags]))
            pp = ufl.TrialFunction(self.Q_aux)
            B_pp = assemble_matrix(pp * ufl.inner(n, v) * r * ds(sig))
            zero_rows(B_pp, self._rows_all)
            qdofs = dolfinx.fem.locate_dofs_topological(self.Q_aux, fdim, sig_facets)
            self.inputs["porous_pressure"] = CouplingInput(
                "porous_pressure", self.Q_aux, self._owned(self.Q_aux, qdofs), B_pp,
                "Pa (deviation from p_0)")
            w = ufl.TrialFunction(self.V_aux)
            B_vp = assemble_matrix(-k_bjs * ufl.inner(ufl.dot(c.tangent_projector(n), c.vector(w)), v3)
                                   * r * ds(sig))
            zero_rows(B_vp, self._rows_all)
            vdofs = _unroll(dolfinx.fem.locate_dofs_topological(self.V_aux, fdim, sig_facets), gdim)
            self.inputs["porous_velocity"] = CouplingInput(
                "porous_velocity", self.V_aux, self._owned(self.V_aux, vdofs), B_vp, "m/s")
            P_sig = self._extraction(vdofs)
            O_u = P_sig.transpose()
            self.outputs["fluid_velocity"] = CouplingOutput(
                "fluid_velocity", self.V_aux, self._owned(self.V_aux, vdofs), O_u, "m/s")
            if self.terms["dura"] and self._shares_dofs(sig_facets, facets("dura")):
                raise ValueError("fluid: Sigma and Gamma^d share velocity dofs; the dura reaction "
                                 "would then also depend on the porous inputs, which the block "
                                 "protocol (z = O x + offset) cannot express")

        self.K = None
        self._b_full = None
        if self.terms["dura"]:
            # K: the fluid rows without the Gamma^d condition (other conditions kept)
            self.K = assemble_matrix(a, [self._bc_other])
            inv = np.full(self._n_owned + W.dofmap.index_map.num_ghosts, -1, dtype=np.int64)
            mapped = self._map_u >= 0   # -1: ghosts no local cell uses (compat.collapse)
            inv[self._map_u[mapped]] = np.flatnonzero(mapped)
            aux = inv[dura_dofs]
            P = self._extraction(aux)                    # W <- V_aux, 1 at (Gamma^d dof, aux dof)
            B_d = self.K.matMult(P)
            zero_rows(B_d, self._rows_all)
            B_d.axpy(-1.0, P, structure=PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
            aux_owned = self._owned(self.V_aux, aux)
            self.inputs["dura_velocity"] = CouplingInput("dura_velocity", self.V_aux, aux_owned,
                                                         B_d, "m/s")
            E = P.transpose()
            O_d = E.matMult(self.K)
            self._E_dura = E
            self.outputs["dura_reaction"] = CouplingOutput(
                "dura_reaction", self.V_aux, aux_owned, O_d,
                "N per radian" if c.axisymmetric else ("N" if gdim == 3 else "N/m"),
                offset=self._dura_offset)

        self._absorption_O = None
        if self.terms["absorption"]:
            absp = self._present_cells("absorption")
            self.absorption_volume = self._volume(dx(absp))
            shape = assemble_vector(q * r * dx(absp))
            B_a = shape.copy()
            B_a.scale(-1.0 / self.absorption_volume)    # + (Q/V)(q, chi) moved left: sign of s
            self._zero(B_a, self._rows_all)
            self.inputs["absorption_rate"] = CouplingInput("absorption_rate", None,
                                                           np.zeros(0, np.int32), B_a, "m^3/s")
            O_a = shape.copy()
            O_a.scale(self.c.revolution / self.absorption_volume)   # mean over the region
            self._absorption_O = O_a
            p0 = self.params["rest_pressure"]
            self.outputs["absorption_pressure"] = CouplingOutput(
                "absorption_pressure", None, np.zeros(0, np.int32), O_a, "Pa (absolute)",
                offset=lambda: p0)

        # --------------------------------------------- quantities of interest
        self._qoi_vectors = {}
        e = ufl.as_vector([1.0 if k == self.axial else 0.0 for k in range(gdim)])
        rev = c.revolution
        for name in CROSS_SECTIONS:
            if not has_facet(name):
                continue
            tag = T.FACET[name]
            one = dolfinx.fem.Constant(mesh, PETSc.ScalarType(1.0))
            area = self.comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(
                one * r * dS(tag) + one * r * ds(tag))), op=MPI.SUM)
            # u continuous: v('+') evaluates the same trace from either side
            flux = assemble_vector(rev * ufl.inner(v('+'), e) * r * dS(tag) + rev * ufl.inner(v, e) * r * ds(tag))
            pm = assemble_vector((1.0 / area) * (q('+') * r * dS(tag) + q * r * ds(tag)))
            self._qoi_vectors[f"flow_rate_{name}"] = (flux, 0.0)
            self._qoi_vectors[f"mean_pressure_{name}"] = (pm, self.params["rest_pressure"])
        absorption_mean = self._absorption_O
        if absorption_mean is None and has_cell("absorption"):
            # without the valve too: its threshold is measured in the physiological run
            absp = self._present_cells("absorption")
            absorption_mean = assemble_vector(q * r * dx(absp))
            absorption_mean.scale(self.c.revolution / self._volume(dx(absp)))
        if absorption_mean is not None:
            self._qoi_vectors["mean_pressure_absorption"] = (absorption_mean,
                                                             self.params["rest_pressure"])
        self.fluid_volume = self._volume(dx)

    # ================================================================ helpers
    def _present_cells(self, region):
        vals = tuple(v for v in T.cell_values(region) if tag_present(self.cell_tags, v))
        return vals

    def _volume(self, measure):
        one = dolfinx.fem.Constant(self.mesh, PETSc.ScalarType(1.0))
        loc = dolfinx.fem.assemble_scalar(dolfinx.fem.form(one * self.c.r * measure))
        return self.c.revolution * self.comm.allreduce(loc, op=MPI.SUM)

    def _zero(self, vec, rows):
        arr = vec.getArray()
        arr[rows] = 0.0
        vec.setArray(arr)

    @staticmethod
    def _owned(space, dofs):
        dofs = np.asarray(dofs)
        n = space.dofmap.index_map.size_local * space.dofmap.index_map_bs
        return np.unique(dofs[dofs < n]).astype(np.int32)

    def _global_W(self, local):
        im = self.W.dofmap.index_map
        return np.asarray(im.local_to_global(np.asarray(local, dtype=np.int32)), dtype=np.int64)

    def _global_aux(self, space, local_unrolled):
        im, bs = space.dofmap.index_map, space.dofmap.index_map_bs
        local_unrolled = np.asarray(local_unrolled, dtype=np.int64)
        blocks = np.asarray(im.local_to_global((local_unrolled // bs).astype(np.int32)), dtype=np.int64)
        return blocks * bs + local_unrolled % bs

    def _extraction(self, aux_dofs):
        """0/1 AIJ matrix W <- V_aux: P[W dof of aux dof i, i] = 1 on owned W rows."""
        aux_dofs = np.unique(np.asarray(aux_dofs, dtype=np.int64))
        wdofs = self._map_u[aux_dofs]
        keep = (wdofs >= 0) & (wdofs < self._n_owned)  # -1: unused ghosts (compat.collapse)
        wdofs, aux_dofs = wdofs[keep], aux_dofs[keep]
        Vb = self.V_aux.dofmap.index_map_bs
        nV = self.V_aux.dofmap.index_map.size_local * Vb
        P = PETSc.Mat().createAIJ(((self._n_owned, PETSc.DETERMINE), (nV, PETSc.DETERMINE)),
                                  nnz=(1, 1), comm=self.comm)
        P.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
        rows = self._global_W(wdofs)
        cols = self._global_aux(self.V_aux, aux_dofs)
        for i, j in zip(rows, cols):
            P.setValue(int(i), int(j), 1.0)
        P.assemble()
        return P

    def _shares_dofs(self, facets_a, facets_b):
        fdim = self.mesh.topology.dim - 1
        if self.comm.allreduce(len(facets_a) * len(facets_b), op=MPI.SUM) == 0:
            return False
        da = dolfinx.fem.locate_dofs_topological(self.V_aux, fdim, facets_a)
        db = dolfinx.fem.locate_dofs_topological(self.V_aux, fdim, facets_b)
        return self.comm.allreduce(int(np.intersect1d(da, db).size > 0), op=MPI.MAX) > 0

    def _pin_dof(self):
        """W dof of the P1 node with the lexicographically smallest coordinates
        (deterministic in serial and parallel); empty on every other rank."""
        Q = self.Q_aux
        nq = Q.dofmap.index_map.size_local
        X = Q.tabulate_dof_coordinates()[:nq]
        key = np.lexsort(X.T[::-1]) if nq else np.zeros(0, int)
        cand = tuple(X[key[0]]) if nq else (np.inf, np.inf, np.inf)
        allc = self.comm.allgather(cand)
        winner = min(range(len(allc)), key=lambda k: allc[k])
        if self.comm.rank == winner:
            return np.array([self._map_p[key[0]]], dtype=np.int32)
        return np.zeros(0, dtype=np.int32)

    def _trabecular_direction(self):
        """DG0 field n^c (seed Appendix A-FEM-AT): cells with a Gamma^r facet take
        its outward unit normal (mean of several, renormalised); other cells the
        normal of the Gamma^r facet with the nearest centroid (cKDTree over all
        processes' Gamma^r facets)."""
        mesh, ft = self.mesh, self.facet_tags
        tdim = mesh.topology.dim
        fdim = tdim - 1
        gdim = self.gdim
        X = mesh.geometry.x[:, :gdim]
        wall = ft.indices[ft.values == T.FACET["rigid_wall"]].astype(np.int32)
        f2c = mesh.topology.connectivity(fdim, tdim)
        if wall.size:
            g = _vertex_nodes(mesh)[_entity_vertices(mesh, fdim, wall)]
            pts = X[g]
            cen = pts.mean(axis=1)
            if gdim == 2:
                t = pts[:, 1] - pts[:, 0]
                nrm = np.column_stack([t[:, 1], -t[:, 0]])
            else:
                nrm = np.cross(pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 0])
            nrm /= np.linalg.norm(nrm, axis=1)[:, None]
            cells = np.array([f2c.links(f)[0] for f in wall], dtype=np.int32)
            cmid = dolfinx.mesh.compute_midpoints(mesh, tdim, cells)[:, :gdim]
            flip = np.einsum("ij,ij->i", nrm, cen - cmid) < 0
            nrm[flip] *= -1.0
        else:
            cen = np.zeros((0, gdim))
            nrm = np.zeros((0, gdim))
            cells = np.zeros(0, dtype=np.int32)
        all_cen = np.concatenate(self.comm.allgather(cen))
        all_nrm = np.concatenate(self.comm.allgather(nrm))
        tree = cKDTree(all_cen)

        Vc = compat.function_space(mesh, ("DG", 0, (gdim,)))
        nc = dolfinx.fem.Function(Vc, name="trabecular_direction")
        n_owned_cells = mesh.topology.index_map(tdim).size_local
        region = np.concatenate([self.cell_tags.indices[self.cell_tags.values == val]
                                 for reg in self.trabecular_regions
                                 for val in T.cell_values(reg)]).astype(np.int32)
        region = region[region < n_owned_cells]
        direction = np.zeros((region.size, gdim))
        if region.size:
            mid = dolfinx.mesh.compute_midpoints(mesh, tdim, region)[:, :gdim]
            _, nearest = tree.query(mid)
            direction = all_nrm[nearest]
            # cells touching Gamma^r: their own facet normal(s)
            pos = {cell: k for k, cell in enumerate(region)}
            touch = {}
            for cell, nv in zip(cells, nrm):
                if cell in pos:
                    touch.setdefault(cell, []).append(nv)
            for cell, lst in touch.items():
                s = np.sum(lst, axis=0)
                direction[pos[cell]] = s / np.linalg.norm(s)
        dofs = np.array([Vc.dofmap.cell_dofs(cc)[0] for cc in region], dtype=np.int64)
        bs = Vc.dofmap.bs
        for k in range(gdim):
            nc.x.array[dofs * bs + k] = direction[:, k]
        nc.x.scatter_forward()
        return nc

    # =========================================================== protocol
    def rhs(self, t: float):
        """b(t) from precomputed operators: rho/dt M u_n + Q^injt(t) s-shape
        + sum f_k(t) traction vectors (+ the verification forcing)."""
        b = self.A.createVecLeft()
        b.zeroEntries()
        if self.M is not None:
            self.M.mult(self.x_n, b)
        for name, vec in self._traction_vecs.items():
            b.axpy(float(self.traction_functions[name](t)), vec)
        if self._injection_vec is not None:
            b.axpy(self.injection_rate(t), self._injection_vec)
        if self._verification_vec is not None:
            b.axpy(1.0, self._verification_vec)
        if self.K is not None:
            if self._b_full is None:
                self._b_full = b.copy()
            else:
                b.copy(self._b_full)
            self._zero(b, self._rows_dura)
        return b

    def _dura_offset(self):
        """-E b_full at the time of the last rhs(t) call (Gamma^d rows of the rhs
        assembled without the Gamma^d condition)."""
        if self._b_full is None:
            raise RuntimeError("fluid: dura_reaction offset needs rhs(t) to be called first")
        z = self._E_dura.createVecLeft()
        self._E_dura.mult(self._b_full, z)
        z.scale(-1.0)
        return z

    @property
    def x_n(self):
        """The previous-step state (u_n, p_n) as a PETSc Vec (a view of
        :attr:`previous`: do not keep it beyond the solver's life)."""
        return compat.petsc_vec(self.previous)

    def accept_step(self):
        self.previous.x.array[:] = self.solution.x.array
        self.previous.x.scatter_forward()

    def set_velocity(self, f):
        """Set the previous-step velocity u_n by interpolating f (a callable
        x -> values, or a Function of V_aux); pressure part untouched."""
        g = dolfinx.fem.Function(self.V_aux)
        g.interpolate(f)
        mp = self._map_u
        owned = (mp >= 0) & (mp < self._n_owned)
        self.previous.x.array[mp[owned]] = g.x.array[owned]
        self.previous.x.scatter_forward()

    # ------------------------------------------------------ quantities
    def quantities(self) -> dict:
        """Flow rate [m^3/s, +caudocranial] and mean absolute pressure [Pa] per
        cross-section present, mean absolute pressure over Omega^{f,absp},
        fluid volume [m^3] (undeformed)."""
        x = compat.petsc_vec(self.solution)
        out = {name: vec.dot(x) + off for name, (vec, off) in self._qoi_vectors.items()}
        out["fluid_volume"] = self.fluid_volume
        return out

    # ------------------------------------------------------ checkpoints
    def checkpoint_functions(self) -> dict:
        """The previous-step state (u_n, p_n) (format and loading: base)."""
        return {"previous": self.previous}

    # ------------------------------------------------ Robin transmission
    def robin_rows(self, alpha_sigma: float | None = None,
                   alpha_dura: float | None = None) -> "FluidRobinRows":
        """This fluid's rows under Robin transmission on Sigma (weight
        ``alpha_sigma``) and/or Gamma^d (``alpha_dura``) [Pa s/m]; None keeps
        that interface Dirichlet-Neumann. See :class:`FluidRobinRows`."""
        return FluidRobinRows(self, alpha_sigma, alpha_dura)


class FluidRobinRows(Subsolver):
    """The fluid's rows of a partitioned solve with Robin transmission.

    A view of a :class:`FluidSolver` (same space, solution, previous state,
    outputs and right-hand side) with its own matrix and input blocks; the
    fluid itself (used by the monolithic reference) is left unchanged.

    * Sigma (weight a = ``alpha_sigma``): the normal traction condition
      sigma^f n.n = -p^p becomes sigma^f n.n + a u.n = -p^p + a y.n, i.e.
      ``A + a N`` with ``N = <(u.n)(v.n)>_Sigma`` and the input
      ``robin_sigma_velocity`` y (aux P2 vector on Sigma, [m/s]) with
      ``B = -a N P_Sigma``. Tangential rows (BJS) are unchanged.
    * Gamma^d (weight a = ``alpha_dura``): the Dirichlet condition u = u^d
      becomes the Robin condition sigma^f n + a u = R_k + a u^d, i.e. the
      rows ``K + a M`` (K: the fluid rows without the Gamma^d condition,
      M = <u, v>_{Gamma^d}), right-hand side ``b_full`` there, the input
      ``dura_velocity`` with ``B = -a M P_d`` and the input
      ``robin_dura_reaction`` R_k (the consistent reaction, aux P2 vector
      on Gamma^d, [N or N/rad]) with ``B = -P_d``.

    Both Robin data are this fluid's own outputs of the previous iterate
    (``fluid_velocity``, ``dura_reaction``): where y equals the current
    trace P_Sigma^T x the a-terms cancel exactly, and where R_k equals
    E (K x - b_full) the Gamma^d rows give a M (u - u^d) = 0, so a fixed
    point of the partitioned iteration is the monolithic solution of the
    Dirichlet-Neumann blocks. Dirichlet dofs of other conditions (no-slip,
    axis) are left out of N and M (rows and columns).
    """

    name = "fluid"

    def __init__(self, fluid: FluidSolver, alpha_sigma: float | None, alpha_dura: float | None):
        super().__init__(fluid.petsc_options)
        if alpha_sigma is not None and "fluid_velocity" not in fluid.outputs:
            raise ValueError("fluid: Robin transmission on Sigma needs the Sigma coupling")
        if alpha_dura is not None and fluid.K is None:
            raise ValueError("fluid: Robin transmission on Gamma^d needs the dura coupling")
        for what, a in (("alpha_sigma", alpha_sigma), ("alpha_dura", alpha_dura)):
            if a is not None and not (math.isfinite(a) and a > 0):
                raise ValueError(f"fluid: Robin weight {what} = {a!r} Pa s/m must be finite and > 0")
        self.fluid = f = fluid
        self.alpha_sigma, self.alpha_dura = alpha_sigma, alpha_dura
        self.W, self.comm, self.dt, self.mode = f.W, f.comm, f.dt, f.mode
        self.solution, self.previous = f.solution, f.previous
        self.outputs = f.outputs
        self.inputs = dict(f.inputs)
        c, n, r, ds = f.c, f._n, f.c.r, f._ds
        u3, v3 = c.vector(ufl.TrialFunctions(f.W)[0]), c.vector(ufl.TestFunctions(f.W)[0])
        n3 = c.vector(n)
        start = f.A.getOwnershipRange()[0]
        new = PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN
        A = (f.K if alpha_dura is not None else f.A).copy()
        if alpha_sigma is not None:
            sig = tuple(T.FACET[s] for s in f.sigma_tags)
            N = assemble_matrix(alpha_sigma * ufl.dot(u3, n3) * ufl.dot(v3, n3) * r * ds(sig))
            N.zeroRowsColumns((f._rows_all + start).astype(np.int32), diag=0.0)
            A.axpy(1.0, N, structure=new)
            B = N.matMult(f.outputs["fluid_velocity"].O.copy().transpose())  # P_Sigma: W <- V_aux
            B.scale(-1.0)
            self.inputs["robin_sigma_velocity"] = CouplingInput(
                "robin_sigma_velocity", f.V_aux, f.outputs["fluid_velocity"].dofs, B, "m/s")
        if alpha_dura is not None:
            P_d = f._E_dura.copy().transpose()   # W <- V_aux at the Gamma^d dofs
            M = assemble_matrix(alpha_dura * ufl.inner(u3, v3) * r * ds(T.FACET["dura"]))
            M.zeroRowsColumns((f._rows_other + start).astype(np.int32), diag=0.0)
            A.axpy(1.0, M, structure=new)
            B_u = M.matMult(P_d)
            B_u.scale(-1.0)
            dofs = f.inputs["dura_velocity"].dofs
            self.inputs["dura_velocity"] = CouplingInput("dura_velocity", f.V_aux, dofs, B_u, "m/s")
            P_d.scale(-1.0)
            self.inputs["robin_dura_reaction"] = CouplingInput(
                "robin_dura_reaction", f.V_aux, dofs, P_d, f.outputs["dura_reaction"].units)
        self.A = A

    def rhs(self, t: float):
        """The fluid's b(t); under Robin on Gamma^d its Gamma^d rows are the
        full rows b_full (the Dirichlet split zeroes them)."""
        b = self.fluid.rhs(t)
        if self.alpha_dura is not None:
            rows = self.fluid._rows_dura
            arr = b.getArray()
            arr[rows] = self.fluid._b_full.getArray(readonly=True)[rows]
            b.setArray(arr)
        return b

    def accept_step(self):
        self.fluid.accept_step()

    def quantities(self) -> dict:
        return self.fluid.quantities()

    def checkpoint_functions(self) -> dict:
        return self.fluid.checkpoint_functions()


def _unroll(block_dofs, bs):
    block_dofs = np.asarray(block_dofs, dtype=np.int64)
    return (block_dofs[:, None] * bs + np.arange(bs)[None, :]).ravel()


def _touches_axis(mesh) -> bool:
    """Whether the meridian mesh reaches r = 0 (then axis_fluid must be tagged)."""
    x0 = mesh.geometry.x[:, 0]
    loc = float(x0.min()) if x0.size else np.inf
    return mesh.comm.allreduce(loc, op=MPI.MIN) < 1e-12 * max(1.0, float(np.abs(mesh.geometry.x).max(initial=1.0)))


def _entity_vertices(mesh, dim, entities):
    """(n, k) vertex indices of entities of dimension dim (simplices)."""
    mesh.topology.create_connectivity(dim, 0)
    conn = mesh.topology.connectivity(dim, 0)
    return np.array([conn.links(e) for e in entities], dtype=np.int32).reshape(len(entities), dim + 1)


def _vertex_nodes(mesh):
    """Vertex index -> geometry node index (rows of mesh.geometry.x), via the
    cells (the first tdim+1 geometry nodes of a simplex are its vertices in
    topology order)."""
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim, 0)
    c2v = mesh.topology.connectivity(tdim, 0)
    nv = tdim + 1
    cells_v = c2v.array.reshape(-1, nv)
    gdm = compat.geometry_dofmap(mesh)[:, :nv]
    out = np.empty(mesh.topology.index_map(0).size_local + mesh.topology.index_map(0).num_ghosts,
                   dtype=np.int64)
    out[cells_v.ravel()] = gdm.ravel()
    return out
