"""Scene configuration: one TOML file describes one scene.

The schema below is the single description of every section and key: its
type, default, unit and the check it must pass. :func:`load_config` reads a
file (plus ``--set section.key=value`` overrides), fills the defaults and
validates everything *before* any meshing or assembly, so a typo or an
impossible value costs milliseconds, not a factorisation. Errors are
:class:`ConfigError` and name the offending key (and, for a misspelt one,
the nearest valid key).
"""
from __future__ import annotations

import copy
import difflib
import math
import tomllib
from pathlib import Path
from typing import Any

from couplers.keys import NUMBER, Key
from couplers.keys import non_negative as _non_negative
from couplers.keys import open_unit as _open_unit
from couplers.keys import positive as _positive
from couplers.registry import ACCELERATIONS, is_import_path
from foundation import ligaments as _ligaments
from foundation.generator_tables import GENERATORS, MODES
from foundation.generator_tables import TABLE as GENERATOR_TABLE
from foundation.ligaments import TABLE as LIGAMENT_TABLE
from foundation.parameters import TABLE as PARAMETER_TABLE


class ConfigError(ValueError):
    """A scene configuration is invalid; the message names the key."""


# --------------------------------------------------------------- the schema
# Key (one configuration key: types, default, doc, unit, choices, check) and
# NUMBER live in couplers.keys: the strategy classes declare their settings
# with them too.
AUTO_BOOL = (bool, str)  # true / false / "auto"

QUANTITIES = ("icp", "foramen_magnum_flow", "level_flows", "level_pressures",
              "absorption", "injection", "dura_displacement", "cord_displacement",
              "volumes")  # groups of partitioned.outputs.QUANTITY_GROUPS

# Which regions/boundaries each generator provides, so that inconsistent
# scenes are refused before meshing. Options may remove some (see _regions).
GENERATOR_REGIONS = {
    "cns": {"fluid", "porous", "dura", "cranial_sas", "spinal_sas", "parenchyma",
            "injection", "absorption", "rigid_wall"},
    "spinal_canal": {"fluid", "porous", "dura", "spinal_sas"},
    "box": {"fluid", "porous", "spinal_sas"},
    "channel": {"fluid", "spinal_sas"},
}

# Physical checks on Table 1 parameters (all SI).
_PARAMETER_CHECKS = {
    "fluid_density": _positive, "fluid_viscosity": _positive,
    "parenchyma_youngs_modulus": _positive, "brain_stem_youngs_modulus": _positive,
    "spinal_cord_youngs_modulus": _positive,
    "tissue_poisson_ratio": lambda v: None if -1 < v < 0.5 else "must lie in (-1, 0.5)",
    "biot_coefficient": lambda v: None if 0 < v <= 1 else "must lie in (0, 1]",
    "storage_coefficient": _non_negative,
    "permeability": _positive,
    # gamma = 0 (free slip) would drop the BJS term from the forms entirely,
    # which the subsolvers' block structure does not support yet
    "slip_rate_coefficient": _positive,
    "dura_density": _positive, "dura_youngs_modulus": _positive,
    # the seed's plane-stress membrane uses nu^d = 0.5, which stays finite
    "dura_poisson_ratio": lambda v: None if -1 < v <= 0.5 else "must lie in (-1, 0.5]",
    "dura_thickness": _positive, "dura_shear_correction": _positive,
    "trabecula_radius": _positive, "trabecular_volume_fraction": _open_unit,
    "trabecular_stiffness": _non_negative, "spinal_microstructure_stiffness": _non_negative,
    "epidural_fat_youngs_modulus": _non_negative, "epidural_fat_thickness": _positive,
    "absorption_coefficient": _non_negative,
    "absorption_threshold": lambda v: None,  # nan = measured from the physiological cycle
    "rest_pressure": lambda v: None,
    "open_end_pressure_amplitude": lambda v: None,
    "injection_volume": _non_negative, "injection_duration": _positive,
    "injection_start": _non_negative,
}

