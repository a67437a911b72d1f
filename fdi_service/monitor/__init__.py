"""Messages -> arrays -> core -> reports, per fleet; no I/O of its own.

The rooms, one job each: :mod:`.config` (the method's options), :mod:`.alignment` (steps and
restarts), :mod:`.tracks` (ship slots, track rings, the fused-track log), :mod:`.rows` (one
step -> the rows each family needs), :mod:`.reference` (the reference period's rows),
:mod:`.sums` (mergeable window sums), :mod:`.families` (fused, bank, physical, consistency
tests), :mod:`.decision` (levels, isolation, status, summary), :mod:`.state` (saved
calibration), :mod:`.fleet` (:class:`FleetMonitor`, which orchestrates them) and
:mod:`.fleets` (:class:`Monitor`, all fleets).
"""

from .alignment import Rejected
from .config import CALIBRATION_FIELDS, MonitorConfig
from .families.fused import learning_ratio, validation_ratio
from .families.physical import ContrastCalibration
from .fleet import FleetMonitor, Phase
from .fleets import Monitor
from .results import chi2_logsf
from .state import STATE_FORMAT
from .sums import WindowSums
from .tracks import TRACK_EVERY, TrackRings

__all__ = [
    "CALIBRATION_FIELDS",
    "STATE_FORMAT",
    "TRACK_EVERY",
    "ContrastCalibration",
    "FleetMonitor",
    "Monitor",
    "MonitorConfig",
    "Phase",
    "Rejected",
    "TrackRings",
    "WindowSums",
    "chi2_logsf",
    "learning_ratio",
    "validation_ratio",
]
