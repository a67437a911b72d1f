"""The test families, one module each, behind one life cycle (:class:`TestFamily`).

Each family keeps its reference rows, calibrates from them, accumulates a step into a
window's sums, tests a window and exports its calibration:

- :mod:`.fused`: the fused TS-ARMAX model's global (Eq. 10.200), sensitivity (10.203) and
  min-max (10.212) tests, with the learned null of its validation windows;
- :mod:`.bank`: each filter's own body-frame surrogate, its marginal and global tests;
- :mod:`.physical`: the physical-parameter score tests of the filters' twins;
- :mod:`.tuning`: each filter's S, innovation size and lag-1 correlation against the
  reference (the kinematic and linear trackers), with the noise twins that name Q or R;
- :mod:`.sensor`: each filter's reports against the other filters' of the same ships (a
  sensor's position bias or latency);
- :mod:`.consistency`: NIS, whiteness, NME and MSE (section 10.5.4).

The decision across them is :mod:`fdi_service.monitor.decision`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from ..reference import ReferenceBuffer
from ..rows import StepRows
from ..sums import WindowSums

__all__ = ["CalibrationContext", "TestFamily"]


@dataclass(frozen=True)
class CalibrationContext:
    """What every family's calibration shares: the completed reference and the options of
    :func:`fdi_service.core.lsa.calibrate` (lag_depth, max_lag, window_steps)."""

    fleet: str
    reference: ReferenceBuffer
    lag_options: dict[str, Any]


class TestFamily(Protocol):
    """The life cycle every family follows (its ``test`` returns its own report fields)."""

    def add_reference(self, rows: StepRows, keep: Any) -> None:
        """Keep step ``rows`` (of the ships ``keep`` marks) for the calibration."""

    def calibrate(self, ctx: CalibrationContext) -> None:
        """Fit and calibrate from the completed reference."""

    def accumulate(self, rows: StepRows, win: WindowSums) -> None:
        """Add a step's samples to the open window's sums."""

    def export(self) -> dict[str, Any]:
        """The calibration, for the saved state (plain data and core objects)."""

    def restore(self, state: dict[str, Any]) -> None:
        """Take a calibration saved by :meth:`export`."""
