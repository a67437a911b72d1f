"""Typed clients of the fleet-fdi HTTP API over httpx: :class:`FdiClient` (blocking) and
:class:`AsyncFdiClient` (asyncio), returning the schema models of ``fdi_service.schema``.

Both retry a request whose connection failed (``retries``, httpx's transport retries), send
the bearer token, and map errors to exceptions: :class:`NotFound` (404),
:class:`Unauthorized` (401), :class:`Invalid` (422, with the fields named),
:class:`ApiError` (any other status), :class:`Unreachable` (no connection).

    with FdiClient("http://127.0.0.1:8000", token=read_token()) as c:
        for f in c.filters("default", status="faulty"):
            print(f.filter_id, f.bank)
        c.set_config("default", alpha=0.005)
"""

from __future__ import annotations

import json
import os
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

import httpx
from pydantic import TypeAdapter

from fdi_service.schema import (
    AlarmEvent,
    CalibrateAccepted,
    CalibrationInfo,
    ConfigView,
    Diagnosis,
    FilterHealth,
    FilterHistory,
    FleetInfo,
    FleetNotice,
    Health,
    StatusChange,
    Tracks,
    Transition,
)

DEFAULT_API = "http://127.0.0.1:8000"
DEFAULT_TOKEN_FILE = Path("data/api-token")
T = TypeVar("T")


class FdiError(RuntimeError):
    """Any failure of a client call."""


class Unreachable(FdiError):
    """No connection to the service (after the retries)."""


class ApiError(FdiError):
    """The API answered with an error status; ``status`` and ``detail`` say which."""

    def __init__(self, status: int, detail: Any) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


class NotFound(ApiError):
    """404: unknown fleet or filter, or nothing there yet (a fleet still calibrating)."""


class Unauthorized(ApiError):
    """401: the call needs a (valid) bearer token."""


class Invalid(ApiError):
    """422: invalid parameters; ``fields`` names them (e.g. ``body.stride``)."""

    @property
    def fields(self) -> list[str]:
        if not isinstance(self.detail, list):
            return []
        return [".".join(map(str, d.get("loc", []))) for d in self.detail]


def read_token(path: str | Path | None = None) -> str | None:
    """The API token: ``FDI_API_TOKEN``, else the token file (default ``data/api-token``)."""
    env = os.environ.get("FDI_API_TOKEN")
    if env:
        return env
    p = Path(path) if path is not None else DEFAULT_TOKEN_FILE
    return p.read_text().strip() or None if p.is_file() else None


