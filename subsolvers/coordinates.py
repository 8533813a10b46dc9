"""Coordinate-system operators shared by every subsolver.

Each subsolver writes its weak forms once, in terms of these operators, and
runs unchanged in the two geometry modes:

* ``cartesian`` (2D planar or 3D): the usual operators, weight 1;
* ``axisymmetric``: the meridian half-plane with ``r = x[0] >= 0`` and the
  axis along ``x[1]``. Vector fields have components ``(u_r, u_z)`` (no
  swirl). Vector gradients are the 3x3 cylindrical tensors in the ordered
  basis ``(e_r, e_theta, e_z)`` so that the hoop strain ``u_r / r`` enters
  every strain, divergence and membrane term; integrals carry the weight
  ``r`` (the factor 2*pi is left out of the weak forms, which is harmless
  because every term carries it, and put back in physical quantities by
  :attr:`Coordinates.revolution`).

On a facet mesh (the dura: a curve in the meridian plane, a surface in 3D)
``ufl.grad`` is already the tangential gradient, so :meth:`grad` is the
in-plane gradient ``grad_tau`` the membrane needs.
"""
from __future__ import annotations

import math

import ufl

MODES = ("cartesian", "axisymmetric")


class Coordinates:
    """Operators of one coordinate system on one mesh.

    Parameters
    ----------
    mesh : dolfinx.mesh.Mesh
    mode : ``"axisymmetric"`` or ``"cartesian"`` (``"3d"`` and ``"planar"``
        are accepted as synonyms of ``"cartesian"``).
    """

    def __init__(self, mesh, mode: str):
        mode = {"3d": "cartesian", "planar": "cartesian"}.get(mode, mode)
        if mode not in MODES:
            raise ValueError(f"unknown coordinate mode {mode!r}; expected one of {MODES}")
        self.mesh = mesh
        self.mode = mode
        self.axisymmetric = mode == "axisymmetric"
        self.gdim = mesh.geometry.dim
        if self.axisymmetric and self.gdim != 2:
            raise ValueError("axisymmetric mode needs a mesh in the 2D meridian plane")
        x = ufl.SpatialCoordinate(mesh)
        self.x = x
        #: integration weight [m]: r in axisymmetric mode, 1 otherwise
        self.r = x[0] if self.axisymmetric else 1.0
        #: factor turning weighted integrals into physical ones (2*pi or 1)
        self.revolution = 2.0 * math.pi if self.axisymmetric else 1.0

    # ------------------------------------------------------------ vectors
    def vector(self, u):
        """A mesh vector as a vector of the 3D (cylindrical) frame."""
        if not self.axisymmetric:
            return u
        return ufl.as_vector((u[0], 0.0, u[1]))

    def identity(self):
        return ufl.Identity(3 if self.axisymmetric else self.gdim)

    # ---------------------------------------------------------- operators
    def grad(self, u):
        """Gradient of a vector field (3x3 cylindrical with hoop term u_r/r)."""
        if not self.axisymmetric:
            return ufl.grad(u)
        g = ufl.grad(u)
        return ufl.as_tensor(((g[0, 0], 0.0, g[0, 1]),
                              (0.0, u[0] / self.x[0], 0.0),
                              (g[1, 0], 0.0, g[1, 1])))

    def div(self, u):
        """Divergence of a vector field (adds u_r/r in axisymmetric mode)."""
        if not self.axisymmetric:
            return ufl.div(u)
        return ufl.grad(u)[0, 0] + u[0] / self.x[0] + ufl.grad(u)[1, 1]

    def sym_grad(self, u):
        g = self.grad(u)
        return 0.5 * (g + g.T)

    def tangent_projector(self, n):
        """I - n (x) n in the 3D frame for a mesh vector n (the hoop direction
        e_theta is always tangent to a surface of revolution)."""
        n3 = self.vector(n)
        return self.identity() - ufl.outer(n3, n3)

    def normal_projector(self, n):
        n3 = self.vector(n)
        return ufl.outer(n3, n3)
