"""A small typed client of the fleet-fdi HTTP API (httpx), returning the schema models."""

from __future__ import annotations

from typing import Any

import httpx

from fdi_service.schema import Diagnosis

DEFAULT_API = "http://127.0.0.1:8000"


class ApiError(RuntimeError):
    """The API answered with an error status; ``status`` and ``detail`` say which."""

    def __init__(self, status: int, detail: Any) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


class FdiClient:
    """Blocking client. Use as a context manager or call :meth:`close`."""

    def __init__(self, base_url: str = DEFAULT_API, *, timeout: float = 5.0) -> None:
        self._http = httpx.Client(
            base_url=base_url.rstrip("/") + "/api/v1",
            timeout=timeout,
            transport=httpx.HTTPTransport(retries=3),
        )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> FdiClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _get(self, path: str, **params: Any) -> Any:
        r = self._http.get(path, params={k: v for k, v in params.items() if v is not None})
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail")
            except ValueError:
                detail = r.text
            raise ApiError(r.status_code, detail)
        return r.json()

    def health(self) -> dict[str, Any]:
        return dict(self._get("/health"))

    def fleets(self) -> list[dict[str, Any]]:
        return list(self._get("/fleets"))

    def filters(self, fleet: str = "default") -> list[dict[str, Any]]:
        return list(self._get(f"/fleets/{fleet}/filters"))

    def filter(self, fleet: str, filter_id: int) -> dict[str, Any]:
        return dict(self._get(f"/fleets/{fleet}/filters/{filter_id}"))

    def diagnosis(self, fleet: str = "default") -> Diagnosis:
        return Diagnosis.model_validate(self._get(f"/fleets/{fleet}/diagnosis"))

    def calibration(self, fleet: str = "default") -> dict[str, Any]:
        return dict(self._get(f"/fleets/{fleet}/calibration"))

    def reports(
        self, fleet: str = "default", *, limit: int = 100, since: float | None = None
    ) -> list[Diagnosis]:
        rows = self._get(f"/fleets/{fleet}/reports", limit=limit, since=since)
        return [Diagnosis.model_validate(r) for r in rows]