SCHEMA: dict[str, dict[str, Key]] = {
    "scene": {
        "name": Key((str,), "unnamed", "short name of the scene"),
        "description": Key((str,), "", "what the scene is for"),
    },
    "geometry": {
        "generator": Key((str,), "cns", "mesh generator", choices=GENERATORS),
        "mode": Key((str,), "axisymmetric", "geometry mode", choices=MODES),
        "refinement": Key((int,), 0, "refinement level (each halves the mesh size)",
                          check=lambda v: None if -2 <= v <= 6 else "must lie in [-2, 6]"),
        "mesh_size": Key(NUMBER, 1.0, "factor on the generator's mesh size", check=_positive),
        "dimensions": Key((dict,), {}, "the generator's dimensions (GENERATOR_SCHEMA: every "
                          "one filled in)"),
        "options": Key((dict,), {}, "the generator's options, e.g. ends = 'open' "
                       "(GENERATOR_SCHEMA: every one filled in)"),
    },
    "physics": {
        "fluid": Key((bool,), True, "CSF subsolver (unsteady Stokes-Brinkman)"),
        "poroelastic": Key((bool,), True, "tissue subsolver (three-field Biot); "
                           "false = rigid tissue: Sigma becomes a no-slip wall"),
        "dura": Key((bool,), True, "spinal dura membrane subsolver; false = rigid dura"),
        "trabecular_resistance": Key(AUTO_BOOL, "auto", "Brinkman drag of the cranial trabeculae"),
        "winkler_supports": Key(AUTO_BOOL, "auto", "elastic supports f^W on Sigma"),
        # the seed's supports on Sigma^b and Sigma^s are normal-only; on a straight
        # canal that leaves the column free to slide axially (docs/model.md)
        "winkler_brain_stem": Key((str,), "full", "direction of the support k^c on Sigma^b: "
                                  "normal = the seed's -k^c (n x n) d, full = -k^c d as the seed "
                                  "has on Sigma^c (the same trabeculae; axial restraint of the "
                                  "straight stem)", choices=("normal", "full")),
        "winkler_spinal": Key((str,), "normal", "direction of the support k^s on Sigma^s: "
                              "normal = the seed's, full = -k^s d, ligaments = the seed's normal "
                              "k^s plus the denticulate ligaments' tangential stiffness of "
                              "[ligaments] over the levels they span (docs/model.md)",
                              choices=("normal", "full", "ligaments")),
        "trabecular_cisterns": Key((bool,), False, "Brinkman drag also in the basal cisterns "
                                   "(true: the seed's trabecular cranial SAS throughout, on the "
                                   "same mesh; false: open cisterns)"),
        "blood_inflow": Key(AUTO_BOOL, "auto", "cardiac ISF source g in the parenchyma"),
        "injection": Key((bool,), False, "intrathecal injection source in Omega^{f,injt}"),
        "absorption_valve": Key((bool,), False, "one-way absorption sink in Omega^{f,absp}"),
    },
    "parameters": {name: Key(NUMBER, entry[0], entry[3], unit=entry[1],
                             check=_PARAMETER_CHECKS[name])
                   for name, entry in PARAMETER_TABLE.items()},
    # the denticulate ligaments' data (foundation/ligaments.py: sources), used by
    # physics.winkler_spinal = "ligaments"; not the seed's Table 1
    "ligaments": {name: Key((int,) if name == "pairs" else NUMBER, entry[0], entry[2],
                            unit=entry[1], check=_positive if name != "first_depth"
                            else _non_negative)
                  for name, entry in LIGAMENT_TABLE.items()},
    "time": {
        "dt": Key(NUMBER, 0.0125, "time step", unit="s", check=_positive),
        "start_time": Key(NUMBER, 0.0, "initial time", unit="s"),
        "end_time": Key(NUMBER, math.nan, "final time (nan: use cycles)", unit="s"),
        "cycles": Key(NUMBER, 1, "number of cardiac cycles when end_time is nan", check=_positive),
        "cycle_period": Key(NUMBER, 1.0, "cardiac period", unit="s", check=_positive),
        "periodicity_tolerance": Key(NUMBER, 0.01, "relative cycle-to-cycle change "
                                     "accepted as periodic", check=_positive),
    },
    "solver": {
        "kind": Key((str,), "partitioned", "how each step is solved",
                    choices=("monolithic", "partitioned")),
        "scheme": Key((str,), "serial", "partitioned scheme: serial = Gauss-Seidel, "
                      "parallel = Jacobi", choices=("serial", "parallel")),
        "coupling": Key((str,), "strong", "strong = iterate every step to the coupled "
                        "(monolithic) solution; loose = one Robin-Robin pass of the "
                        "participants per step, no sub-iterations, weights from "
                        "[solver.transmission] (docs/coupling.md, 'Loosely coupled "
                        "Robin-Robin schemes')", choices=("strong", "loose")),
        "placement": Key((str,), "shared", "where the participants run: shared = every "
                         "participant on every rank; own-ranks = the fluid on the first half "
                         "of the processes, the tissue, dura and valve on the second, side "
                         "by side (solver.coupling = 'loose' with solver.scheme = 'parallel'; "
                         "docs/coupling.md, 'Participants side by side')",
                         choices=("shared", "own-ranks")),
        "blowup_factor": Key(NUMBER, 1e3, "a run stops when the norm of a participant's "
                             "solution grows by more than this factor from one window of "
                             "blowup_window steps to the next (any scheme, monolithic too; "
                             "docs/outputs.md, 'How a run ends')",
                             check=lambda v: None if v > 1 else "must be > 1"),
        "blowup_window": Key((int,), 40, "steps per window of the blow-up check "
                             "(40 = half a cardiac cycle at the seed's dt)", check=_positive),
        "relative_tolerance": Key(NUMBER, 1e-8, "coupling tolerance relative to each "
                                  "field's size", check=_positive),
        "absolute_tolerance": Key((dict,), {}, "absolute floor per kind of field: "
                                  "pressure [Pa], velocity [m/s], force [N], flow_rate [m^3/s]"),
        "min_iterations": Key((int,), 1, "minimum coupling iterations per step", check=_positive),
        "max_iterations": Key((int,), 50, "maximum coupling iterations per step", check=_positive),
        "on_max_iterations": Key((str,), "error", "what to do when a step does not converge",
                                 choices=("error", "warn")),
        "divergence_factor": Key(NUMBER, 1e6, "residual growth over the step's first "
                                 "residual taken as divergence", check=lambda v: None if v > 1 else "must be > 1"),
        "divergence_window": Key((int,), 10, "divergence needs the residual beyond the bound to "
                                 "grow in this many consecutive iterations (a quasi-Newton "
                                 "transient is not divergence)", check=_positive),
        "acceleration": Key((dict,), {}, "acceleration section (type, omega, ...)"),
        "transmission": Key((dict,), {}, "transmission section: what the fluid receives on "
                            "each interface (sigma, dura, alpha_sigma, alpha_dura)"),
        "loose": Key((dict,), {}, "loosely coupled scheme section (passes); only with "
                     "solver.coupling = 'loose'"),
        "petsc_options": Key((dict,), {}, "PETSc options of the linear solvers: flat keys for "
                             "every solver, a table per participant (fluid, poroelastic, dura, "
                             "monolithic) adds to and overrides them for that one (docs/3d.md, "
                             "'Memory-lean linear solves')"),
    },
    "protocol": {
        "kind": Key((str,), "none", "the seed's study: none = run time.* as given; "
                    "physiological = cardiac cycles from rest until periodic, its last "
                    "checkpoint the periodic state; injection = from that state, injection and "
                    "relaxation with the measured valve threshold",
                    choices=("none", "physiological", "injection")),
        "max_cycles": Key((int,), 20, "physiological: cycles at most (its time.end_time; "
                          "time.end_time and time.cycles are ignored)", check=_positive),
        "min_cycles": Key((int,), 2, "physiological: cycles at least (a change needs two)",
                          check=lambda v: None if v >= 2 else "must be >= 2"),
        "monitored": Key((list,), ["poroelastic.icp", "fluid.flow_rate_foramen_magnum",
                                   "fluid.flow_rate_level_C2", "fluid.flow_rate_level_T10",
                                   "poroelastic.displacement_C2", "dura.volume_change"],
                         "quantities whose cycle-to-cycle change decides periodicity "
                         "(time.periodicity_tolerance)"),
        "initial_state": Key((str,), "", "injection: the physiological run's output "
                             "directory, whose checkpoint is the periodic state (its time is "
                             "this run's t = 0)"),
        "control": Key((str,), "", "injection: output directory of the same run without "
                       "injection (configs/cns_injection_control.toml); the ICP rise is then "
                       "taken against it, which removes the slow drift of the periodic state"),
    },
    "output": {
        "directory": Key((str,), "results/{name}", "where results are written"),
        "field_interval": Key((int,), 8, "write fields every N steps, from step 0 (0: never); "
                              "8 = 10 per cardiac cycle at the seed's dt, about 5 MB per "
                              "write on the default cns (docs/outputs.md)",
                              check=_non_negative),
        "quantities": Key((list,), list(QUANTITIES), "quantities of interest to record"),
        "checkpoint_interval": Key((int,), 100, "write a checkpoint every N steps (0: only at "
                                   "the end); `partitioned run --resume DIR` continues from it",
                                   check=_non_negative),
    },
    "compare": {
        "variants": Key((list,), [], "partitioned variants of `partitioned compare`, each "
                        "SCHEME/TYPE[:VALUE] (parse_variant); empty: the strategies that converge "
                        "on any interface map (partitioned.experiments.compare.default_variants)"),
    },
}

