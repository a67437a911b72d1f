"""fleet-fdi monitoring service: fault detection and isolation for fuzzy Kalman filters.

The public surface, imported lazily (``import fdi_service.schema`` stays light for clients):
the wire contract is :mod:`fdi_service.schema`; the monitor :class:`Monitor` /
:class:`FleetMonitor` with :class:`MonitorConfig`; the model kinds (:data:`MODEL_KINDS`,
:func:`model_kind`); the service's parts :class:`ServiceRuntime`, :class:`ZenohBus`,
:class:`ReportStore`, :func:`create_app` and :data:`Settings`.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_PUBLIC = {
    "Monitor": "fdi_service.monitor",
    "FleetMonitor": "fdi_service.monitor",
    "MonitorConfig": "fdi_service.monitor",
    "MODEL_KINDS": "fdi_service.models",
    "model_kind": "fdi_service.models",
    "ServiceRuntime": "fdi_service.runtime",
    "ZenohBus": "fdi_service.bus",
    "ReportStore": "fdi_service.store",
    "create_app": "fdi_service.api",
    "Settings": "fdi_service.settings",
}
__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'fdi_service' has no attribute {name!r}")
