"""``GET`` / ``PUT /fleets/{fleet}/config``: the method options in force, and their change."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from ..core.surrogate import channel_indices
from ..monitor import MonitorConfig
from ..options import option_specs
from ..schema import ConfigView
from .deps import Auth, FleetPath, Runtime, unprocessable, view_of

__all__ = ["ConfigUpdate", "router", "updated"]

Channel = Literal["x", "y", "psi"]


def config_view(fleet: str, cfg: MonitorConfig, recalibrating: bool = False) -> ConfigView:
    return ConfigView(
        fleet=fleet,
        config=cfg.as_dict(),
        lag_policy="data" if cfg.lag_depth is None else "fixed",
        recalibrating=recalibrating,
    )


def router(auth: Auth) -> APIRouter:
    r = APIRouter(prefix="/api/v1/fleets/{fleet}/config")

    @r.get("", response_model=ConfigView, dependencies=[auth.read])
    def get_config(rt: Runtime, fleet: FleetPath) -> ConfigView:
        return config_view(fleet, view_of(rt, fleet).config)

    @r.put("", response_model=ConfigView, dependencies=[auth.write])
    def put_config(rt: Runtime, fleet: FleetPath, body: ConfigUpdate) -> ConfigView:  # type: ignore[valid-type]
        view_of(rt, fleet)
        try:
            cfg, recal = rt.reconfigure(fleet, lambda old: updated(old, body))
        except KeyError:
            raise HTTPException(404, f"unknown fleet {fleet!r}") from None
        return config_view(fleet, cfg, recal)

    return r


def _config_update() -> type[BaseModel]:
    """``ConfigUpdate``: one optional field per live option of MonitorConfig (its help,
    unit and bounds), and ``lag_policy``."""
    fields: dict[str, Any] = {}
    for spec in option_specs(MonitorConfig):
        if not spec.live:
            continue
        kind: Any = spec.type
        extra: dict[str, Any] = dict(spec.bounds)
        text = spec.description
        if spec.name in ("channels", "bank_channels"):
            kind, extra["min_length"] = list[Channel], 1
        if spec.name == "stride":
            extra["ge"], text = 0, text + " (0: tumbling)"
        fields[spec.name] = (kind | None, Field(None, description=text, **extra))
    fields["lag_policy"] = (
        Literal["data", "fixed"] | None,
        Field(None, description="data: choose I from the reference; fixed: use lag_depth"),
    )
    model: type[BaseModel] = create_model(
        "ConfigUpdate", __base__=_ConfigUpdateBase, __module__=__name__, **fields
    )
    return model


class _ConfigUpdateBase(BaseModel):
    """Options to change; those left out keep their values."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"alpha": 0.005},
                {"window": 1000, "stride": 250, "target": "Z", "lag_policy": "data"},
                {"lag_policy": "fixed", "lag_depth": 30},
            ]
        },
    )

    @model_validator(mode="after")
    def _consistent(self) -> _ConfigUpdateBase:
        policy, depth = getattr(self, "lag_policy", None), getattr(self, "lag_depth", None)
        if policy == "fixed" and depth is None:
            raise ValueError("lag_depth: lag_policy 'fixed' needs a lag_depth")
        if policy == "data" and depth is not None:
            raise ValueError("lag_depth: lag_policy 'data' chooses it; leave lag_depth out")
        return self


#: the body of PUT /fleets/{fleet}/config, derived from MonitorConfig's live options
ConfigUpdate = _config_update()


def updated(cfg: MonitorConfig, body: BaseModel) -> MonitorConfig:
    """``cfg`` with the options of ``body``; 422 naming the field when they do not fit."""
    ch: dict[str, Any] = {}
    for spec in option_specs(MonitorConfig):
        v = getattr(body, spec.name, None) if spec.live else None
        if v is None or spec.name == "lag_depth":
            continue
        if spec.name in ("channels", "bank_channels"):
            v = tuple(dict.fromkeys(v))
            channel_indices(v)
        ch[spec.name] = (v or None) if spec.name == "stride" else v
    policy = getattr(body, "lag_policy", None)
    if policy == "data":
        ch["lag_depth"] = None
    elif getattr(body, "lag_depth", None) is not None:
        ch["lag_depth"] = body.lag_depth  # type: ignore[attr-defined]
    try:
        return dataclasses.replace(cfg, **ch)
    except ValueError as exc:  # MonitorConfig names the option first: "name: why" / "name must"
        field = str(exc).split(":")[0].split(" ")[0]
        raise unprocessable(field, str(exc)) from None
