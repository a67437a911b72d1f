"""Service settings: one object, from the command line or ``FDI_*`` environment variables."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

from .monitor import MonitorConfig
from .zenoh_config import DEFAULT_ENDPOINT


class Settings(BaseSettings):
    """Settings of ``fdi-service`` (environment prefix ``FDI_``)."""

    model_config = SettingsConfigDict(env_prefix="FDI_", extra="forbid")

    fleet: str = Field("default", description="Fleet to monitor; '*' for every fleet")
    zenoh_listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    zenoh_connect: list[str] = Field(default_factory=list)
    zenoh_config: Path | None = Field(None, description="Zenoh JSON5 configuration file")
    http_host: str = "127.0.0.1"
    http_port: int = Field(8000, ge=0, le=65535)
    db: Path = Path("data/fdi.sqlite")
    alpha: float = Field(0.01, gt=0, lt=0.5)
    window: int = Field(2000, ge=50)
    stride: int | None = Field(None, ge=1, description="None = tumbling windows")
    channels: tuple[str, ...] = ("x", "y", "psi")
    bank_channels: tuple[str, ...] = ("x", "y", "psi")
    bank_target: Literal["output", "measurement"] = "measurement"
    ar_basis: Literal["increments", "levels"] = "increments"
    calibration_steps: int = Field(1500, ge=50)
    calibration_start: int | None = Field(None, ge=0)
    warmup: int = Field(300, ge=0)
    target: Literal["F", "Z"] = "Z"
    frame: Literal["body", "earth"] = "body"
    lag_depth: int | None = Field(None, ge=0)
    fused_alarm: bool = False
    fused_validation_steps: int = Field(
        2000, ge=0, description="Validation period of the fused test after the reference [steps]"
    )
    fused_learning_steps: int = Field(
        8000,
        ge=0,
        description="Steps after the reference whose alarm-free windows refine the fused "
        "test's variance factor [steps]",
    )
    fused_min_rule_share: float = Field(
        0.1,
        ge=0,
        lt=1,
        description="Least share of the reference's information on a rule for the fused "
        "tests of a window to cover it [-]",
    )
    fused_null: Literal["chi2", "empirical"] = Field(
        "empirical",
        description="Null of the fused global test once validated: 'chi2' (scaled by the "
        "variance factor) or 'empirical' (learned from the validation and learning windows)",
    )
    fused_null_dof: float = Field(
        6.0, ge=1, description="Cap on the dof of the empirical null's Student t [-]"
    )
    fused_test: bool = Field(True, description="The fused TS-ARMAX tests (off: large grids)")
    reference_samples: int = Field(40_000, ge=1_000, description="Most reference samples")
    physical: bool = False
    physical_levels: Literal["power", "uniform"] = Field(
        "power", description="How the physical test's alpha is split over its tests"
    )
    physical_design: float = Field(
        0.005, gt=0, lt=1, description="Relative change the 'power' levels are tuned for"
    )
    physical_contrast: bool = Field(
        True, description="Test each filter against the filters sharing its ships"
    )
    queue_size: int = Field(10_000, ge=10, description="Ingest queue bound [messages]")
    queue_mb: float = Field(64.0, gt=0, description="Ingest queue bound [MiB of payload]")
    queue_wait: float = Field(
        5.0, ge=0, description="How long a message waits for room in a full queue [s]"
    )
    log_level: str = "INFO"
    log_format: Literal["text", "json"] = "text"
    api_token: SecretStr | None = Field(
        None,
        description="Bearer token of the mutating endpoints; unset: read from token_file, "
        "or generated there (and printed once)",
    )
    token_file: Path | None = Field(
        None, description="Where a generated token is kept (default: beside the database)"
    )
    protect_reads: bool = Field(False, description="Reads need the token too")
    durable: bool = Field(False, description="SQLite synchronous=FULL (survives power loss)")

    def monitor_config(self) -> MonitorConfig:
        """The method's options among these settings (same names as MonitorConfig's)."""
        names = {f.name for f in dataclasses.fields(MonitorConfig)} & set(type(self).model_fields)
        return MonitorConfig(**{n: getattr(self, n) for n in names})
