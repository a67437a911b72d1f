"""Layering, checked on the source: the numerical core is pure (numpy, scipy and the standard
library, which import-linter's forbidden contracts cannot say), and the import-linter contracts
of pyproject.toml hold."""

import ast
import importlib
import subprocess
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


def test_layer_contracts_hold():
    """The import-linter contracts of pyproject.toml (the layers between core, contract,
    model kinds, service, simulator and clients), run as ``make lint`` runs them."""
    exe = Path(sys.executable).with_name("lint-imports")
    out = subprocess.run([str(exe)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "0 broken" in out.stdout


@pytest.mark.parametrize("package", ["fdi_service", "vessel_sim", "clients"])
def test_public_surface_resolves(package):
    """Every name of a package's ``__all__`` is there (imported on first use)."""
    mod = importlib.import_module(package)
    for name in mod.__all__:
        assert getattr(mod, name) is not None, name


def test_the_contract_does_not_pull_the_service():
    """A client's ``import fdi_service.schema`` loads neither the monitor nor FastAPI."""
    code = (
        "import sys, fdi_service.schema; "
        "bad = [m for m in ('fdi_service.monitor', 'fastapi', 'scipy') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