def parse_metrics(text: str) -> dict[str, float]:
    """``/metrics`` text (Prometheus exposition format) as {sample name with labels: value},
    e.g. ``out['fdi_ingest_dropped_total{reason="overload"}']``."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = float(value)
    return out


def _raise_for(r: httpx.Response) -> None:
    if r.status_code < 400:
        return
    try:
        detail = r.json().get("detail")
    except (ValueError, AttributeError):
        detail = r.text
    cls = {404: NotFound, 401: Unauthorized, 422: Invalid}.get(r.status_code, ApiError)
    raise cls(r.status_code, detail)


@dataclass(frozen=True)
class ServiceEvent:
    """One server-sent event: its id, kind (``window``, ``status``, ``alarm``, ``notice``)
    and data; ``model`` is the data as its schema model where there is one."""

    id: int
    kind: str
    data: dict[str, Any]

    @property
    def model(self) -> StatusChange | AlarmEvent | FleetNotice | dict[str, Any]:
        if self.kind == "status":
            return StatusChange.model_validate(self.data)
        if self.kind == "alarm":
            return AlarmEvent.model_validate(self.data)
        if self.kind == "notice":
            return FleetNotice.model_validate(self.data)
        return self.data


@dataclass
class _SseParser:
    """Lines of a text/event-stream in, events out."""

    fields: dict[str, str] = field(default_factory=dict)

    def feed(self, line: str) -> ServiceEvent | None:
        if line == "":
            f, self.fields = self.fields, {}
            if "data" in f and "event" in f:
                return ServiceEvent(int(f.get("id", "0")), f["event"], json.loads(f["data"]))
            return None
        if not line.startswith(":"):
            k, _, v = line.partition(":")
            self.fields[k] = v[1:] if v.startswith(" ") else v
        return None


@dataclass(frozen=True)
class _Call(Generic[T]):
    """One request and how to read its answer (shared by the sync and async clients)."""

    method: str
    path: str
    parse: Callable[[Any], T]
    params: dict[str, Any] = field(default_factory=dict)
    body: Any = None

    def kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = {"params": {k: v for k, v in self.params.items() if v is not None}}
        if self.body is not None:
            kw["json"] = self.body
        return kw


def _list(model: type[T]) -> Callable[[Any], list[T]]:
    adapter = TypeAdapter(list[model])  # type: ignore[valid-type]
    return lambda data: list(adapter.validate_python(data))


class _Calls:
    """The API's calls, as data."""

    @staticmethod
    def health() -> _Call[Health]:
        return _Call("GET", "/health", Health.model_validate)

    @staticmethod
    def fleets() -> _Call[list[FleetInfo]]:
        return _Call("GET", "/fleets", _list(FleetInfo))

    @staticmethod
    def filters(fleet: str, status: str | None) -> _Call[list[FilterHealth]]:
        return _Call("GET", f"/fleets/{fleet}/filters", _list(FilterHealth), {"status": status})

    @staticmethod
    def filter(fleet: str, filter_id: int) -> _Call[FilterHealth]:
        return _Call("GET", f"/fleets/{fleet}/filters/{filter_id}", FilterHealth.model_validate)

    @staticmethod
    def history(fleet: str, filter_id: int, **params: Any) -> _Call[FilterHistory]:
        path = f"/fleets/{fleet}/filters/{filter_id}/history"
        return _Call("GET", path, FilterHistory.model_validate, params)

    @staticmethod
    def tracks(fleet: str, ship: int | None, since: float | None) -> _Call[Tracks]:
        params = {"ship": ship, "since": since}
        return _Call("GET", f"/fleets/{fleet}/tracks", Tracks.model_validate, params)

    @staticmethod
    def diagnosis(fleet: str) -> _Call[Diagnosis]:
        return _Call("GET", f"/fleets/{fleet}/diagnosis", Diagnosis.model_validate)

    @staticmethod
    def calibration(fleet: str) -> _Call[CalibrationInfo]:
        return _Call("GET", f"/fleets/{fleet}/calibration", CalibrationInfo.model_validate)

    @staticmethod
    def calibrate(
        fleet: str, start_step: int | None, steps: int | None
    ) -> _Call[CalibrateAccepted]:
        body = {
            k: v for k, v in {"start_step": start_step, "steps": steps}.items() if v is not None
        }
        path = f"/fleets/{fleet}/calibrate"
        return _Call("POST", path, CalibrateAccepted.model_validate, body=body)

    @staticmethod
    def config(fleet: str) -> _Call[ConfigView]:
        return _Call("GET", f"/fleets/{fleet}/config", ConfigView.model_validate)

    @staticmethod
    def set_config(fleet: str, changes: dict[str, Any]) -> _Call[ConfigView]:
        return _Call("PUT", f"/fleets/{fleet}/config", ConfigView.model_validate, body=changes)

    @staticmethod
    def reports(fleet: str, **params: Any) -> _Call[list[Diagnosis]]:
        return _Call("GET", f"/fleets/{fleet}/reports", _list(Diagnosis), params)

    @staticmethod
    def alarms(fleet: str, filter_id: int | None, limit: int) -> _Call[list[Transition]]:
        params = {"filter_id": filter_id, "limit": limit}
        return _Call("GET", f"/fleets/{fleet}/alarms", _list(Transition), params)


def _base(url: str) -> str:
    return url.rstrip("/") + "/api/v1"