#: generator -> {"dimensions": keys, "options": keys} of [geometry.dimensions] and
#: [geometry.options], from the generators' table (foundation/generator_tables.py)
GENERATOR_SCHEMA: dict[str, dict[str, dict[str, Key]]] = {
    generator: {
        "dimensions": {name: Key(NUMBER, default, doc, unit=unit, check=_non_negative)
                       for name, (default, unit, doc) in table["dimensions"].items()},
        "options": {name: Key((str,), default, doc, choices=choices)
                    for name, (choices, default, doc) in table["options"].items()},
    } for generator, table in GENERATOR_TABLE.items()}

#: built-in acceleration type -> its keys (besides ``type``), declared on the
#: classes (couplers/acceleration.py, couplers/newton.py) and found through
#: couplers.registry, like a plug-in's (``type = "package.module:Class"``).
#: A key given for a type that does not have it is an error naming the type's keys.
ACCELERATION_SCHEMA: dict[str, dict[str, Key]] = {
    name: dict(cls.keys) for name, cls in ACCELERATIONS.items()}
ACCELERATION_TYPE = Key((str,), "iqn-ils", "acceleration: a built-in type or the import path "
                        "'package.module:Class' of a plug-in (docs/extending.md)",
                        choices=ACCELERATIONS.names())


def acceleration_keys(kind: str, where: str = "solver.acceleration.type") -> dict[str, Key]:
    """The keys of acceleration type ``kind``, a built-in's or a plug-in's
    (imported here: a bad import path is a one-line ConfigError)."""
    _check_value(where, Key((str,), "", ""), kind)
    if not (is_import_path(kind) or kind in ACCELERATIONS):
        raise ConfigError(f"{where} = {kind!r} is neither a built-in type ("
                          f"{', '.join(ACCELERATIONS.names())}) nor an import path "
                          f"'package.module:Class'" + _nearest(kind, ACCELERATIONS.names())
                          .replace("valid keys", "choices"))
    try:
        return ACCELERATIONS.keys_of(kind)
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _fill_acceleration(given: dict) -> dict:
    """Resolve [solver.acceleration]: the type, then that type's keys only."""
    where = "solver.acceleration"
    if not isinstance(given, dict):
        raise ConfigError(f"[{where}] must be a table")
    kind = given.get("type", ACCELERATION_TYPE.default)
    keys = acceleration_keys(kind, f"{where}.type")
    every = {k for table in ACCELERATION_SCHEMA.values() for k in table} | set(keys)
    for name in given:
        if name == "type" or name in keys:
            continue
        if name in every:
            raise ConfigError(f"{where}.{name} does not apply to acceleration type {kind!r}; "
                              f"its keys are: {', '.join(keys)}")
        raise ConfigError(f"unknown key {where}.{name}" + _nearest(name, every | {"type"}))
    out = _fill_section(where, keys, {k: v for k, v in given.items() if k != "type"})
    return {"type": kind, **out}


def with_acceleration(section: dict, changes: dict) -> dict:
    """The resolved acceleration section ``section`` changed by ``changes``
    (e.g. another type): its keys that the resulting type also has are kept."""
    kind = changes.get("type", section["type"])
    keep = {k: v for k, v in section.items() if k in acceleration_keys(kind)}
    return _fill_acceleration({**keep, **changes, "type": kind})


