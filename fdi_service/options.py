"""Options written once: default, bounds, unit, help and flag of every option of the service.

An option is a dataclass field made with :func:`option`; its :class:`OptionSpec` lives in the
field's metadata. :class:`fdi_service.monitor.MonitorConfig` (the method's options, by family)
and :class:`ServiceOptions` (transport, storage, queue, logging, security) are the two sources;
everything else is derived from them:

- ``Settings`` (pydantic-settings, ``FDI_*`` environment variables): :mod:`fdi_service.settings`;
- the ``fdi-service`` flags (``--alpha``, ``--no-fused-test`` ...): :func:`add_arguments`;
- ``ConfigUpdate``, the body of ``PUT /fleets/{fleet}/config``: the options marked ``live``.

Precedence: a flag given on the command line > an ``FDI_*`` environment variable > the default.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "OptionSpec",
    "ServiceOptions",
    "add_arguments",
    "check_bounds",
    "option",
    "option_specs",
]

#: option families, in the order the help lists them
FAMILIES = ("window", "fused", "bank", "tuning", "physical", "service")


@dataclass(frozen=True)
class OptionSpec:
    """What is written once of an option (see :func:`option`)."""

    name: str
    type: Any  # the field's resolved annotation
    default: Any
    help: str
    unit: str
    family: str
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    live: bool = False
    flag: bool = True
    parse: Callable[[str], Any] | None = None

    @property
    def choices(self) -> tuple[Any, ...] | None:
        """The values of a Literal option."""
        t = _strip_none(self.type)
        return typing.get_args(t) if typing.get_origin(t) is Literal else None

    @property
    def bounds(self) -> dict[str, float]:
        """The bounds as pydantic's Field keywords."""
        b = {"ge": self.ge, "gt": self.gt, "le": self.le, "lt": self.lt}
        return {k: v for k, v in b.items() if v is not None}

    @property
    def description(self) -> str:
        """Help with the unit, as the API schema and the docs show it."""
        return f"{self.help} [{self.unit}]" if self.unit else self.help


def option(
    default: Any,
    help: str,
    *,
    family: str,
    unit: str = "",
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    live: bool = False,
    flag: bool = True,
    parse: Callable[[str], Any] | None = None,
) -> Any:
    """A dataclass field that is an option.

    Parameters
    ----------
    default
        The default value (immutable: tuples, not lists).
    help : str
        One line for ``--help``, the API schema and the docs.
    family : str
        One of :data:`FAMILIES`.
    unit : str
        Unit, shown in brackets ("steps", "s", "-").
    ge, gt, le, lt : float, optional
        Bounds (None values pass).
    live : bool
        Changeable on a running service (``PUT /fleets/{fleet}/config``).
    flag : bool
        Whether ``fdi-service`` has a flag for it (``--name-with-dashes``; booleans that
        default to True get ``--no-name``).
    parse : callable, optional
        How a flag's text becomes the value (default: the field's type).
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown option family {family!r}")
    meta = dict(
        help=help,
        unit=unit,
        family=family,
        ge=ge,
        gt=gt,
        le=le,
        lt=lt,
        live=live,
        flag=flag,
        parse=parse,
    )
    return field(default=default, metadata={"option": meta})


def option_specs(cls: type) -> Iterator[OptionSpec]:
    """The options of dataclass ``cls``, in declaration order."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = f.metadata.get("option")
        if meta is not None:
            yield OptionSpec(name=f.name, type=hints[f.name], default=f.default, **meta)


def check_bounds(obj: Any) -> None:
    """Raise ValueError naming the first option of dataclass ``obj`` out of its bounds or
    choices."""
    for spec in option_specs(type(obj)):
        v = getattr(obj, spec.name)
        if v is None or isinstance(v, bool):
            continue
        if spec.choices is not None and v not in spec.choices:
            raise ValueError(f"{spec.name} must be one of {list(spec.choices)}, got {v!r}")
        if not isinstance(v, int | float):
            continue
        b = spec.bounds
        if ("ge" in b and not v >= b["ge"]) or ("gt" in b and not v > b["gt"]):
            low = f">= {b['ge']}" if "ge" in b else f"> {b['gt']}"
            raise ValueError(f"{spec.name} must be {low}, got {v}")
        if ("le" in b and not v <= b["le"]) or ("lt" in b and not v < b["lt"]):
            high = f"<= {b['le']}" if "le" in b else f"< {b['lt']}"
            raise ValueError(f"{spec.name} must be {high}, got {v}")


def _strip_none(t: Any) -> Any:
    args = typing.get_args(t)
    if type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0] if len(rest) == 1 else t
    return t


def _parser(spec: OptionSpec) -> Callable[[str], Any]:
    if spec.parse is not None:
        return spec.parse
    t = _strip_none(spec.type)
    if t in (int, float, str, Path):
        return t
    return str