def _stream(
    http: httpx.Client | httpx.AsyncClient, fleet: str, last_event_id: int | None
) -> dict[str, Any]:
    """Arguments of the event-stream request: no read timeout, Last-Event-ID to resume."""
    return {
        "url": f"/fleets/{fleet}/events",
        "headers": {} if last_event_id is None else {"Last-Event-ID": str(last_event_id)},
        "timeout": httpx.Timeout(http.timeout.connect, read=None),
    }


def _headers(token: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"} if token else {}


class FdiClient:
    """Blocking client. Use as a context manager or call :meth:`close`.

    Parameters
    ----------
    base_url : str
        The service, e.g. ``http://127.0.0.1:8000``.
    token : str, optional
        Bearer token (mutating calls; reads when the service protects them).
    timeout : float
        Per request [s].
    retries : int
        Connection attempts retried before :class:`Unreachable`.
    """

    def __init__(
        self,
        base_url: str = DEFAULT_API,
        *,
        token: str | None = None,
        timeout: float = 5.0,
        retries: int = 3,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self._http = httpx.Client(
            base_url=_base(base_url),
            timeout=timeout,
            headers=_headers(token),
            transport=httpx.HTTPTransport(retries=retries),
        )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> FdiClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self, call: _Call[T]) -> T:
        try:
            r = self._http.request(call.method, call.path, **call.kwargs())
        except httpx.TransportError as exc:
            raise Unreachable(f"cannot reach {self.base_url}: {exc}") from exc
        _raise_for(r)
        return call.parse(r.json())

    def health(self) -> Health:
        return self._run(_Calls.health())

    def fleets(self) -> list[FleetInfo]:
        return self._run(_Calls.fleets())

    def filters(self, fleet: str = "default", status: str | None = None) -> list[FilterHealth]:
        return self._run(_Calls.filters(fleet, status))

    def filter(self, fleet: str, filter_id: int) -> FilterHealth:
        return self._run(_Calls.filter(fleet, filter_id))

    def history(
        self,
        fleet: str,
        filter_id: int,
        *,
        since: float | None = None,
        until: float | None = None,
        before: int | None = None,
        limit: int = 100,
    ) -> FilterHistory:
        return self._run(
            _Calls.history(fleet, filter_id, since=since, until=until, before=before, limit=limit)
        )

    def tracks(
        self, fleet: str = "default", *, ship: int | None = None, since: float | None = None
    ) -> Tracks:
        return self._run(_Calls.tracks(fleet, ship, since))

    def diagnosis(self, fleet: str = "default") -> Diagnosis:
        return self._run(_Calls.diagnosis(fleet))

    def calibration(self, fleet: str = "default") -> CalibrationInfo:
        return self._run(_Calls.calibration(fleet))

    def calibrate(
        self, fleet: str = "default", *, start_step: int | None = None, steps: int | None = None
    ) -> CalibrateAccepted:
        return self._run(_Calls.calibrate(fleet, start_step, steps))

    def config(self, fleet: str = "default") -> ConfigView:
        return self._run(_Calls.config(fleet))

    def set_config(self, fleet: str = "default", **changes: Any) -> ConfigView:
        return self._run(_Calls.set_config(fleet, changes))

    def reports(
        self,
        fleet: str = "default",
        *,
        limit: int = 100,
        since: float | None = None,
        until: float | None = None,
        before: int | None = None,
        alarm: bool = False,
    ) -> list[Diagnosis]:
        return self._run(
            _Calls.reports(
                fleet, limit=limit, since=since, until=until, before=before, alarm=alarm or None
            )
        )

    def alarms(
        self, fleet: str = "default", *, filter_id: int | None = None, limit: int = 100
    ) -> list[Transition]:
        return self._run(_Calls.alarms(fleet, filter_id, limit))

    def events(
        self, fleet: str = "default", *, last_event_id: int | None = None
    ) -> Iterator[ServiceEvent]:
        """The fleet's server-sent events as they come (blocks; stop by breaking out)."""
        try:
            with self._http.stream("GET", **_stream(self._http, fleet, last_event_id)) as r:
                if r.status_code >= 400:
                    r.read()
                    _raise_for(r)
                parser = _SseParser()
                for line in r.iter_lines():
                    ev = parser.feed(line)
                    if ev is not None:
                        yield ev
        except httpx.TransportError as exc:
            raise Unreachable(f"event stream of {self.base_url}: {exc}") from exc

    def metrics(self) -> str:
        """``/metrics`` in the Prometheus text format."""
        try:
            r = self._http.get(self.base_url + "/metrics")
        except httpx.TransportError as exc:
            raise Unreachable(f"cannot reach {self.base_url}: {exc}") from exc
        _raise_for(r)
        return r.text


class AsyncFdiClient:
    """The asyncio client: the same calls as :class:`FdiClient`, awaited."""

    def __init__(
        self,
        base_url: str = DEFAULT_API,
        *,
        token: str | None = None,
        timeout: float = 5.0,
        retries: int = 3,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self._http = httpx.AsyncClient(
            base_url=_base(base_url),
            timeout=timeout,
            headers=_headers(token),
            transport=httpx.AsyncHTTPTransport(retries=retries),
        )

    async def close(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncFdiClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _run(self, call: _Call[T]) -> T:
        try:
            r = await self._http.request(call.method, call.path, **call.kwargs())
        except httpx.TransportError as exc:
            raise Unreachable(f"cannot reach {self.base_url}: {exc}") from exc
        _raise_for(r)
        return call.parse(r.json())

    async def health(self) -> Health:
        return await self._run(_Calls.health())

    async def fleets(self) -> list[FleetInfo]:
        return await self._run(_Calls.fleets())

    async def filters(
        self, fleet: str = "default", status: str | None = None
    ) -> list[FilterHealth]:
        return await self._run(_Calls.filters(fleet, status))

    async def filter(self, fleet: str, filter_id: int) -> FilterHealth:
        return await self._run(_Calls.filter(fleet, filter_id))

    async def history(self, fleet: str, filter_id: int, **params: Any) -> FilterHistory:
        return await self._run(_Calls.history(fleet, filter_id, **params))

    async def tracks(
        self, fleet: str = "default", *, ship: int | None = None, since: float | None = None
    ) -> Tracks:
        return await self._run(_Calls.tracks(fleet, ship, since))

    async def diagnosis(self, fleet: str = "default") -> Diagnosis:
        return await self._run(_Calls.diagnosis(fleet))

    async def calibration(self, fleet: str = "default") -> CalibrationInfo:
        return await self._run(_Calls.calibration(fleet))

    async def calibrate(
        self, fleet: str = "default", *, start_step: int | None = None, steps: int | None = None
    ) -> CalibrateAccepted:
        return await self._run(_Calls.calibrate(fleet, start_step, steps))

    async def config(self, fleet: str = "default") -> ConfigView:
        return await self._run(_Calls.config(fleet))

    async def set_config(self, fleet: str = "default", **changes: Any) -> ConfigView:
        return await self._run(_Calls.set_config(fleet, changes))

    async def reports(self, fleet: str = "default", **params: Any) -> list[Diagnosis]:
        return await self._run(_Calls.reports(fleet, **params))

    async def alarms(
        self, fleet: str = "default", *, filter_id: int | None = None, limit: int = 100
    ) -> list[Transition]:
        return await self._run(_Calls.alarms(fleet, filter_id, limit))

    async def events(
        self, fleet: str = "default", *, last_event_id: int | None = None
    ) -> AsyncIterator[ServiceEvent]:
        """The fleet's server-sent events as they come."""
        try:
            async with self._http.stream("GET", **_stream(self._http, fleet, last_event_id)) as r:
                if r.status_code >= 400:
                    await r.aread()
                    _raise_for(r)
                parser = _SseParser()
                async for line in r.aiter_lines():
                    ev = parser.feed(line)
                    if ev is not None:
                        yield ev
        except httpx.TransportError as exc:
            raise Unreachable(f"event stream of {self.base_url}: {exc}") from exc