def parse_variant(text, where: str = "variant") -> tuple[str, dict]:
    """A partitioned variant ``SCHEME/TYPE[:VALUE]`` -> (scheme, acceleration
    changes): VALUE is the relaxation factor ``omega`` of a type that has one,
    interface Newton's ``jacobian`` (assembled | matrix-free); without it the
    config's own values of that type apply (:func:`with_acceleration`).
    ``serial/loose`` and ``parallel/loose`` are the loosely coupled schemes:
    (scheme, {"coupling": "loose"})."""
    schemes = SCHEMA["solver"]["scheme"].choices
    scheme, slash, acc = str(text).partition("/")
    typ, colon, value = acc.partition(":")
    if acc == "loose" and scheme in schemes:
        return scheme, {"coupling": "loose"}
    if not slash or scheme not in schemes or typ not in ACCELERATION_SCHEMA:
        raise ConfigError(f"{where}: {text!r} is not SCHEME/TYPE[:VALUE] with SCHEME one of "
                          f"{', '.join(schemes)} and TYPE one of {', '.join(ACCELERATION_SCHEMA)}"
                          f", or SCHEME/loose")
    if not colon:
        return scheme, {"type": typ}
    keys = ACCELERATION_SCHEMA[typ]
    name = "omega" if "omega" in keys else "jacobian" if "jacobian" in keys else None
    if name is None:
        raise ConfigError(f"{where}: {text!r}: acceleration type {typ!r} takes no :VALUE")
    if name == "omega":
        try:
            value = float(value)
        except ValueError:
            raise ConfigError(f"{where}: {text!r}: the value after ':' is {typ}'s omega, "
                              f"a number") from None
    _check_value(f"{where}: {text!r}: {name}", keys[name], value)
    return scheme, {"type": typ, name: value}


TRANSMISSION_CHOICES = ("dirichlet-neumann", "robin")
WEIGHT = (str, int, float)  # "auto" or a number
TRANSMISSION_SCHEMA: dict[str, Key] = {
    "sigma": Key((str,), "dirichlet-neumann", "Sigma: the fluid takes the pore pressure (Neumann) "
                 "or a Robin condition on its normal traction", choices=TRANSMISSION_CHOICES),
    "dura": Key((str,), "dirichlet-neumann", "Gamma^d: the fluid takes the dura velocity "
                "(Dirichlet) or a Robin condition (Robin-Neumann)", choices=TRANSMISSION_CHOICES),
    "alpha_sigma": Key(WEIGHT, "auto", "Robin weight on Sigma; auto: the tissue's undrained "
                       "normal impedance (partitioned/transmission.py)", unit="Pa s/m"),
    "alpha_dura": Key(WEIGHT, "auto", "Robin weight on Gamma^d; auto: the generalised-string "
                      "impedance of the dura", unit="Pa s/m"),
    "unknowns": Key((str,), "interface-data", "what a strongly coupled scheme iterates on: "
                    "interface-data = the exchanged traces (Dirichlet-Neumann or Robin as "
                    "sigma/dura say); robin-data = the Robin data of the Robin-Robin pass of "
                    "solver.coupling = 'loose', accelerated by [solver.acceleration] "
                    "(docs/coupling.md)", choices=("interface-data", "robin-data")),
    "alpha_slip": Key(WEIGHT, "auto", "Robin-Robin coupling only (loose, or unknowns = "
                      "robin-data): Robin weight of the BJS "
                      "slip on Sigma; auto: the BJS coefficient gamma mu^f / sqrt(kappa) "
                      "(partitioned/transmission.py)", unit="Pa s/m"),
}


#: [solver.loose]: the loosely coupled Robin-Robin scheme (solver.coupling = "loose")
LOOSE_SCHEMA: dict[str, Key] = {
    "passes": Key((int,), 1, "Robin-Robin passes of the participants per step: 1 is the "
                  "loosely coupled scheme; more iterate it towards the monolithic step "
                  "(each pass costs one solve per participant)", check=_positive),
    "order": Key((int,), 1, "1: the Robin data of the step before; 2: prediction-correction, "
                 "a prediction run one step ahead corrects the lag of the data by its own "
                 "change over the step (its passes on top: twice the cost; docs/coupling.md, "
                 "'Prediction-correction')", choices=(1, 2)),
    "quasi_static_error": Key(NUMBER, 0.5, "the relative lag of the structures' velocity behind "
                              "the fluid's under a slow load (an injection) that the auto Robin "
                              "weights allow: Z dt / (2 a) for an elastic impedance Z dt, so the "
                              "auto weights of [solver.transmission] are scaled by 1/(2 x this); "
                              "0.5: the impedances themselves; 0.05 for an injection (docs/coupling.md, "
                              "'Slow loads')",
                              check=lambda v: None if 0 < v <= 0.5 else "must lie in (0, 0.5]"),
}


ABSOLUTE_TOLERANCE_DEFAULTS = {"pressure": 1e-8, "velocity": 1e-14, "force": 1e-12,
                               "flow_rate": 1e-16}


