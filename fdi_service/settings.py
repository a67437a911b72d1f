"""Service settings: one object, from the command line, ``FDI_*`` environment variables or the
defaults (in that order of precedence).

Its fields are derived from the two sources of options (:mod:`fdi_service.options`):
:class:`~fdi_service.options.ServiceOptions` and
:class:`~fdi_service.monitor.MonitorConfig` -- same names, defaults, bounds and help -- plus
the Zenoh endpoints, the HTTP address and the API token, which have flags of their own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from .monitor import MonitorConfig
from .options import ServiceOptions, option_specs
from .zenoh_config import DEFAULT_ENDPOINT

__all__ = ["Settings", "SettingsBase"]


class SettingsBase(BaseSettings):
    """The settings that are not options of :mod:`fdi_service.options`, and the views of the
    options as the service's parts take them."""

    model_config = SettingsConfigDict(env_prefix="FDI_", extra="forbid")

    zenoh_listen: list[str] = Field(
        default_factory=lambda: [DEFAULT_ENDPOINT], description="Zenoh endpoints to listen on"
    )
    zenoh_connect: list[str] = Field(
        default_factory=list, description="Zenoh endpoints to connect to"
    )
    zenoh_config: Path | None = Field(None, description="Zenoh JSON5 configuration file")
    http_host: str = Field("127.0.0.1", description="HTTP bind address")
    http_port: int = Field(8000, ge=0, le=65535, description="HTTP port")
    api_token: SecretStr | None = Field(
        None,
        description="Bearer token of the mutating endpoints; unset: read from token_file, "
        "or generated there (and printed once)",
    )
    api_read_token: SecretStr | None = Field(
        None,
        description="A second bearer token that reads accept (with protect_reads) and writes "
        "do not: for dashboards and monitoring",
    )

    @model_validator(mode="after")
    def _config_file_endpoints(self) -> SettingsBase:
        # a Zenoh configuration file brings its own endpoints unless some are given
        given = self.model_fields_set & {"zenoh_listen", "zenoh_connect"}
        if self.zenoh_config is not None and not given:
            self.zenoh_listen = []
        return self

    def monitor_config(self) -> MonitorConfig:
        """The method's options among these settings (ValueError if they contradict)."""
        return MonitorConfig(**_values(self, MonitorConfig))

    def service_options(self) -> ServiceOptions:
        """The service's own options among these settings."""
        return ServiceOptions(**_values(self, ServiceOptions))


def _values(settings: SettingsBase, cls: type) -> dict[str, Any]:
    return {s.name: getattr(settings, s.name) for s in option_specs(cls)}


def _fields(cls: type) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for s in option_specs(cls):
        bounds: dict[str, Any] = s.bounds
        out[s.name] = (s.type, Field(s.default, description=s.description, **bounds))
    return out


def _settings_class() -> type[SettingsBase]:
    from pydantic import create_model

    model: type[SettingsBase] = create_model(
        "Settings",
        __base__=SettingsBase,
        __doc__="Settings of ``fdi-service`` (environment prefix ``FDI_``).",
        __module__=__name__,
        **_fields(ServiceOptions),
        **_fields(MonitorConfig),
    )
    return model


#: the settings class: SettingsBase with a field per option of ServiceOptions and MonitorConfig
Settings = _settings_class()
