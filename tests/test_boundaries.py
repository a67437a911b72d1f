"""Layering, checked on the source: the numerical core is pure, the wire contract stands alone."""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = "." * node.level + (node.module or "")
            out.add(base)
    return out


@pytest.mark.parametrize("path", sorted((ROOT / "fdi_service" / "core").glob("*.py")), ids=str)
def test_core_is_pure(path):
    for name in _imports(path):
        top = name.split(".")[0]
        assert (
            name.startswith(".")
            or top in {"numpy", "scipy", "__future__"}
            or (top in sys.stdlib_module_names and top not in {"sqlite3", "socket", "asyncio"})
        ), f"{path.name} imports {name}"


def test_schema_imports_nothing_of_ours():
    for name in _imports(ROOT / "fdi_service" / "schema.py"):
        assert not name.startswith((".", "fdi_service", "vessel_sim", "clients")), name


@pytest.mark.parametrize("package", ["vessel_sim", "clients"])
def test_simulator_and_clients_use_only_the_contract(package):
    allowed = {"fdi_service.schema", "fdi_service.zenoh_config"}
    for path in (ROOT / package).rglob("*.py"):
        for name in _imports(path):
            if name.startswith("fdi_service"):
                assert name in allowed, f"{path} imports {name}"