# ------------------------------------------------------------- validation
def _nearest(name: str, valid) -> str:
    close = difflib.get_close_matches(name, list(valid), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else f"; valid keys: {', '.join(sorted(valid))}"


def _check_value(where: str, key: Key, value):
    if isinstance(value, bool) and bool not in key.types and key.types != AUTO_BOOL:
        raise ConfigError(f"{where} must be {_type_names(key.types)}, not a boolean")
    if not isinstance(value, key.types):
        raise ConfigError(f"{where} must be {_type_names(key.types)}, "
                          f"got {type(value).__name__} {value!r}")
    if key.types == AUTO_BOOL and isinstance(value, str) and value != "auto":
        raise ConfigError(f"{where} must be true, false or \"auto\", got {value!r}")
    if key.choices is not None and value not in key.choices:
        raise ConfigError(f"{where} = {value!r} is not one of {', '.join(map(repr, key.choices))}"
                          + _nearest(str(value), key.choices).replace("valid keys", "choices"))
    if isinstance(value, float) and math.isnan(value):
        if not (isinstance(key.default, float) and math.isnan(key.default)):
            raise ConfigError(f"{where} is nan")
        return  # nan is this key's "not set"
    if isinstance(value, float) and math.isinf(value):
        raise ConfigError(f"{where} = {value!r}: must be finite")
    if key.check is not None and not isinstance(value, (dict, list, str)):
        problem = key.check(value)
        if problem:
            unit = f" {key.unit}" if key.unit else ""
            raise ConfigError(f"{where} = {value!r}{unit} {problem}")


def _type_names(types) -> str:
    names = {int: "an integer", float: "a number", str: "a string", bool: "a boolean",
             dict: "a table", list: "a list"}
    if types == NUMBER:
        return "a number"
    if types == AUTO_BOOL:
        return "true, false or \"auto\""
    return " or ".join(names[t] for t in types)


def _fill_section(where: str, schema: dict[str, Key], given: dict) -> dict:
    if not isinstance(given, dict):
        raise ConfigError(f"[{where}] must be a table")
    for name in given:
        if name not in schema:
            raise ConfigError(f"unknown key {where}.{name}" + _nearest(name, schema))
    out = {}
    for name, key in schema.items():
        value = given.get(name, copy.deepcopy(key.default))
        if key.types == NUMBER and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        _check_value(f"{where}.{name}", key, value)
        out[name] = value
    return out


def validate(raw: dict) -> dict:
    """Fill defaults and check a raw config dict; returns the resolved dict."""
    if not isinstance(raw, dict):
        raise ConfigError("a configuration must be a table")
    for section in raw:
        if section not in SCHEMA:
            raise ConfigError(f"unknown section [{section}]" + _nearest(section, SCHEMA))
    cfg = {section: _fill_section(section, schema, raw.get(section, {}))
           for section, schema in SCHEMA.items()}
    _check_loose(cfg["solver"], raw.get("solver", {}))
    _check_placement(cfg["solver"])
    cfg["solver"]["loose"] = _fill_section("solver.loose", LOOSE_SCHEMA, cfg["solver"]["loose"])
    cfg["solver"]["acceleration"] = _fill_acceleration(cfg["solver"]["acceleration"])
    cfg["solver"]["transmission"] = _check_transmission(_fill_section(
        "solver.transmission", TRANSMISSION_SCHEMA, cfg["solver"]["transmission"]))
    tol = cfg["solver"]["absolute_tolerance"]
    for kind, value in tol.items():
        if kind not in ABSOLUTE_TOLERANCE_DEFAULTS:
            raise ConfigError(f"unknown key solver.absolute_tolerance.{kind}"
                              + _nearest(kind, ABSOLUTE_TOLERANCE_DEFAULTS))
        _check_value(f"solver.absolute_tolerance.{kind}", Key(NUMBER, 0.0, "", check=_positive), value)
    cfg["solver"]["absolute_tolerance"] = {**ABSOLUTE_TOLERANCE_DEFAULTS,
                                           **{k: float(v) for k, v in tol.items()}}
    from subsolvers.linear_solver import options_error
    if (problem := options_error(cfg["solver"]["petsc_options"])) is not None:
        raise ConfigError(problem)
    _check_geometry(cfg)
    _check_time(cfg)
    if cfg["solver"]["min_iterations"] > cfg["solver"]["max_iterations"]:
        raise ConfigError(f"solver.min_iterations = {cfg['solver']['min_iterations']} > "
                          f"solver.max_iterations = {cfg['solver']['max_iterations']}")
    _check_output(cfg)
    problem = _ligaments.check(cfg["ligaments"])
    if problem:
        raise ConfigError(f"ligaments.{problem}")
    _resolve_physics(cfg)
    cfg["output"]["directory"] = cfg["output"]["directory"].format(name=cfg["scene"]["name"])
    _check_protocol(cfg)
    for text in cfg["compare"]["variants"]:
        parse_variant(text, "compare.variants")
    return cfg


def _check_loose(solver: dict, given: dict):
    """solver.coupling = 'loose': one Robin-Robin pass per step, so no
    acceleration applies and every interface is Robin."""
    # a key at its schema default is not a choice (a resolved config holds every
    # default and validates again as given)
    tr = given.get("transmission", {}) if isinstance(given, dict) else {}
    tr = {k: v for k, v in tr.items() if k not in TRANSMISSION_SCHEMA
          or v != TRANSMISSION_SCHEMA[k].default} if isinstance(tr, dict) else {}
    robin_data = solver["coupling"] == "loose" or tr.get("unknowns") == "robin-data"
    if robin_data:
        for where in ("sigma", "dura"):
            if tr.get(where) == "dirichlet-neumann":
                raise ConfigError(f"solver.transmission.{where} = 'dirichlet-neumann' does not apply "
                                  "to the Robin-Robin coupling (solver.coupling = 'loose' or "
                                  "solver.transmission.unknowns = 'robin-data'), which is Robin on "
                                  "every interface (weights alpha_sigma, alpha_dura, alpha_slip)")
    elif "alpha_slip" in tr:
        raise ConfigError("solver.transmission.alpha_slip applies only to the Robin-Robin coupling "
                          "(solver.coupling = 'loose' or solver.transmission.unknowns = "
                          "'robin-data'); the other schemes keep the BJS friction")
    if solver["coupling"] != "loose":
        loose = given.get("loose", {}) if isinstance(given, dict) else {}
        loose = {k: v for k, v in loose.items() if k not in LOOSE_SCHEMA
                 or v != LOOSE_SCHEMA[k].default} if isinstance(loose, dict) else {}
        if loose:
            raise ConfigError(f"solver.loose.{next(iter(loose))} applies only to solver.coupling = "
                              f"'loose' (this config has {solver['coupling']!r})")
        return
    acc = given.get("acceleration", {}) if isinstance(given, dict) else {}
    if isinstance(acc, dict) and acc and acc != _fill_acceleration({}):
        acc = {k: v for k, v in acc.items() if _fill_acceleration({}).get(k) != v} or acc
        raise ConfigError(f"solver.acceleration.{next(iter(acc))} does not apply to solver.coupling "
                          "= 'loose' (one pass per step, nothing to accelerate); remove "
                          "[solver.acceleration]")
    if tr.get("unknowns") == "interface-data":
        raise ConfigError("solver.transmission.unknowns = 'interface-data' does not apply to "
                          "solver.coupling = 'loose', whose unknowns are the Robin data")


def _check_placement(solver: dict):
    """solver.placement = 'own-ranks' needs participants that are independent
    within a step: the parallel loosely coupled scheme."""
    if solver["placement"] == "shared":
        return
    needs = {"kind": "partitioned", "coupling": "loose", "scheme": "parallel"}
    for key, value in needs.items():
        if solver[key] != value:
            raise ConfigError(f"solver.placement = 'own-ranks' needs solver.{key} = {value!r} "
                              f"(this config has {solver[key]!r}): only the participants of "
                              "the parallel loosely coupled scheme are independent within a step")


def _check_transmission(tr: dict) -> dict:
    for name in ("alpha_sigma", "alpha_dura", "alpha_slip"):
        value = tr[name]
        if isinstance(value, bool):
            raise ConfigError(f"solver.transmission.{name} must be \"auto\" or a number [Pa s/m]")
        if isinstance(value, str):
            if value != "auto":
                raise ConfigError(f"solver.transmission.{name} = {value!r} must be \"auto\" or "
                                  "a number [Pa s/m]")
        elif not (math.isfinite(value) and value > 0):
            raise ConfigError(f"solver.transmission.{name} = {value!r} Pa s/m must be finite and > 0")
        else:
            tr[name] = float(value)
    return tr


def _sub_schemas(generators, accelerations):
    """``((section, part), label, keys)`` of every table of keys below a
    section: ``[geometry.dimensions]`` / ``[geometry.options]`` of each of
    ``generators``, ``[solver.transmission]``, ``[solver.loose]`` and
    ``[solver.acceleration]`` of each type of ``accelerations``."""
    for gen in generators:
        for part, keys in GENERATOR_SCHEMA[gen].items():
            yield ("geometry", part), f"geometry.{part} ({gen})", keys
    yield ("solver", "transmission"), "solver.transmission", TRANSMISSION_SCHEMA
    yield ("solver", "loose"), "solver.loose", LOOSE_SCHEMA
    for typ in accelerations:
        yield ("solver", "acceleration"), f"solver.acceleration (type = {typ!r})", \
            acceleration_keys(typ)


def schema_tables(generator: str | None = None) -> dict[str, dict[str, Key]]:
    """Every table of keys the schema holds, by dotted section: the sections,
    ``solver.transmission``, ``solver.loose``, ``solver.acceleration`` of each
    built-in type, ``geometry.dimensions`` / ``geometry.options`` of each
    generator (of ``generator`` only, if given). What ``partitioned keys``
    prints: the reference of every setting, its default, unit and meaning."""
    subs = list(_sub_schemas([generator] if generator else GENERATORS, ACCELERATION_SCHEMA))
    out = {}
    for section, keys in SCHEMA.items():
        out[section] = keys
        out.update({label: table for (sec, _), label, table in subs if sec == section})
    return out


def schema_default(key: str, cfg: dict):
    """The schema's default of the dotted ``key`` for the scene ``cfg``
    (``time.dt``, ``solver.loose.passes``, ``solver.acceleration.omega`` of its
    acceleration type, ``geometry.dimensions.dura_radius`` of its generator);
    KeyError where the schema declares none."""
    parts = key.split(".")
    if len(parts) == 2:
        return SCHEMA[parts[0]][parts[1]].default
    if len(parts) == 3:
        for where, _, table in _sub_schemas([cfg["geometry"]["generator"]],
                                            [cfg["solver"]["acceleration"]["type"]]):
            if where == tuple(parts[:2]):
                return table[parts[2]].default
    raise KeyError(key)


def _check_geometry(cfg):
    """The generator's mode, and its dimensions and options against its keys
    (GENERATOR_SCHEMA), every default filled in; no meshing code is loaded."""
    geo = cfg["geometry"]
    gen, mode = geo["generator"], geo["mode"]
    modes = GENERATOR_TABLE[gen]["modes"]
    if mode not in modes:
        raise ConfigError(f"geometry.mode = {mode!r}: generator {gen!r} has no mode {mode!r}; "
                          f"its modes: {', '.join(modes)}")
    for part, keys in GENERATOR_SCHEMA[gen].items():
        where = f"geometry.{part}"
        given = geo[part]
        for name in given:
            if name not in keys:
                others = [g for g in GENERATORS if name in GENERATOR_SCHEMA[g][part]]
                kind = {"dimensions": "a dimension", "options": "an option"}[part]
                elsewhere = f" ({kind} of {', '.join(map(repr, others))})" if others else ""
                raise ConfigError(f"unknown key {where}.{name} for generator {gen!r}{elsewhere}"
                                  + _nearest(name, keys))
        geo[part] = _fill_section(where, keys, given)


def _check_time(cfg):
    t = cfg["time"]
    if not math.isnan(t["end_time"]) and t["end_time"] <= t["start_time"]:
        raise ConfigError(f"time.end_time = {t['end_time']} s must be after "
                          f"time.start_time = {t['start_time']} s")
    if t["dt"] > end_time(cfg) - t["start_time"]:
        raise ConfigError(f"time.dt = {t['dt']} s is longer than the simulated interval")


def _check_output(cfg):
    for q in cfg["output"]["quantities"]:
        if q not in QUANTITIES:
            raise ConfigError(f"unknown quantity {q!r} in output.quantities" + _nearest(q, QUANTITIES))


def _check_protocol(cfg):
    pro = cfg["protocol"]
    if pro["min_cycles"] > pro["max_cycles"]:
        raise ConfigError(f"protocol.min_cycles = {pro['min_cycles']} > protocol.max_cycles = "
                          f"{pro['max_cycles']}")
    if pro["kind"] == "none":
        return
    if cfg["geometry"]["generator"] != "cns":
        raise ConfigError(f"protocol.kind = {pro['kind']!r} analyses the seed's quantities (the "
                          "ICP, the foramen magnum's flow, the spinal levels), which only "
                          f"geometry.generator = 'cns' has, not {cfg['geometry']['generator']!r}")
    period, dt = cfg["time"]["cycle_period"], cfg["time"]["dt"]
    if abs(period / dt - round(period / dt)) > 1e-9 * period / dt:
        raise ConfigError(f"protocol.kind = {pro['kind']!r} compares whole cycles: "
                          f"time.cycle_period = {period} s must be a multiple of time.dt = {dt} s")
    if pro["kind"] == "physiological":   # the time loop's end: max_cycles cycles
        cfg["time"]["end_time"] = cfg["time"]["start_time"] + pro["max_cycles"] * period
    if pro["kind"] == "injection":
        if not pro["initial_state"]:
            raise ConfigError("protocol.kind = 'injection' needs protocol.initial_state, the "
                              "checkpoint of the physiological run (protocol.kind = "
                              "'physiological' writes it)")
        if not (cfg["physics"]["injection"] and cfg["physics"]["absorption_valve"]):
            raise ConfigError("protocol.kind = 'injection' needs physics.injection = true and "
                              "physics.absorption_valve = true")
        if cfg["time"]["start_time"] != 0.0:
            raise ConfigError("protocol.kind = 'injection' counts time from the checkpoint: "
                              "time.start_time must be 0")


def end_time(cfg) -> float:
    t = cfg["time"]
    if not math.isnan(t["end_time"]):
        return t["end_time"]
    return t["start_time"] + t["cycles"] * t["cycle_period"]


def step_count(cfg) -> int:
    """The steps of ``time.dt`` from ``time.start_time`` to :func:`end_time`;
    ConfigError, naming the two nearest end times, if the interval is not a
    whole number of steps (1e-9 relative: far above the round-off of the
    division, far below any step a user means)."""
    t = cfg["time"]
    start, dt = t["start_time"], t["dt"]
    n = (end_time(cfg) - start) / dt
    if abs(n - round(n)) > 1e-9 * max(1.0, n):
        lo, hi = math.floor(n), math.ceil(n)
        given = ("time.end_time" if not math.isnan(t["end_time"])
                 else "time.cycles x time.cycle_period")
        raise ConfigError(f"{given} = {end_time(cfg) - start:.12g} s after time.start_time is "
                          f"not a whole number of steps of time.dt = {dt:g} s ({n:.6g} steps): "
                          f"set time.end_time = {start + lo * dt:.12g} ({lo} steps) or "
                          f"{start + hi * dt:.12g} ({hi} steps)")
    return int(round(n))


def available_regions(cfg) -> set[str]:
    """Regions the configured generator provides (before any meshing)."""
    geo = cfg["geometry"]
    regions = set(GENERATOR_REGIONS[geo["generator"]])
    opts = geo["options"]
    if geo["generator"] == "box":
        dims = geo["dimensions"]
        if dims["fluid_height"] == 0:
            regions -= {"fluid", "spinal_sas"}
        if dims["porous_height"] == 0:
            regions.discard("porous")
        if opts["fluid_region"] == "cranial_sas":
            regions = (regions - {"spinal_sas"}) | {"cranial_sas", "rigid_wall"}
        if opts["porous_region"] == "parenchyma":
            regions.add("parenchyma")
    return regions


def _resolve_physics(cfg):
    """Turn "auto" switches into booleans and refuse inconsistent scenes."""
    phys, regions = cfg["physics"], available_regions(cfg)
    gen = cfg["geometry"]["generator"]
    left_out = []
    for sub, region in (("fluid", "fluid"), ("poroelastic", "porous"), ("dura", "dura")):
        if phys[sub] and region not in regions:
            raise ConfigError(f"physics.{sub} = true but generator {gen!r} has no {region} region")
    if phys["dura"] and not phys["fluid"]:
        raise ConfigError("physics.dura = true needs physics.fluid = true: the dura is loaded "
                          "by the CSF (a dura without fluid has nothing to couple to)")
    if not (phys["fluid"] or phys["poroelastic"] or phys["dura"]):
        raise ConfigError("the scene switches every subsolver off (physics.fluid, "
                          "physics.poroelastic, physics.dura)")
    needs = {  # term: (subsolver it belongs to, region it needs)
        "trabecular_resistance": ("fluid", "cranial_sas"),
        "winkler_supports": ("poroelastic", "porous"),
        "blood_inflow": ("poroelastic", "parenchyma"),
        "injection": ("fluid", "injection"),
        "absorption_valve": ("fluid", "absorption"),
    }
    for term, (sub, region) in needs.items():
        value = phys[term]
        ok = phys[sub] and region in regions
        if value == "auto":
            phys[term] = ok
            if not ok:
                left_out.append(f"{term} (no {region} region)" if phys[sub]
                                else f"{term} ({sub} subsolver off)")
        elif value and not ok:
            why = (f"physics.{sub} is false" if not phys[sub]
                   else f"generator {gen!r} has no {region} region")
            what = {"absorption_valve": "the absorption valve needs a cranial SAS absorption region",
                    "injection": "the injection site must lie in the spinal SAS"}.get(term, term)
            raise ConfigError(f"physics.{term} = true is inconsistent: {what}, but {why}")
    if phys["injection"] and gen == "cns":
        dims = cfg["geometry"]["dimensions"]
        depth, height, length = dims["injection_depth"], dims["injection_height"], dims["dura_length"]
        if not (height / 2 < depth < length - height / 2):
            raise ConfigError(f"geometry.dimensions.injection_depth = {depth} m puts the injection "
                              f"site outside the spinal SAS (it must lie {height / 2:g} .. "
                              f"{length - height / 2:g} m below the foramen magnum)")
    par, t = cfg["parameters"], cfg["time"]
    from_checkpoint = cfg["protocol"]["kind"] == "injection"   # threshold stored there
    if phys["absorption_valve"] and math.isnan(par["absorption_threshold"]) and not from_checkpoint \
            and par["injection_start"] < t["start_time"] + t["cycle_period"]:
        raise ConfigError("parameters.absorption_threshold = nan is measured as the maximum CSF "
                          "pressure over the last physiological cycle before the injection, so "
                          f"parameters.injection_start ({par['injection_start']} s) must be at least "
                          f"one cycle ({t['cycle_period']} s) after time.start_time; or give the "
                          "threshold in Pa")
    enclosed = (phys["fluid"] and not phys["poroelastic"]
                and cfg["geometry"]["options"].get("ends", "closed") == "closed")  # cns: closed
    if enclosed and gen in ("cns", "spinal_canal") and phys["dura"]:
        raise ConfigError("rigid tissue in a closed geometry with a Dirichlet-Neumann dura coupling: "
                          "the fluid block is fully enclosed by velocity data (incompressibility "
                          "dilemma), so neither the fluid subsolver nor the monolithic system built "
                          "from its blocks is solvable; use geometry.options.ends = 'open'")
    if enclosed and not phys["dura"] and gen in ("cns", "spinal_canal"):
        raise ConfigError("the CSF is enclosed by rigid walls everywhere (physics.poroelastic = false, "
                          "physics.dura = false, closed ends): its pressure is undetermined")
    subs = [s for s in ("fluid", "poroelastic", "dura") if phys[s]]
    if cfg["solver"]["kind"] == "partitioned" and len(subs) < 2:
        raise ConfigError(f"solver.kind = 'partitioned' needs at least two subsolvers, this scene "
                          f"has only {subs[0]}; use solver.kind = 'monolithic'")
    cfg["_left_out"] = left_out


# ---------------------------------------------------------------- loading
def parse_override(text: str) -> tuple[list[str], Any]:
    """``section.key=value`` -> (path, value); the value is read as TOML
    (numbers, booleans, strings, arrays), a bare word as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    path, value = text.split("=", 1)
    keys = path.strip().split(".")
    if len(keys) < 2 or not all(keys):
        raise ConfigError(f"--set {text!r}: the key must be section.key (e.g. time.dt=0.01)")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return keys, parsed


def apply_overrides(raw: dict, overrides) -> dict:
    """``raw`` with the ``--set`` overrides applied.

    ``--set solver.acceleration.type=T`` switches the file's acceleration to
    type T: the file's keys that T does not have are dropped (they belong to
    the type the file chose), while a key given by ``--set`` itself must
    apply to the resulting type (validation names T's keys otherwise)."""
    raw = copy.deepcopy(raw)
    set_here = set()
    for text in overrides or ():
        keys, value = parse_override(text)
        node = raw
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {text!r}: {k} is not a table")
        node[keys[-1]] = value
        set_here.add(tuple(keys))
        if (keys == ["solver", "coupling"] and value == "loose") or \
                (keys == ["solver", "transmission", "unknowns"] and value == "robin-data"):
            # the file's acceleration and DN choices belong to its strong coupling
            sol = raw.setdefault("solver", {})
            acc = sol.get("acceleration", {})
            if isinstance(acc, dict) and keys[-1] == "coupling":
                for k in [k for k in acc if ("solver", "acceleration", k) not in set_here]:
                    del acc[k]
            tr = sol.get("transmission", {})
            if isinstance(tr, dict):
                for k in [k for k in ("sigma", "dura") if tr.get(k) == "dirichlet-neumann"
                          and ("solver", "transmission", k) not in set_here]:
                    del tr[k]
        if keys == ["solver", "acceleration", "type"] and (value in ACCELERATION_SCHEMA
                                                           or is_import_path(value)):
            own = acceleration_keys(value)
            for k in [k for k in node if k != "type" and k not in own
                      and ("solver", "acceleration", k) not in set_here]:
                del node[k]
    return raw


def load_config(path: str | Path | None = None, overrides=(), raw: dict | None = None) -> dict:
    """Read, override and validate a scene; ``raw`` instead of a file for tests."""
    if raw is None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"no such config file: {path}" + (" (it is a directory)"
                                                                 if path.is_dir() else ""))
        try:
            raw = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
        except (OSError, UnicodeDecodeError) as exc:   # unreadable, or not a text file
            raise ConfigError(f"{path}: cannot be read as a config ({exc})") from exc
    given = apply_overrides(raw, overrides)
    cfg = validate(copy.deepcopy(given))
    cfg["_source"] = str(path) if path else "<dict>"
    cfg["_raw"] = given   # what the user gave: a checkpoint stores it for --resume
    return cfg


def check_initial_state(cfg: dict):
    """An injection starts from the physiological run's checkpoint: refuse
    to run (before any meshing) when that file is not there yet. A config
    naming it stays valid (``partitioned check``) before it exists."""
    pro = cfg["protocol"]
    manifest = Path(pro["initial_state"]) / "checkpoint.json"   # partitioned.checkpoint.MANIFEST
    if pro["kind"] == "injection" and not manifest.is_file():
        raise ConfigError(f"protocol.initial_state = {pro['initial_state']!r}: no such file "
                          f"{manifest}; run the physiological scene first "
                          "(configs/cns_physiological.toml), its output directory holds it")
