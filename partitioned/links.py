"""Which subsolver output feeds which input: the links of a coupled problem.

One coupled step is solved monolithically or partitioned from the same blocks.

Every subsolver ``i`` provides (``subsolvers/base.py``) its matrix ``A_i``,
its input blocks ``B_ik``, its output maps ``z = O_ij x_i + o_ij`` and its
right-hand side ``b_i(t)``. A :class:`Link` joins one output to one input
through an exact 0/1 :class:`~partitioned.interface.Transfer` ``T``. Then

* the **monolithic** system has diagonal blocks ``A_i`` and off-diagonal
  blocks ``B_ik T O_kj`` with right-hand side ``b_i - B_ik T o_kj``;
* the **partitioned** coupler iterates ``x_i = A_i^{-1}(b_i - B_ik y_k)``
  with ``y_k = T (O x + o)`` of the sender.

A converged partitioned step is therefore the monolithic solution of the
very same discrete system. The absorption valve (0D) is treated identically:
an active-set choice (open: ``Q = beta (p_mean - p_th)``, closed: ``Q = 0``)
in the monolithic solve, a participant ``Q = max(beta (p_mean - p_th), 0)``
in the coupling iteration.
"""
from __future__ import annotations

from dataclasses import dataclass

from partitioned.interface import Transfer


SIGMA_NAMES = ("sigma_ventricles", "sigma_cranial", "sigma_brain_stem", "sigma_spinal",
               "sigma_truncation")

#: (field, sender, sender's output, receiver, receiver's input, interface
#: facets on the sender's mesh, on the receiver's mesh; None = every node)
LINKS = (
    ("porous_pressure", "poroelastic", "porous_pressure", "fluid", "porous_pressure", SIGMA_NAMES, SIGMA_NAMES),
    ("porous_velocity", "poroelastic", "porous_velocity", "fluid", "porous_velocity", SIGMA_NAMES, SIGMA_NAMES),
    ("fluid_velocity", "fluid", "fluid_velocity", "poroelastic", "fluid_velocity", SIGMA_NAMES, SIGMA_NAMES),
    ("dura_velocity", "dura", "dura_velocity", "fluid", "dura_velocity", None, ("dura",)),
    ("dura_reaction", "fluid", "dura_reaction", "dura", "fluid_reaction", ("dura",), None),
)
#: Robin transmission per interface: (field, the fluid's output fed back to
#: it, its Robin input, interface facets). The data are the fluid's own trace
#: of the previous iterate (on Sigma exactly the velocity the tissue takes,
#: on Gamma^d the reaction the dura takes), so the coupler iterates and
#: accelerates them with the rest of the interface vector.
ROBIN_LINKS = {
    "sigma": ("robin_sigma_velocity", "fluid_velocity", "robin_sigma_velocity", SIGMA_NAMES),
    "dura": ("robin_dura_reaction", "dura_reaction", "robin_dura_reaction", ("dura",)),
}
TRANSMISSIONS = ("dirichlet-neumann", "robin")


@dataclass
class Link:
    """One datum from a sender's output to a receiver's input. ``robin``:
    Robin data of the partitioned fluid (its terms cancel in the monolithic
    system, which leaves such links out)."""
    field: str
    sender: str
    output: str
    receiver: str
    input: str
    transfer: Transfer
    robin: bool = False
