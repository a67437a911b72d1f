"""fleet-fdi clients: Python API client, the ``fdi`` CLI, Zenoh helpers, scenarios.

The public surface, imported lazily: :class:`FdiClient` / :class:`AsyncFdiClient` (HTTP),
:class:`Listener` (Zenoh alarms and health), :class:`Reporter` (publish your own filters'
estimates), and the scenario runner (:func:`load_scenario`, :func:`run_scenario`).
"""

from __future__ import annotations

import importlib
from typing import Any

_PUBLIC = {
    "FdiClient": ("clients.api_client", "FdiClient"),
    "AsyncFdiClient": ("clients.api_client", "AsyncFdiClient"),
    "FdiError": ("clients.api_client", "FdiError"),
    "Listener": ("clients.listener", "Listener"),
    "Reporter": ("clients.reporter", "Reporter"),
    "load_scenario": ("clients.scenario", "load"),
    "run_scenario": ("clients.scenario", "run"),
}
__all__ = list(_PUBLIC)


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        module, attr = _PUBLIC[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'clients' has no attribute {name!r}")
