"""The import graph the architecture promises (docs/architecture.md): data
flow config -> scene -> subsolvers -> coupler -> outputs means

* ``foundation`` (the bottom layer) imports none of the other packages;
* ``subsolvers`` and ``couplers`` never import ``partitioned``;
* ``couplers`` know nothing about FEM: no DOLFINx, UFL or subsolvers.

Read from the source (``ast``), including imports inside functions, so a
lazy import cannot hide an upward dependency."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "foundation": {"partitioned", "subsolvers", "couplers"},
    "subsolvers": {"partitioned", "couplers"},
    "couplers": {"partitioned", "subsolvers", "dolfinx", "ufl", "basix", "foundation"},
}


def imported_packages(path: Path) -> set:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_upward_imports(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"{package}/ has no modules"
    bad = {str(f.relative_to(ROOT)): sorted(imported_packages(f) & FORBIDDEN[package])
           for f in files}
    bad = {f: p for f, p in bad.items() if p}
    assert not bad, f"{package}/ imports what it must not: {bad}"


def test_checker_sees_lazy_imports(tmp_path):
    """The check itself: an import inside a function counts."""
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from partitioned.links import LINKS\n")
    assert "partitioned" in imported_packages(f)


def test_one_table_of_field_kinds():
    """Every interface field has a kind, and every table keyed by kind (the
    config's convergence floors, the stability probes) covers exactly the
    kinds of :mod:`foundation.interface_fields`."""
    from foundation.interface_fields import FIELD_KIND, KIND_UNIT
    from partitioned.config import ABSOLUTE_TOLERANCE_DEFAULTS
    from partitioned.links import LINKS, ROBIN_LINKS
    from partitioned.stability import PROBE_SIZE
    fields = {link[0] for link in LINKS} | {r[0] for r in ROBIN_LINKS.values()} \
        | {"absorption_pressure", "absorption_rate"}
    assert fields == set(FIELD_KIND)
    assert set(FIELD_KIND.values()) == set(KIND_UNIT)
    assert set(ABSOLUTE_TOLERANCE_DEFAULTS) == set(KIND_UNIT) == set(PROBE_SIZE)
