"""One fleet's monitor: messages -> arrays -> the test families -> reports. No I/O of its own.

:class:`FleetMonitor` orchestrates the rooms of :mod:`fdi_service.monitor`: it aligns the
estimate batches of every local filter per step (:mod:`.alignment`), keeps the ship slots and
track rings (:mod:`.tracks`), builds each step's rows (:mod:`.rows`), keeps them through the
reference period (:mod:`.reference`, :mod:`.calibration`), calibrates the test families
(:mod:`.families`) at its end, then adds every step to the window's sums (:mod:`.sums`) and,
per window of N samples pooled over ships, runs the families' tests and the decision
(:mod:`.decision`), returning a :class:`~fdi_service.schema.Diagnosis`. Its calibration is
saved and restored by :mod:`.state`.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from ..core.surrogate import HISTORY
from ..models.kinds import model_kind
from ..schema import (
    CalibrationInfo,
    Diagnosis,
    EstimateArrays,
    FilterDescriptor,
    FilterHealth,
    FilterStatus,
    FleetNotice,
    NoticeKind,
    StatusChange,
)
from . import state as saved
from .alignment import Rejected, StepAligner
from .calibration import add_reference
from .channels import present_slots, to_slots
from .config import MonitorConfig
from .decision import decide, levels
from .descriptors import DescriptorGate, Held
from .families.bank import BankFamily
from .families.consistency import ConsistencyFamily
from .families.fused import FusedFamily
from .families.physical import PhysicalFamily
from .families.sensor import SensorFamily
from .families.tuning import TuningFamily
from .reference import ReferenceBuffer
from .results import filter_health, result
from .roles import AggregatorRole, ShardRole
from .rows import PhysicalRows, step_rows
from .sources import SourceGate, source_name
from .sums import WindowRing, WindowSums
from .tracks import TRACK_EVERY, FusedTrackLog, PushItem, ShipSlots, TrackRings

if TYPE_CHECKING:
    from ..cluster.partials import Partial

__all__ = ["FleetMonitor", "Phase"]

log = logging.getLogger(__name__)
Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
#: a fleet's phase: collecting its reference, or testing windows
#: calibration_failed: no filter could be calibrated; a new reference period is under way
Phase = Literal["calibrating", "monitoring", "calibration_failed"]


class FleetMonitor:
    """Monitoring state of one fleet (module docstring).

    Parameters
    ----------
    fleet : str
        The fleet's name.
    cfg : MonitorConfig
        The method's options.
    descriptors : list of FilterDescriptor
        At least one; the grid's size comes from the first.
    """

    def __init__(self, fleet: str, cfg: MonitorConfig, descriptors: list[FilterDescriptor]):
        self.fleet = fleet
        #: the filters' cycle [s]: step-valued defaults follow it (MonitorConfig.for_cycle)
        self.ts = float(descriptors[0].ts)
        cfg = cfg.for_cycle(self.ts)
        self._cfg = cfg
        self.n_filters = nl = descriptors[0].n_filters
        self.centres = np.zeros((nl, 2))
        self.spread = float(descriptors[0].cell_spread)
        self.descriptors: dict[int, FilterDescriptor] = {}
        self.aligner = StepAligner(fleet, nl, cfg.max_delay_steps)
        self.rings = TrackRings(nl)
        self.slots = ShipSlots(self.rings)
        self.track_log = FusedTrackLog()
        # the last processed step's sample mask (L, ships) and measurements (L, ships, 3)
        self.last_valid = np.zeros((nl, 0), bool)
        self.last_z = np.zeros((nl, 0, 3))
        self.phase: Phase = "calibrating"
        self.reference = ReferenceBuffer(nl)
        self.fused = FusedFamily(cfg, self.centres, self.spread)
        self.bank = BankFamily(cfg, nl)
        self.physical = PhysicalFamily(cfg, nl)
        self.tuning = TuningFamily(nl)
        self.sensor = SensorFamily(nl)
        self.consistency = ConsistencyFamily()
        self.calibration: CalibrationInfo | None = None
        self.windows = WindowRing(cfg.window, cfg.stride)
        self.status: dict[int, FilterStatus] = dict.fromkeys(range(nl), "calibrating")
        self.latest: Diagnosis | None = None
        self.samples_seen = 0
        self.restarts = 0
        #: filters no test covers, with the reason (status unmonitored)
        self.unmonitored: dict[int, str] = {}
        #: why the last calibration failed (None: it did not)
        self.calibration_error: str | None = None
        self.calibration_failures = 0
        #: status changes not yet taken by the caller (see take_events)
        self.events: list[StatusChange] = []
        #: notices not yet taken by the caller (see take_notices)
        self.notices: list[FleetNotice] = []
        #: the descriptors the calibration was made for, and the changed ones held
        self.gate = DescriptorGate(fleet)
        #: each filter's publisher, and the second ones seen (:mod:`.sources`)
        self.sources = SourceGate(fleet, cfg.source_takeover_steps)
        #: this monitor's part in a sharded deployment (:mod:`.roles`); None: one process
        self.shard: ShardRole | None = None
        self.aggregator: AggregatorRole | None = None
        for d in descriptors:
            self.add_descriptor(d)

    # ---------------------------------------------------------------- read-only views
    @property
    def cfg(self) -> MonitorConfig:
        return self._cfg

    @cfg.setter
    def cfg(self, cfg: MonitorConfig) -> None:
        """New options for every family (a new calibration is :meth:`reconfigure`'s call)."""
        cfg = cfg.for_cycle(self.ts)
        self._cfg = cfg
        self.aligner.max_delay_steps = cfg.max_delay_steps
        self.sources.takeover_steps = cfg.source_takeover_steps
        for family in (self.fused, self.bank):
            family.configure(cfg)
        self.physical.cfg = cfg
        for d in self.descriptors.values():
            self._kind_options(d)

    def _runs(self, setting: str) -> bool:
        """Whether a test with this auto|on|off ``setting`` runs in this fleet (auto: where a
        filter's model kind tracks unlike ships, the kinematic and linear trackers)."""
        if setting != "auto":
            return setting == "on"
        return any(model_kind(d.model_kind).unlike_tracks for d in self.descriptors.values())

    @property
    def tuning_on(self) -> bool:
        """Whether the tuning test runs in this fleet (MonitorConfig.tuning)."""
        return self._runs(self.cfg.tuning)

    @property
    def sensor_on(self) -> bool:
        """Whether the sensor test runs in this fleet (MonitorConfig.sensor_test)."""
        return self._runs(self.cfg.sensor_test)

    @property
    def _families(self) -> tuple[Any, ...]:
        """The test families, each with clear, export and restore."""
        return (self.fused, self.bank, self.physical, self.tuning, self.sensor, self.consistency)

    @property
    def ship_ids(self) -> IntArray:
        """The ship id of each slot (in the order the ships first came)."""
        return self.slots.ship_ids

    @property
    def last_processed(self) -> int:
        return self.aligner.last_processed

    @property
    def windows_done(self) -> int:
        return self.windows.windows_done

    @property
    def ref_steps(self) -> tuple[int, int]:
        """First and last step of the completed reference period."""
        return self.reference.steps

    def fused_tracks(self, ship: int | None = None) -> dict[int, Array]:
        """Recent fused positions per ship: (n, 4) rows of time [s], x [m], y [m], psi [rad]."""
        return self.track_log.tracks(ship)

    def health(self, l: int) -> FilterHealth:
        """Filter l's status and its statistics in the latest window."""
        centre = (float(self.centres[l, 0]), float(self.centres[l, 1]))
        note = self.unmonitored.get(l)
        if note is None and self.latest is not None and self.latest.incomplete_shards:
            note = self.latest.summary
        if note is None and l in self.pending:
            held = self.pending[l]
            note = f"a changed descriptor held ({held.what}, at step {held.step})"
        return filter_health(self.fleet, l, self.status[l], centre, self.latest, note)

    # ---------------------------------------------------------------- life cycle
    @property
    def pending(self) -> dict[int, Held]:
        """Changed descriptors of calibrated filters held (:mod:`.descriptors`)."""
        return self.gate.pending

    @property
    def descriptor_changes(self) -> int:
        """Changed descriptors seen since start, applied or not."""
        return self.gate.changes

    def add_descriptor(self, d: FilterDescriptor) -> None:
        """Take filter d's descriptor: applied, held, or applied with a recalibration when
        it changes a calibrated filter and its source confirmed it (:mod:`.descriptors`)."""
        if d.n_filters != self.n_filters or not 0 <= d.filter_id < self.n_filters:
            raise ValueError(f"descriptor of filter {d.filter_id} disagrees with the grid")
        held = self.gate.changes
        verdict = self.gate.offer(
            d,
            self.descriptors.get(d.filter_id),
            self.last_processed,
            self.cfg.descriptor_confirm_steps,
        )
        if verdict != "hold":
            self._apply_descriptor(d)
        if self.gate.changes > held:
            what = self.gate.pending[d.filter_id].what
            self._notice(
                "descriptor_changed",
                f"filter {d.filter_id}: a changed descriptor ({what}) is held until its "
                f"source puts it again after {self.cfg.descriptor_confirm_steps} steps; "
                "monitored on the calibrated one",
                d.filter_id,
            )
        if verdict == "confirm":
            self._notice(
                "descriptor_confirmed",
                f"filter {d.filter_id}: its source confirmed the changed descriptor: "
                "applied, calibrating anew",
                d.filter_id,
            )
            self.recalibrate()

    def _apply_descriptor(self, d: FilterDescriptor) -> None:
        """Make ``d`` filter d.filter_id's descriptor (every family's view of it)."""
        self.centres[d.filter_id] = d.cell_centre
        self.descriptors[d.filter_id] = d
        self.consistency.dims[d.filter_id] = len(d.output_channels)
        self.tuning.dims[d.filter_id] = len(d.output_channels)
        self.sensor.set_filter(
            d.filter_id, d.ts, d.output_channels, np.asarray(d.measurement_noise, float)
        )
        self._kind_options(d)
        avail = sorted(
            set.intersection(*(set(present_slots(x)) for x in self.descriptors.values()))
        )
        for family in (self.fused, self.bank):
            if family.available != avail:
                family.available = avail
                family.configure(self.cfg)

    def _kind_options(self, d: FilterDescriptor) -> None:
        """Filter d's bounded-influence quantiles and traffic variance: the options', else
        its model kind's."""
        kind = model_kind(d.model_kind)
        q, tv, tq = self.cfg.bank_clip, self.cfg.traffic_variance, self.cfg.bank_track_clip
        self.bank.clip_of[d.filter_id] = kind.bank_clip if q is None else q
        self.bank.track_clip_of[d.filter_id] = kind.bank_track_clip if tq is None else tq
        between = kind.unlike_tracks if tv == "auto" else tv == "on"
        self.bank.between_of[d.filter_id] = self.tuning.between_of[d.filter_id] = between
        self.sensor.between_of[d.filter_id] = between

    def take_events(self) -> list[StatusChange]:
        """The status changes since the last call (the caller publishes and stores them)."""
        out, self.events = self.events, []
        return out

    def take_notices(self) -> list[FleetNotice]:
        """The notices since the last call (the caller publishes them)."""
        out, self.notices = self.notices, []
        return out

    def _notice(
        self, kind: NoticeKind, summary: str, filter_id: int | None, source: int | None = None
    ) -> None:
        self.notices.append(
            FleetNotice(
                fleet=self.fleet,
                kind=kind,
                filter_id=filter_id,
                step=self.last_processed,
                source=None if source is None else source_name(source),
                summary=summary,
            )
        )

    def _set_status(
        self, new: dict[int, FilterStatus], d: Diagnosis | None = None, summary: str = ""
    ) -> None:
        for l, st in new.items():
            old = self.status.get(l, "calibrating")
            if st != old:
                self.events.append(
                    StatusChange(
                        fleet=self.fleet,
                        filter_id=l,
                        previous=old,
                        status=st,
                        window_index=None if d is None else d.window_index,
                        window_end=None if d is None else d.window_end,
                        raised_by=[]
                        if d is None
                        else [r for r in d.raised_by if r.split(":")[1:2] == [str(l)]],
                        summary=summary if d is None else d.summary,
                    )
                )
        self.status = dict(new)

    def recalibrate(
        self, *, start_step: int | None = None, steps: int | None = None
    ) -> tuple[int, int]:
        """Drop the calibration and calibrate anew on a coming reference period.

        The monitor keeps no raw samples (memory does not grow with N), so the period starts
        at ``start_step`` if given (it must not be in the past) or at the next usable step.

        Parameters
        ----------
        start_step : int, optional
            First step of the reference period [steps].
        steps : int, optional
            Its length [steps]; default: the configured calibration_steps.

        Returns
        -------
        (int, int)
            The first step and the length of the reference period [steps].

        Raises
        ------
        ValueError
            If ``start_step`` lies before the next step to be processed.
        """
        nxt = self.last_processed + 1
        if start_step is not None and start_step < nxt:
            raise ValueError(
                f"start_step {start_step} is in the past: the service keeps no raw samples; "
                f"the next step to be processed is {nxt}"
            )
        for d in self.gate.take_pending():  # asked for: the held descriptors apply
            self._apply_descriptor(d)
        self.cfg = dataclasses.replace(
            self.cfg,
            calibration_start=start_step,
            calibration_steps=steps or self.cfg.calibration_steps,
        )
        self.phase = "calibrating"
        self._forget_calibration()
        self.windows = self.windows.restarted(self.cfg.window, self.cfg.stride)
        self.gate.calibrated_for = {}
        self._set_status(
            dict.fromkeys(range(self.n_filters), "calibrating"), summary="recalibration started"
        )
        return (start_step if start_step is not None else nxt, self.cfg.calibration_steps)

    def _forget_calibration(self) -> None:
        """Drop every family's calibration and the reference: a new period starts at the next
        usable step (recalibrate, and a calibration that failed)."""
        self.reference.first = None
        self.reference.clear()
        for family in self._families:
            family.clear()
        self.calibration = None

    def reconfigure(self, cfg: MonitorConfig) -> bool:
        """Use new options; returns whether they need (and so started) a new calibration.

        alpha and fused_alarm act from the next window; a change of stride restarts the
        window under way; any option of CALIBRATION_FIELDS starts a recalibration.
        """
        old, self.cfg = self.cfg, cfg
        cfg = self.cfg
        if old.calibration_key() != cfg.calibration_key():
            self.recalibrate(start_step=None, steps=cfg.calibration_steps)
            return True
        if old.stride != cfg.stride:
            self.windows = self.windows.restarted(cfg.window, cfg.stride)
        return False

    def export_state(self) -> bytes:
        """The calibrated models and reference figures (:func:`.state.export_fleet`)."""
        return saved.export_fleet(self)

    def restore_state(
        self,
        blob: bytes,
        status: dict[str, FilterStatus] | None = None,
        summary: str = "calibration restored after a restart",
    ) -> bool:
        """Monitor with a calibration saved by :meth:`export_state`
        (:func:`.state.restore_fleet`; False if it was not restored)."""
        return saved.restore_fleet(self, blob, status, summary)

    def resume(self, latest: Diagnosis) -> None:
        """Continue the window count of a report saved before a restart; it is the latest."""
        self.windows.windows_done = latest.window_index + 1
        self.latest = latest

    # ---------------------------------------------------------------- ingest
    def ingest(self, b: EstimateArrays) -> list[Diagnosis]:
        """Take one batch; return the diagnoses of the windows it closed (see Monitor.ingest)."""
        self._accept(b)
        return self._flush()

    def ingest_many(
        self, batches: list[EstimateArrays]
    ) -> tuple[list[Diagnosis], list[tuple[EstimateArrays, Rejected]]]:
        """Take several batches (a replay) before processing any step.

        Returns the diagnoses and the rejected batches with their reasons: a replay of
        batches that overtook their descriptors fills its steps first, so that none of them
        is late because another filter's batches of the same step were processed already.
        """
        rejected = []
        for b in batches:
            try:
                self._accept(b)
            except Rejected as r:
                rejected.append((b, r))
        return self._flush(), rejected

    def _accept(self, b: EstimateArrays) -> None:
        d = self.descriptors.get(b.filter_id)
        if d is None:
            raise Rejected("unknown_filter", f"no descriptor of {self.fleet}/{b.filter_id} yet")
        if (b.n_outputs, b.n_inputs) != (len(d.output_channels), len(d.input_channels)):
            raise Rejected(
                "bad_channels",
                f"{self.fleet}/{b.filter_id}: batch of {b.n_outputs} outputs and {b.n_inputs} "
                f"inputs; the descriptor declares {list(d.output_channels)} and "
                f"{list(d.input_channels)}",
            )
        self.note_slicing(b.filter_id, b.slice_count, b.source)
        if self.shard is not None:
            self.shard.check_slice(self.fleet, b)
        self._check_source(b)
        if self.aligner.accept(b):
            # the source restarted its step count (a simulator or fusion centre came back):
            # tracks start anew (their warm-up applies again); the calibration, the window
            # under way and the history are kept
            self.rings.reset()
            self.restarts += 1

    def note_slicing(self, filter_id: int, count: int, source: int | None = None) -> None:
        """An aggregator's: filter ``filter_id``'s batches come in ``count`` slices (1:
        whole); a notice when its shards do not take that count (:class:`.roles.SliceWatch`)."""
        agg = self.aggregator
        summary = None if agg is None else agg.slices.note(filter_id, count)
        if summary is not None:
            self._notice("slices_mismatch", summary, filter_id, source)

    @property
    def slices_mismatch(self) -> dict[int, int]:
        """An aggregator's filters whose batches come in a slice count its shards do not
        take, and that count (empty for any other monitor)."""
        return {} if self.aggregator is None else self.aggregator.slices.mismatch

    def _check_source(self, b: EstimateArrays) -> None:
        """Take only the batches of the filter's own source (:mod:`.sources`)."""
        l, known = b.filter_id, b.source in self.sources.others
        verdict = self.sources.offer(l, b.source, b.step)
        if verdict == "switch":
            # a new source took the filter over: its tracks are not the old source's, and a
            # reference period under way starts again on the new source alone
            self.rings.reset()
            if self.phase != "monitoring":
                self._forget_calibration()
            self._notice(
                "source_takeover",
                f"filter {l}: source {source_name(b.source)} took over from a source silent "
                f"for {self.sources.takeover_steps} of its steps; tracks restarted"
                + ("" if self.phase == "monitoring" else ", the reference period anew"),
                l,
                b.source,
            )
            return
        if verdict == "take":
            return
        if not known:
            self._notice(
                "second_source",
                f"a second source ({source_name(b.source)}) publishes batches of filter {l}, "
                f"held by {source_name(self.sources.current[l])}: dropped as other_source",
                l,
                b.source,
            )
        raise Rejected(
            "other_source",
            f"{self.fleet}/{l} step {b.step}: a batch of source {source_name(b.source)}; the "
            f"filter's source is {source_name(self.sources.current[l])}",
        )

    def _flush(self) -> list[Diagnosis]:
        out: list[Diagnosis] = []
        for k, batches in self.aligner.ready(len(self.descriptors) == self.n_filters):
            out.extend(self._process(k, batches))
        return out

    # ---------------------------------------------------------------- one step
    def _process(self, k: int, batches: dict[int, EstimateArrays]) -> list[Diagnosis]:
        if self.aggregator is not None and self.phase == "monitoring":
            return []  # calibrated: the shards sum the steps (take_partial)
        nl = self.n_filters
        all_ids = np.unique(np.concatenate([b.ship_ids for b in batches.values()] + [[]]))
        all_ids = all_ids.astype(np.int64)
        all_slots = self.slots.slots(all_ids)
        ns = self.ship_ids.size
        valid = np.zeros((nl, ns), bool)
        z_cur = np.zeros((nl, ns, 3))
        phys: dict[int, PhysicalRows] = {}
        t = None
        tuning_on, sensor_on = self.tuning_on, self.sensor_on
        pushed: list[PushItem] = []
        for l, b in batches.items():
            t = b.time
            if b.ship_ids.size == 0:
                continue
            # where every filter tracks every ship (cells that overlap) a batch's ids are
            # the step's: their slots are known
            same = b.ship_ids.size == all_ids.size and np.array_equal(b.ship_ids, all_ids)
            idx = all_slots if same else self.slots.slots(b.ship_ids)
            if self.cfg.physical:
                twin_rows = self.physical.step(l, self.descriptors[l], b, idx, ns)
                if twin_rows is not None:
                    phys[l] = twin_rows
            if tuning_on:
                self.tuning.step_twins(l, self.descriptors[l], b, idx, ns)
            pushed.append((l, idx, *to_slots(b, self.descriptors[l]), b.measured))
        # the rings of every filter at once (TrackRings.push_rows: one block where the
        # filters track the same ships)
        for (l, idx, *_), z in zip(pushed, self.rings.push_rows(pushed, k), strict=True):
            b = batches[l]
            z_cur[l, idx] = z
            # a predict-only cycle keeps the track (its history) but is no sample
            valid[l, idx] = (
                (self.rings.run[l, idx] > HISTORY)
                & (b.track_age >= self.cfg.warmup)
                & b.measured_mask
            )
        self.last_valid, self.last_z = valid, z_cur
        if k % TRACK_EVERY == 0 and t is not None:
            self.track_log.log(float(t), k, self.rings, self.ship_ids, self.centres, self.spread)
        if self.shard is not None and not self.shard.roll(self, k):
            return []  # a shard without the aggregator's calibration (yet)
        if not valid.any() or t is None:
            return []
        cfg = self.cfg
        rows = step_rows(
            k,
            float(t),
            self.rings,
            valid,
            z_cur,
            bank_channels=self.bank.channels,
            own_output=cfg.bank_target == "output",
            phys=phys,
        )
        self.samples_seen += int(rows.valid.sum())
        if self.phase != "monitoring":
            if self.shard is None:
                add_reference(self, rows)
            return []
        win = self.windows.touch(rows.t, k)
        self.consistency.accumulate(rows, self.rings, win.consistency)
        if cfg.fused_test and self.fused.cal is not None:
            self.fused.accumulate(rows, win)
        else:
            win.fused_n += rows.ships.size
        self.bank.accumulate(rows, win)
        self.physical.accumulate(rows, win)
        if tuning_on:
            self.tuning.accumulate(rows, self.rings, win, cfg.warmup)
        if sensor_on:
            self.sensor.accumulate(rows, win)
        if self.shard is not None:
            return []  # the aggregator tests (ShardRole.roll hands the blocks out)
        merged = self.windows.close_if_full()
        return [] if merged is None else [self.tested(merged)]

    # ---------------------------------------------------------------- an aggregator's blocks
    def take_partial(self, p: Partial) -> list[Diagnosis]:
        """An aggregator's: a shard's sums of one block; the diagnoses of the windows it
        closes (:meth:`.roles.AggregatorRole.take`).

        Raises
        ------
        Rejected
            ``not_aggregating`` (no aggregator role), ``not_calibrated``, ``bad_partial``.
        """
        if self.aggregator is None:
            raise Rejected("not_aggregating", f"{self.fleet}: a partial, but not an aggregator")
        return self.aggregator.take(self, p)

    def shards_alive(self, alive: set[int]) -> list[Diagnosis]:
        """An aggregator's: the shards whose token is up; the windows their going closes."""
        return [] if self.aggregator is None else self.aggregator.set_alive(self, alive)

    # ---------------------------------------------------------------- a window's tests
    def tested(self, win: WindowSums) -> Diagnosis:
        """:meth:`diagnose` a closed window, and count it towards the fused test's factor."""
        d = self.diagnose(win)
        self.fused.learn(self.fleet, d, self.reference.steps[1])
        return d

    def report(self, win: WindowSums, status: dict[int, FilterStatus], **fields: Any) -> Diagnosis:
        """Window ``win``'s report with the filters' ``status`` and the ``fields`` of its
        tests; it is the latest, and its status changes are events."""
        d = Diagnosis(
            fleet=self.fleet,
            window_index=win.index,
            window_start=float(win.t_start or 0.0),
            window_end=float(win.t_end),
            step_end=int(win.step_end),
            n_samples=int(win.fused_n),
            status={str(k): v for k, v in status.items()},
            **fields,
        )
        self._set_status(status, d)
        self.latest = d
        return d

    def diagnose(self, win: WindowSums) -> Diagnosis:
        """The tests and the decision of one window's sums (also the latest diagnosis)."""
        cfg = self.cfg
        # a family joins the split where it tests some filter: fixed at the calibration,
        # independent of the tested statistics (the shared feed's sensor test tests none)
        lv = levels(
            cfg,
            self.n_filters,
            tuning=self.tuning_on and bool(self.tuning.cals),
            sensor=self.sensor_on and bool(self.sensor.cals),
        )
        fused_joins = cfg.fused_alarm and self.fused.validated
        fused = self.fused.test(win, lv.family if cfg.fused_alarm else lv.detection, lv.isolation)
        bank, bank_global = self.bank.test(win, lv.detection)
        physical = self.physical.test(win, lv.family)
        power = cfg.physical_levels == "power"
        tuning = self.tuning.test(win, lv.family, power) if self.tuning_on else []
        sensor = self.sensor.test(win, lv.family, power) if self.sensor_on else []
        dec = decide(cfg, self.n_filters, bank, physical, fused, fused_joins, tuning, sensor)
        status: dict[int, FilterStatus] = {
            l: "unmonitored" if l in self.unmonitored else st for l, st in dec.status.items()
        }
        g = fused.global_
        return self.report(
            win,
            status,
            alarm=dec.alarm,
            global_=None if g is None else result(g),
            fused_scale=self.fused.scale if g is not None else None,
            fused_ratio=fused.ratio,
            fused_null=fused.null,
            fused_rules=fused.rules,
            isolated=dec.isolated,
            raised_by=dec.raised_by,
            bank=bank,
            bank_global=bank_global,
            sensitivity=fused.sensitivity,
            minmax=fused.minmax,
            consistency=self.consistency.test(win.consistency, cfg.alpha),
            physical=physical,
            tuning=tuning,
            sensor=sensor,
            summary=dec.summary,
        )
