"""A scene: what a validated configuration will build, and what it leaves out.

Data flows one way: config -> :class:`Scene` -> mesh and submeshes ->
subsolvers -> coupler -> outputs. The scene decides, before any meshing,
which subsolvers exist, which terms each carries and what every boundary
becomes when a neighbour is absent (rigid tissue: Sigma is a no-slip wall;
rigid dura: Gamma^d is a no-slip wall).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from foundation import generator_tables
from foundation import parameters as P
from partitioned.config import end_time

SUBSOLVERS = ("fluid", "poroelastic", "dura")


@dataclass
class Scene:
    """What :func:`partitioned.problem_builder.build_problem` builds: the
    subsolvers, their optional terms and the role of each interface: what
    it becomes, coupled to its neighbour or the boundary condition that
    stands in for an absent one (Sigma, fluid-tissue: "coupled", "no-slip
    wall" or "drained"; Gamma^d, fluid-dura: "coupled" or "no-slip wall";
    None where the interface has no side)."""
    cfg: dict
    subsolvers: list[str] = field(default_factory=list)
    terms: dict[str, bool] = field(default_factory=dict)
    sigma: str | None = None
    gamma_d: str | None = None

    @classmethod
    def from_config(cls, cfg: dict) -> "Scene":
        phys = cfg["physics"]
        scene = cls(cfg=cfg)
        scene.subsolvers = [s for s in SUBSOLVERS if phys[s]]
        scene.terms = {k: bool(phys[k]) for k in ("trabecular_resistance", "winkler_supports",
                                                   "blood_inflow", "injection", "absorption_valve")}
        if phys["fluid"]:
            scene.sigma = "coupled" if phys["poroelastic"] else "no-slip wall"
            scene.gamma_d = "coupled" if phys["dura"] else "no-slip wall"
        elif phys["poroelastic"]:
            scene.sigma = "drained"
        return scene

    @property
    def couplings(self) -> list[str]:
        out = []
        if self.sigma == "coupled":
            out.append("Sigma: fluid <-> poroelastic (pore pressure, solid velocity "
                       "-> fluid; fluid velocity -> poroelastic)")
        if self.gamma_d == "coupled":
            out.append("Gamma^d: dura velocity -> fluid (Dirichlet); fluid reaction "
                       "force -> dura (Neumann)")
        if self.terms["absorption_valve"]:
            out.append("absorption valve (0D): mean CSF pressure in Omega^{f,absp} "
                       "-> valve flow rate -> fluid sink")
        return out

    @property
    def walls(self) -> list[str]:
        out = []
        if self.sigma == "no-slip wall":
            out.append("Sigma (tissue surface) is a rigid no-slip wall")
        elif self.sigma == "drained":
            out.append("Sigma (tissue surface) is drained at rest pressure, free of CSF traction")
        # only these generators have a spinal dura to stand in for
        if self.gamma_d == "no-slip wall" and self.cfg["geometry"]["generator"] in ("cns", "spinal_canal"):
            out.append("Gamma^d (spinal dura) is a rigid no-slip wall")
        return out

    @property
    def participants(self) -> list[str]:
        """Coupling participants in the serial scheme's order."""
        extra = ["absorption_valve"] if self.terms["absorption_valve"] else []
        return self.subsolvers + extra

    def describe(self) -> str:
        """Human-readable summary for ``partitioned check``."""
        cfg = self.cfg
        geo, t, sol = cfg["geometry"], cfg["time"], cfg["solver"]
        table = generator_tables.TABLE[geo["generator"]]["dimensions"]
        dims = ", ".join(f"{k}={v:g} {table[k][1]}" for k, v in geo["dimensions"].items()
                         if v != table[k][0]) or "defaults"
        lines = [f"scene {cfg['scene']['name']!r} ({cfg.get('_source', '')})",
                 f"  geometry : {geo['generator']} ({geo['mode']}), refinement {geo['refinement']}, "
                 f"mesh size x{geo['mesh_size']:g}; dimensions: {dims}",
                 f"  subsolvers: {', '.join(self.subsolvers)}"]
        on = [k for k, v in self.terms.items() if v]
        lines.append(f"  terms on : {', '.join(on) or 'none'}")
        off = [k for k, v in self.terms.items() if not v]
        reasons = {r.split(' ')[0]: r for r in cfg.get("_left_out", [])}
        lines.append("  left out : " + (", ".join(reasons.get(k, k) for k in off) or "nothing"))
        for s in SUBSOLVERS:
            if s not in self.subsolvers:
                lines.append(f"  left out : {s} subsolver")
        phys, opts = cfg["physics"], geo["options"]
        if phys["poroelastic"] and phys["winkler_supports"]:
            lines.append(f"  supports : Winkler on Sigma^b {phys['winkler_brain_stem']}, on Sigma^s "
                         f"{phys['winkler_spinal']} (seed: normal, normal)")
        if geo["generator"] == "cns" and phys["fluid"]:
            cis = opts["cisterns"]
            lines.append("  cisterns : " + ("none (trabecular SAS throughout, the seed's)" if cis == "none"
                                            else "basal, " + ("with" if phys["trabecular_cisterns"] else "without")
                                            + " Brinkman drag"))
        pro = cfg["protocol"]
        if pro["kind"] == "physiological":
            lines.append(f"  protocol : physiological, cycles until the change is < "
                         f"{t['periodicity_tolerance']:g} (at most {pro['max_cycles']}); the last "
                         f"checkpoint in {cfg['output']['directory']}/ is the periodic state")
        elif pro["kind"] == "injection":
            lines.append(f"  protocol : injection from {pro['initial_state']} (its end is t = 0)")
        for c in self.couplings:
            lines.append(f"  coupling : {c}")
        for w in self.walls:
            lines.append(f"  boundary : {w}")
        n_steps = round((end_time(cfg) - t["start_time"]) / t["dt"])
        lines.append(f"  time     : dt = {t['dt']:g} s, {t['start_time']:g} .. {end_time(cfg):g} s "
                     f"({n_steps} steps)")
        if sol["kind"] == "partitioned":
            acc = sol["acceleration"]
            settings = ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
                                 for k, v in acc.items() if k != "type")
            tr = sol["transmission"]
            lines.append(f"  solver   : partitioned, {sol['scheme']}, transmission Sigma {tr['sigma']} / "
                         f"Gamma^d {tr['dura']}, {acc['type']} ({settings}), "
                         f"rtol {sol['relative_tolerance']:g}, "
                         f"iterations {sol['min_iterations']}..{sol['max_iterations']} "
                         f"(on max: {sol['on_max_iterations']})")
        else:
            lines.append("  solver   : monolithic (one MUMPS factorisation per dt)")
        par = cfg["parameters"]
        changed = [f"{k}={v:g} {P.TABLE[k][1]}" for k, v in par.items()
                   if not (v == P.DEFAULTS[k] or (v != v and P.DEFAULTS[k] != P.DEFAULTS[k]))]
        lines.append("  parameters: Table 1 defaults" + (f", except {', '.join(changed)}" if changed else ""))
        lines.append(f"  output   : {cfg['output']['directory']}")
        return "\n".join(lines)