def add_arguments(p: argparse.ArgumentParser, cls: type) -> None:
    """Add a flag for every option of ``cls`` with ``flag``, grouped by family.

    Every flag defaults to ``argparse.SUPPRESS``: an option not given on the command line is
    absent from the parsed namespace, so that the ``FDI_*`` environment or the default holds.
    """
    groups: dict[str, argparse._ArgumentGroup] = {}
    for spec in option_specs(cls):
        if not spec.flag:
            continue
        g = groups.get(spec.family)
        if g is None:
            g = groups[spec.family] = p.add_argument_group(f"{spec.family} options")
        dashed = spec.name.replace("_", "-")
        default = "" if spec.default is None else f" (default {_shown(spec.default)})"
        text = f"{spec.description}{default}".replace("%", "%%")
        if _strip_none(spec.type) is bool:
            if spec.default:
                g.add_argument(
                    f"--no-{dashed}",
                    dest=spec.name,
                    action="store_false",
                    default=argparse.SUPPRESS,
                    help=f"turn off: {text}",
                )
            else:
                g.add_argument(
                    f"--{dashed}",
                    dest=spec.name,
                    action="store_true",
                    default=argparse.SUPPRESS,
                    help=text,
                )
            continue
        g.add_argument(
            f"--{dashed}",
            dest=spec.name,
            type=_parser(spec),
            choices=spec.choices,
            default=argparse.SUPPRESS,
            help=text,
        )


def _shown(v: Any) -> str:
    return ",".join(map(str, v)) if isinstance(v, tuple) else str(v)


@dataclass(frozen=True)
class ServiceOptions:
    """The service's own options (transport, storage, queue, logging, security).

    The Zenoh endpoints and the HTTP address have flags of their own (``--zenoh-listen``,
    ``--zenoh-connect``, ``--zenoh-config``, ``--http HOST:PORT``) and settings
    ``zenoh_listen``, ``zenoh_connect``, ``zenoh_config``, ``http_host``, ``http_port``.
    """

    fleet: str = option("default", "fleet to monitor ('*' = every fleet)", family="service")
    db: Path = option(Path("data/fdi.sqlite"), "SQLite file of the reports", family="service")
    http_max_connections: int = option(
        256,
        "most HTTP connections held at once; a connection beyond it is closed on accept "
        "(lowered to the descriptor limit, ulimit -n, less 64)",
        ge=1,
        family="service",
    )
    http_header_timeout: float = option(
        10.0,
        "how long a client may take to send a request's headers before the connection is closed",
        unit="s",
        gt=0,
        family="service",
    )
    http_keep_alive: float = option(
        5.0,
        "how long an idle kept-alive HTTP connection stays open",
        unit="s",
        ge=1,
        family="service",
    )
    max_fleets: int = option(
        64,
        "most fleets known at once with --fleet '*' (monitored or waiting for their "
        "descriptors); messages of further fleets are dropped, counted as too_many_fleets",
        ge=1,
        family="service",
    )
    queue_size: int = option(10_000, "ingest queue bound", unit="messages", ge=10, family="service")
    queue_mb: float = option(
        64.0,
        "ingest queue bound in payload; beyond either bound the publisher is held back, then "
        "messages are dropped (counted as overload)",
        unit="MiB",
        gt=0,
        family="service",
    )
    queue_wait: float = option(
        5.0,
        "how long a message may wait for room in a full queue before it is dropped",
        unit="s",
        ge=0,
        family="service",
    )
    log_level: str = option("INFO", "log level (DEBUG, INFO, WARNING, ERROR)", family="service")
    log_format: Literal["text", "json"] = option(
        "text", "log format; json: one JSON object per record", family="service"
    )
    token_file: Path | None = option(
        None,
        "file of the API token (default: api-token beside --db; generated if missing; "
        "FDI_API_TOKEN overrides)",
        family="service",
    )
    protect_reads: bool = option(
        False,
        "require the bearer token for reads too (mutations always need it)",
        family="service",
    )
    db_max_mb: float | None = option(
        None,
        "bound of the database file (unset: none); beyond it writes wait in memory as on "
        "a full disk",
        unit="MiB",
        gt=0,
        family="service",
    )
    store_queue: int = option(
        10_000,
        "writes kept in memory while the database refuses them; beyond it (or --store-"
        "queue-mb) the oldest reports are dropped, counted as lost",
        unit="writes",
        ge=1,
        family="service",
    )
    store_queue_mb: float = option(
        64.0, "byte bound of those writes", unit="MiB", gt=0, family="service"
    )
    durable: bool = option(
        False,
        "SQLite synchronous=FULL: reports survive power loss, not only kill -9",
        family="service",
    )
    shard: str | None = option(
        None,
        "be shard K of N (K/N, e.g. 0/2): take the ships whose hash falls on it and hand "
        "their sums per block to the aggregator (the Deployment page)",
        family="service",
    )
    aggregate: bool = option(
        False,
        "aggregate the sums of --shards shards: calibrate, test, store, serve; a second "
        "aggregator on the same traffic is a hot standby",
        family="service",
    )
    shards: int = option(1, "the shards an aggregator joins", ge=1, le=1024, family="service")
    partial_steps: int = option(
        10,
        "steps per block of partial sums (an aggregator's; its shards take it with the "
        "calibration); a sharded window closes on a block's end",
        unit="steps",
        ge=1,
        family="service",
    )
    cluster_key_file: Path | None = option(
        None,
        "file of the key the processes of a sharded deployment share (the calibration the "
        "aggregator hands out is signed with it); needed with --shard and --aggregate",
        family="service",
    )
