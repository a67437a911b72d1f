"""Versioned export and restore of a fleet's calibration (the service keeps it in SQLite).

A pickle of the families' calibrated models (numpy-array dataclasses of the core): it is
written and read only by the service itself (the SQLite file is as trusted as the code). A
state of another :data:`STATE_FORMAT`, or made with other calibration options, is not restored.
"""

from __future__ import annotations

import pickle
from typing import Any

from ..schema import FilterDescriptor

__all__ = ["STATE_FORMAT", "descriptor_key", "pack", "unpack"]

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
