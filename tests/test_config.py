"""Scene configs: every shipped config resolves, and bad ones fail early with
a message that names the problem (at least a dozen bad configs)."""
import math
from pathlib import Path

import pytest

from partitioned.cli import main
from partitioned.config import ConfigError, load_config
from partitioned.scene import Scene

CONFIGS = sorted((Path(__file__).parent.parent / "configs").glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_shipped_config_checks(path, capsys):
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "subsolvers:" in out and "left out" in out


def test_defaults_are_table_1_in_si():
    cfg = load_config(raw={})
    p = cfg["parameters"]
    assert p["trabecular_stiffness"] == 1.26e7       # 12.6 kPa/mm
    assert p["permeability"] == 1e-16                # 100 nm^2
    assert p["dura_thickness"] == 2e-4               # 0.2 mm
    assert p["dura_poisson_ratio"] == 0.5
    assert cfg["time"]["dt"] == 0.0125
    assert math.isnan(p["absorption_threshold"])


def test_set_overrides_nested_values_with_toml_types():
    cfg = load_config(raw={"geometry": {"generator": "spinal_canal"}}, overrides=["time.dt=0.001", "solver.acceleration.type=aitken",
                                         "physics.dura=false", "geometry.options.ends=open",
                                         "parameters.storage_coefficient=0"])
    assert cfg["time"]["dt"] == 0.001
    assert cfg["solver"]["acceleration"]["type"] == "aitken"
    assert cfg["physics"]["dura"] is False
    assert cfg["geometry"]["options"]["ends"] == "open"
    assert cfg["parameters"]["storage_coefficient"] == 0.0


def test_auto_terms_resolve_and_are_reported_left_out():
    cfg = load_config(raw={"geometry": {"generator": "spinal_canal"}})
    assert cfg["physics"]["trabecular_resistance"] is False
    assert cfg["physics"]["winkler_supports"] is True
    text = Scene.from_config(cfg).describe()
    assert "trabecular_resistance (no cranial_sas region)" in text


def test_check_names_only_the_dimensions_that_differ_from_the_defaults():
    """A loaded config holds every dimension; ``partitioned check`` names the
    ones the scene changes (a value equal to the default is no change)."""
    def line(dims):
        cfg = load_config(raw={"geometry": {"generator": "spinal_canal", "dimensions": dims}})
        return next(l for l in Scene.from_config(cfg).describe().splitlines() if "geometry :" in l)
    assert line({}).endswith("dimensions: defaults")
    assert line({"length": 0.1}).endswith("dimensions: defaults")
    assert line({"length": 0.1, "cord_gap": 0.02}).endswith("dimensions: cord_gap=0.02 m")


BAD = [  # (raw config, --set overrides, words the message must contain)
    ({"physic": {}}, [], "unknown section [physic]; did you mean 'physics'"),
    ({"time": {"dtt": 0.01}}, [], "unknown key time.dtt; did you mean 'dt'"),
    ({"parameters": {"permability": 1e-16}}, [], "did you mean 'permeability'"),
    ({"solver": {"acceleration": {"omgea": 0.5}}}, [], "solver.acceleration.omgea; did you mean 'omega'"),
    ({"time": {"dt": "0.01"}}, [], "time.dt must be a number, got str"),
    ({"physics": {"fluid": 1}}, [], "physics.fluid must be a boolean"),
    ({"time": {"dt": 0.0}}, [], "time.dt = 0.0 s must be > 0"),
    ({"time": {"dt": -0.1}}, [], "time.dt = -0.1 s must be > 0"),
    ({}, ["parameters.parenchyma_youngs_modulus=-1500"], "parenchyma_youngs_modulus = -1500.0 Pa must be > 0"),
    ({}, ["parameters.tissue_poisson_ratio=0.5"], "tissue_poisson_ratio = 0.5 - must lie in (-1, 0.5)"),
    ({}, ["parameters.dura_poisson_ratio=0.51"], "dura_poisson_ratio = 0.51 - must lie in (-1, 0.5]"),
    ({}, ["parameters.permeability=-1e-16"], "permeability = -1e-16 m^2 must be > 0"),
    ({}, ["parameters.storage_coefficient=-1e-6"], "storage_coefficient = -1e-06 1/Pa must be >= 0"),
    ({}, ["parameters.dura_thickness=0"], "dura_thickness = 0.0 m must be > 0"),
    ({"geometry": {"generator": "sphere"}}, [], "geometry.generator = 'sphere' is not one of"),
    ({"geometry": {"mode": "2d"}}, [], "geometry.mode = '2d' is not one of"),
    ({"solver": {"kind": "monolitic"}}, [], "did you mean 'monolithic'"),
    ({"physics": {"fluid": False, "poroelastic": True, "dura": True}}, [],
     "physics.dura = true needs physics.fluid = true"),
    ({"geometry": {"generator": "spinal_canal"}, "physics": {"absorption_valve": True}}, [],
     "the absorption valve needs a cranial SAS absorption region"),
    ({"geometry": {"generator": "box", "mode": "planar"}, "physics": {"injection": True, "dura": False}}, [],
     "the injection site must lie in the spinal SAS"),
    ({"geometry": {"generator": "channel"}}, [], "physics.poroelastic = true but generator 'channel' has no porous region"),
    ({"physics": {"poroelastic": False}}, [], "incompressibility dilemma"),
    ({"physics": {"poroelastic": False, "dura": False}}, [], "its pressure is undetermined"),
    ({"physics": {"fluid": False, "dura": False}}, [], "needs at least two subsolvers"),
    ({"time": {"end_time": 0.0}}, [], "time.end_time = 0.0 s must be after time.start_time"),
    ({"output": {"quantities": ["icpp"]}}, [], "unknown quantity 'icpp' in output.quantities; did you mean 'icp'"),
    ({"solver": {"absolute_tolerance": {"presure": 1.0}}}, [], "did you mean 'pressure'"),
    ({"physics": {"blood_inflow": "yes"}}, [], "must be true, false or \"auto\""),
    ({}, ["time.dt"], "expected section.key=value"),
    ({"geometry": {"dimensions": {"dura_radus": 0.008}}}, [], "geometry.dimensions.dura_radus for generator 'cns'; did you mean 'dura_radius'"),
    ({"geometry": {"generator": "spinal_canal", "options": {"ends": "half"}}}, [],
     "geometry.options.ends = 'half' is not one of 'closed', 'open', 'cranial_open'"),
    ({"geometry": {"mode": "planar"}}, [], "generator 'cns' has no mode 'planar'"),
    ({"physics": {"injection": True, "absorption_valve": True}}, [],
     "absorption_threshold = nan is measured as the maximum CSF pressure over the last physiological cycle"),
    ({"physics": {"injection": True}, "geometry": {"dimensions": {"injection_depth": 0.7}}}, [],
     "puts the injection site outside the spinal SAS"),
    ({"geometry": {"generator": "spinal_canal"}, "protocol": {"kind": "physiological"}}, [],
     "which only geometry.generator = 'cns' has, not 'spinal_canal'"),
]


@pytest.mark.parametrize("raw,overrides,message", BAD, ids=[b[2][:40] for b in BAD])
def test_bad_config_is_refused_with_a_message_naming_it(raw, overrides, message):
    with pytest.raises(ConfigError) as err:
        load_config(raw=raw, overrides=overrides)
    assert message in str(err.value)


def test_generator_defaults_are_in_the_schema_and_what_the_generators_mesh_with():
    """foundation/generator_tables.py -> config.GENERATOR_SCHEMA -> a loaded
    config's [geometry.dimensions] and [geometry.options] (every one filled in)
    -> the generators' own defaults (partitioned/geometry/generators.py)."""
    from foundation import generator_tables as T
    from partitioned import config as C
    from partitioned.geometry import generators as G
    assert C.GENERATORS == T.GENERATORS == tuple(G.MODES) == C.SCHEMA["geometry"]["generator"].choices
    assert set(C.MODES) == {m for modes in G.MODES.values() for m in modes}
    for gen, table in T.TABLE.items():
        keys = C.GENERATOR_SCHEMA[gen]
        dims = {name: key.default for name, key in keys["dimensions"].items()}
        opts = {name: key.default for name, key in keys["options"].items()}
        assert dims == T.dimensions(gen) == G.default_dimensions(gen)
        assert opts == T.options(gen) == G.OPTION_DEFAULTS[gen]
        assert {name: key.choices for name, key in keys["options"].items()} == G.OPTIONS[gen]
        for name, key in keys["dimensions"].items():
            assert key.doc and key.unit == ("deg" if name == "absorption_angle" else "m")
        geo = load_config(raw={"geometry": {"generator": gen, "mode": table["modes"][0]},
                               "physics": {"poroelastic": gen != "channel",
                                           "dura": gen in ("cns", "spinal_canal")},
                               "solver": {"kind": "monolithic"}})["geometry"]
        assert geo["dimensions"] == G.resolve(gen, geo["mode"], {}, {})[0] == dims
        assert geo["options"] == opts


@pytest.mark.parametrize("raw,message", [
    ({"dimensions": {"dura_radus": 0.008}},
     "unknown key geometry.dimensions.dura_radus for generator 'cns'; did you mean 'dura_radius'?"),
    ({"dimensions": {"cord_gap": 0.01}},
     "unknown key geometry.dimensions.cord_gap for generator 'cns' (a dimension of 'spinal_canal')"),
    ({"dimensions": {"dura_radius": True}}, "geometry.dimensions.dura_radius must be a number, "
     "not a boolean"),
    ({"dimensions": {"dura_radius": "8 mm"}}, "geometry.dimensions.dura_radius must be a number, "
     "got str '8 mm'"),
    ({"dimensions": {"dura_radius": -0.008}}, "geometry.dimensions.dura_radius = -0.008 m must be >= 0"),
    ({"dimensions": {"absorption_angle": -1}}, "geometry.dimensions.absorption_angle = -1.0 deg "
     "must be >= 0"),
    ({"options": {"cisterns": "all"}}, "geometry.options.cisterns = 'all' is not one of 'basal', 'none'"),
    ({"options": {"ends": "open"}}, "unknown key geometry.options.ends for generator 'cns' "
     "(an option of 'spinal_canal')"),
    ({"generator": "box"}, "geometry.mode = 'axisymmetric': generator 'box' has no mode "
     "'axisymmetric'; its modes: planar, 3d"),
])
def test_geometry_errors_are_one_line_and_load_no_meshing_code(raw, message):
    """[geometry.dimensions] and [geometry.options] are checked against the
    generator's keys like every other section, in a fresh interpreter that
    then has not imported the meshing code (partitioned.geometry: gmsh,
    DOLFINx), for a good config as for a bad one."""
    import json
    import subprocess
    import sys
    code = ("import json, sys\n"
            "from partitioned.config import ConfigError, load_config\n"
            "cfg = load_config(raw={'geometry': {'generator': 'spinal_canal'}})\n"
            "assert cfg['geometry']['dimensions']['cord_gap'] == 0.01\n"
            "try:\n"
            f"    load_config(raw={{'geometry': {raw!r}}})\n"
            "    message = None\n"
            "except ConfigError as exc:\n"
            "    message = str(exc)\n"
            "print(json.dumps([message, sorted(m for m in sys.modules if m.split('.')[0] in "
            "('gmsh', 'dolfinx') or m.startswith('partitioned.geometry'))]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).parent.parent, check=True).stdout
    got, loaded = json.loads(out.splitlines()[-1])
    assert got is not None and message in got and "\n" not in got
    assert loaded == []


def test_cli_reports_config_errors_without_a_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[time]\ndt = -1\n")
    assert main(["check", str(bad)]) == 2
    assert "time.dt = -1.0 s must be > 0" in capsys.readouterr().err
    assert main(["check", str(tmp_path / "missing.toml")]) == 2


@pytest.mark.fem
def test_mesh_command_writes_mesh_picture_and_report(tmp_path, capsys):
    cfg = tmp_path / "segment.toml"
    cfg.write_text('[geometry]\ngenerator = "spinal_canal"\nrefinement = -1\n')
    assert main(["mesh", str(cfg), "--output", str(tmp_path / "mesh")]) == 0
    out = capsys.readouterr().out
    assert "spinal_sas" in out and "sigma_spinal" in out and "dura" in out
    for f in ("mesh.xdmf", "mesh.png", "report.txt", "report.json"):
        assert (tmp_path / "mesh" / f).exists(), f


@pytest.mark.parametrize("acceleration", ["constant", "aitken", "iqn-ils", "iqn-imvj", "interface-newton"])
def test_scene_description_names_every_acceleration(acceleration):
    """``partitioned run`` prints the scene first: it must work for every
    acceleration type (each has its own keys; interface Newton has no omega)
    and say which transmission each interface uses."""
    from partitioned.config import ACCELERATION_SCHEMA
    cfg = load_config("configs/cns.toml", ["solver.kind=partitioned",
                                           f"solver.acceleration.type={acceleration}",
                                           "solver.transmission.sigma=robin"])
    line = next(l for l in Scene.from_config(cfg).describe().splitlines() if "solver   :" in l)
    assert acceleration in line and "Sigma robin" in line and "Gamma^d dirichlet-neumann" in line
    for key in ACCELERATION_SCHEMA[acceleration]:
        assert key in line
