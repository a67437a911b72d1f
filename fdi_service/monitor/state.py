"""Versioned export and restore of a fleet's calibration (the service keeps it in SQLite).

A pickle of the families' calibrated models (numpy-array dataclasses of the core): it is
written and read only by the service itself (the SQLite file is as trusted as the code). A
state of another :data:`STATE_FORMAT`, or made with other calibration options, is not restored.
"""

from __future__ import annotations

import pickle
from typing import TYPE_CHECKING, Any

from ..schema import FilterDescriptor, FilterStatus

if TYPE_CHECKING:
    from .fleet import FleetMonitor

__all__ = ["STATE_FORMAT", "descriptor_key", "export_fleet", "pack", "restore_fleet", "unpack"]

#: version of the saved state's format; a saved state of another is not restored
STATE_FORMAT = 7


def descriptor_key(d: FilterDescriptor) -> dict[str, Any]:
    """A descriptor as the plain data a saved calibration is compared with."""
    return d.model_dump()


def pack(
    config_key: dict[str, Any], descriptors: dict[int, FilterDescriptor], **parts: Any
) -> bytes:
    """The state: the calibration options, the descriptors it was made for, and ``parts``
    (each family's :meth:`export`, the reference steps, the CalibrationInfo)."""
    return pickle.dumps(
        {
            "format": STATE_FORMAT,
            "config": config_key,
            "descriptors": {l: descriptor_key(d) for l, d in descriptors.items()},
            **parts,
        },
        protocol=pickle.HIGHEST_PROTOCOL,
    )


def unpack(blob: bytes, config_key: dict[str, Any]) -> dict[str, Any] | None:
    """The saved parts, or None if the state is of another format or other options."""
    st: dict[str, Any] = pickle.loads(blob)
    if st.get("format") != STATE_FORMAT or st["config"] != config_key:
        return None
    return st


def export_fleet(fm: FleetMonitor) -> bytes:
    """Fleet ``fm``'s calibrated models and reference figures, for :func:`restore_fleet`."""
    if fm.phase != "monitoring":
        raise RuntimeError(f"fleet {fm.fleet} is not calibrated")
    return pack(
        fm.cfg.calibration_key(),
        fm.descriptors,
        **{k: v for family in fm._families for k, v in family.export().items()},
        ref_steps=fm.reference.steps,
        calibration=fm.calibration,
    )


def restore_fleet(
    fm: FleetMonitor, blob: bytes, status: dict[str, FilterStatus] | None, summary: str
) -> bool:
    """Fleet ``fm`` monitors with a calibration saved by :func:`export_fleet`.

    ``status`` (a saved report's) gives the filters' statuses; default healthy. Returns
    False (and changes nothing) if the state was made with other options or in another
    format; a descriptor that differs from the saved calibration's at the restore starts
    a recalibration (one that differs later is held: ``FleetMonitor.add_descriptor``).
    """
    st = unpack(blob, fm.cfg.calibration_key())
    if st is None:
        return False
    for family in fm._families:
        family.restore(st)
    fm.reference.steps = st["ref_steps"]
    fm.calibration = st["calibration"]
    fm.gate.calibrated_for = dict(st["descriptors"])
    fm.phase = "monitoring"
    fm.reference.clear()
    fm.unmonitored = (
        {} if fm.calibration is None else {int(k): v for k, v in fm.calibration.unmonitored.items()}
    )
    restored: dict[int, FilterStatus] = dict.fromkeys(range(fm.n_filters), "healthy")
    restored.update({int(k): v for k, v in (status or {}).items() if int(k) in restored})
    restored.update(dict.fromkeys(fm.unmonitored, "unmonitored"))
    fm._set_status(restored, summary=summary)
    for l, d in fm.descriptors.items():
        key = descriptor_key(d)
        if fm.gate.calibrated_for.get(l, key) != key:
            fm.recalibrate()
            return False
    return True
