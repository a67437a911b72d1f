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


#: the service's heavy scipy parts it does without (issue 7: some 40 MB of resident set for
#: scipy.stats, more with scipy.signal); fdi_service.core.quantiles has what it needed of them
_HEAVY = ("scipy.stats", "scipy.signal")


def _imported_names(path: Path) -> set[str]:
    """Every module or ``module.name`` a file imports, ``from a import b`` as ``a.b``."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_service_does_not_import_scipy_stats():
    """No module of the service imports them, at its top or in a function."""
    heavy = {
        str(path.relative_to(ROOT)): names
        for path in sorted((ROOT / "fdi_service").rglob("*.py"))
        if (names := sorted(n for n in _imported_names(path) if n.startswith(_HEAVY)))
    }
    assert not heavy, heavy


def test_service_start_leaves_out_scipy_stats():
    """What ``fdi-service`` imports at start loads neither, through a library either."""
    code = (
        "import sys, fdi_service.__main__; "
        f"bad = [m for m in {_HEAVY!r} if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
