"""fleet-fdi fleet simulator: vessels, controllers, grid-partitioned local filters, faults.

The public surface, imported lazily: :class:`Fleet` / :class:`FleetConfig` (3-DOF ships on the
grid's local filters), :class:`MixedFleet` / :class:`MixedConfig` (ships, hovercraft and USVs),
:class:`FaultSchedule` / :class:`Fault`, and :class:`SimulatorBus` (its Zenoh side).
"""

from __future__ import annotations

import importlib
from typing import Any

_PUBLIC = {
    "Fleet": "vessel_sim.fleet",
    "FleetConfig": "vessel_sim.fleet",
    "MixedFleet": "vessel_sim.mixed",
    "MixedConfig": "vessel_sim.mixed",
    "Fault": "vessel_sim.faults",
    "FaultSchedule": "vessel_sim.faults",
    "SimulatorBus": "vessel_sim.bus",
}
__all__ = list(_PUBLIC)


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'vessel_sim' has no attribute {name!r}")
