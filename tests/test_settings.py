"""One source of options: every option reads its flag, else its FDI_* variable, else its default."""

from __future__ import annotations

import json
import tempfile
import typing
from pathlib import Path

import pytest

from fdi_service.__main__ import parser, settings_from_args
from fdi_service.monitor import MonitorConfig
from fdi_service.options import OptionSpec, ServiceOptions, option_specs

SPECS = [*option_specs(ServiceOptions), *option_specs(MonitorConfig)]


def _other(spec: OptionSpec, second: bool = False) -> object:
    """A valid value other than the default (another one with ``second``)."""
    if spec.choices is not None:
        rest = [c for c in spec.choices if c != spec.default]
        return rest[0]
    special: dict[str, tuple[object, object]] = {
        "stride": (500, 250),  # must divide the window
        "channels": (("x", "y"), ("y", "psi")),
        "bank_channels": (("x", "psi"), ("y",)),
        "log_level": ("DEBUG", "WARNING"),
        "fleet": ("ferries", "tugs"),
        "shard": ("0/2", "1/2"),
    }
    if spec.name in special:
        return special[spec.name][second]
    t = [a for a in typing.get_args(spec.type) if a is not type(None)] or [spec.type]
    kind = t[0]
    if kind is bool:
        return not spec.default
    if kind is Path:
        return Path(f"/tmp/opt-{spec.name}-{int(second)}")
    base = spec.default if spec.default is not None else spec.bounds.get("ge", 1)
    if kind is int:
        return int(base) + (2 if second else 1) + int(spec.bounds.get("ge", 0))
    hi = spec.bounds.get("lt", spec.bounds.get("le", 1e9))
    lo = spec.bounds.get("gt", spec.bounds.get("ge", 0.0))
    if hi < 1e9:
        return lo + (hi - lo) * (0.3 if second else 0.2)
    return float(base) * (3 if second else 2)


def _env(v: object) -> str:
    if isinstance(v, tuple):
        return json.dumps(list(v))
    return str(v).lower() if isinstance(v, bool) else str(v)


def _flag(spec: OptionSpec, v: object) -> list[str]:
    dashed = "--" + spec.name.replace("_", "-")
    if isinstance(v, bool):
        return [dashed if v else "--no-" + spec.name.replace("_", "-")]
    return [dashed, ",".join(v) if isinstance(v, tuple) else str(v)]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    for spec in SPECS:
        monkeypatch.delenv(f"FDI_{spec.name.upper()}", raising=False)
    for name in ("HTTP_PORT", "HTTP_HOST", "ZENOH_LISTEN", "ZENOH_CONNECT", "ZENOH_CONFIG"):
        monkeypatch.delenv(f"FDI_{name}", raising=False)


#: options whose other values need another option too
#: a deployment's key, for the options that make a shard or an aggregator
KEY = Path(tempfile.gettempdir()) / "fdi-test-settings-cluster.key"
KEY.write_text("a key of the settings test, 32 bytes\n")
NEEDS = {
    "ar_basis": {"FDI_FRAME": "earth"},
    "shard": {"FDI_CLUSTER_KEY_FILE": str(KEY)},
    "aggregate": {"FDI_CLUSTER_KEY_FILE": str(KEY)},
}


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
def test_default_environment_and_flag_in_that_order(spec, monkeypatch):
    assert getattr(settings_from_args([]), spec.name) == spec.default
    for k, v in NEEDS.get(spec.name, {}).items():
        monkeypatch.setenv(k, v)
    env_value = _other(spec)
    monkeypatch.setenv(f"FDI_{spec.name.upper()}", _env(env_value))
    assert getattr(settings_from_args([]), spec.name) == env_value
    if not spec.flag:
        return
    if isinstance(spec.default, bool):
        # a boolean flag sets the value its name says: give it against the default in the
        # environment
        monkeypatch.setenv(f"FDI_{spec.name.upper()}", _env(spec.default))
        assert getattr(settings_from_args([]), spec.name) == spec.default
        flag_value: object = not spec.default
    else:
        flag_value = _other(spec, second=True)
        if flag_value == env_value:
            flag_value = spec.default
    got = getattr(settings_from_args(_flag(spec, flag_value)), spec.name)
    assert got == flag_value


def test_every_option_has_its_flag_or_says_why_not():
    flags = {a.dest for a in parser()._actions}
    assert {s.name for s in SPECS if s.flag} <= flags
    assert {s.name for s in SPECS if not s.flag} == {"max_lag", "max_delay_steps"}


def test_http_address_from_environment_and_flag(monkeypatch):
    assert settings_from_args([]).http_port == 8000
    monkeypatch.setenv("FDI_HTTP_PORT", "8123")
    assert settings_from_args([]).http_port == 8123
    s = settings_from_args(["--http", "127.0.0.2:9000"])
    assert (s.http_host, s.http_port) == ("127.0.0.2", 9000)


def test_environment_alpha_reaches_the_monitor(monkeypatch):
    monkeypatch.setenv("FDI_ALPHA", "0.05")
    assert settings_from_args([]).monitor_config().alpha == 0.05


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--alpha", "0.7"], "alpha"),
        (["--ar-basis", "levels"], "ar_basis"),
        (["--window", "1000", "--stride", "300"], "stride"),
        (["--channels", "x,q"], "channels"),
    ],
)
def test_bad_options_are_refused_naming_the_option(argv, field, capsys):
    with pytest.raises(SystemExit):
        settings_from_args(argv)
    assert field.replace("_", "-") in capsys.readouterr().err.replace("_", "-")


def test_out_of_range_environment_is_refused(monkeypatch, capsys):
    monkeypatch.setenv("FDI_WINDOW", "10")
    with pytest.raises(SystemExit):
        settings_from_args([])
    assert "window" in capsys.readouterr().err
