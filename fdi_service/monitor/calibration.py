"""A fleet's reference period and calibration: the job of :class:`~.fleet.FleetMonitor`
from its first usable step to "monitoring" (or "calibration_failed").

:func:`add_reference` keeps each step's rows of a fixed subset of the ships in every
family's reference; once the period is complete, :func:`calibrate` calibrates every family,
decides which filters an alarm-family test covers (the rest are ``unmonitored``, with the
reason), and sets the fleet's CalibrationInfo and statuses; when no filter could be
calibrated, :func:`calibration_failed` says so and a new period starts on the next steps.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import TYPE_CHECKING

from ..core.errors import CalibrationError
from ..core.surrogate import CHANNELS
from ..schema import CalibrationInfo, FilterStatus
from .families import CalibrationContext
from .reference import kept_ships
from .rows import StepRows

if TYPE_CHECKING:
    from .fleet import FleetMonitor

__all__ = ["add_reference", "calibrate", "calibration_failed"]

log = logging.getLogger(__name__)


def add_reference(fm: FleetMonitor, rows: StepRows) -> None:
    """Keep step ``rows`` (of a fixed subset of the ships, by ``reference_samples``) for
    the calibration; calibrate once the reference period is complete."""
    cfg, ref = fm.cfg, fm.reference
    if ref.first is None:
        if cfg.calibration_start is not None and rows.k < cfg.calibration_start:
            return
        ref.start(rows.k, rows.ships.size, cfg.calibration_steps, cfg.reference_samples)
    ref.seen += rows.ships.size
    keep = kept_ships(fm.ship_ids[rows.ships], ref.keep_share)  # (m,)
    fm.consistency.accumulate(rows, fm.rings, fm.consistency.reference)
    if cfg.fused_test:
        fm.fused.add_reference(rows, keep, ref)
    fm.bank.add_reference(rows, keep, ref)
    fm.physical.add_reference(rows, keep, ref)
    if fm.tuning_on:
        fm.tuning.add_reference(rows, fm.rings, ref, cfg.warmup)
    if fm.sensor_on:
        fm.sensor.add_reference(rows, ref)
    assert ref.first is not None
    if rows.k - ref.first + 1 >= cfg.calibration_steps:
        ref.steps = (ref.first, rows.k)
        calibrate(fm)


def calibrate(fm: FleetMonitor) -> None:
    """Calibrate every family on the completed reference period: the fleet monitors, or
    (no filter calibrated) its calibration failed."""
    cfg, ref = fm.cfg, fm.reference
    # T: the steps a window of N fused samples spans, at the reference's ships per step
    # (all of them: ref.seen counts the samples of the ships the reference left out too)
    t_win = cfg.window / max(ref.seen / ref.n_steps, 1e-9)
    ctx = CalibrationContext(
        fm.fleet,
        ref,
        dict(lag_depth=cfg.lag_depth, max_lag=cfg.max_lag, window_steps=t_win),
    )
    n_ref, fused_error = ref.seen, None
    if cfg.fused_test:
        try:
            n_ref = fm.fused.calibrate(ctx)
        except CalibrationError as exc:
            fused_error = f"fused test not calibrated: {exc}"
            log.warning("fleet %s: %s", fm.fleet, fused_error)
            fm.fused.clear()
    cal_f = fm.fused.cal
    fm.fused.reset_learning()
    lags, reasons = fm.bank.calibrate(ctx)
    armax = [
        a
        for l in sorted(fm.bank.models)
        if (a := fm.bank.armax_check(fm.fleet, l, fm.descriptors.get(l), ref)) is not None
    ]
    phys_lags = fm.physical.calibrate(ctx)
    tuning_lags = fm.tuning.calibrate(ctx) if fm.tuning_on else [-1] * fm.n_filters
    if fm.sensor_on:
        fm.sensor.calibrate(ctx)
    # a filter is monitored if an alarm-family test covers it: its bank model, its twins
    # or its tuning test
    unmonitored = {
        l: "; ".join(
            [fm.bank.failures.get(l, "no samples in the reference period")]
            + ([fm.tuning.failures[l]] if l in fm.tuning.failures else [])
        )
        for l in range(fm.n_filters)
        if l not in fm.bank.cals and l not in fm.physical.cals and l not in fm.tuning.cals
    }
    dropped = _grouped(fm.fused.dropped, fm.bank.dropped)
    steps = ref.steps
    ref.clear()
    if len(unmonitored) == fm.n_filters:
        calibration_failed(fm, unmonitored, fused_error)
        return
    fm.calibration = CalibrationInfo(
        reference_steps=steps,
        n_samples=int(n_ref),
        p_fused=0 if cal_f is None else cal_f.p,
        p_bank=fm.bank.p,
        lag_depth_fused=-1 if cal_f is None else cal_f.lag_depth,
        lag_depth_bank=lags,
        lag_depth_physical=phys_lags,
        lag_depth_tuning=tuning_lags,
        sensor_untested={str(l): why for l, why in fm.sensor.failures.items()},
        lag_reason=(fused_error or "fused test off") if cal_f is None else cal_f.lag_reason,
        lag_reason_bank=reasons,
        window_steps=float(t_win),
        armax=armax,
        target=cfg.target,
        channels=[CHANNELS[c] for c in fm.fused.channels],
        ar_basis=cfg.ar_basis,
        dropped=dropped,
        unmonitored={str(l): r for l, r in unmonitored.items()},
    )
    fm.phase = "monitoring"
    fm.unmonitored, fm.calibration_error = unmonitored, None
    fm.gate.calibrated(fm.descriptors)
    status: dict[int, FilterStatus] = {
        l: "unmonitored" if l in unmonitored else "healthy" for l in range(fm.n_filters)
    }
    fm._set_status(status, summary=f"calibrated on steps {steps[0]}-{steps[1]}")
    for l, why in sorted(unmonitored.items()):
        log.warning("fleet %s filter %d: unmonitored: %s", fm.fleet, l, why)
    log.info(
        "fleet %s calibrated on steps %s: fused p=%d, I=%d (%s)",
        fm.fleet,
        steps,
        fm.calibration.p_fused,
        fm.calibration.lag_depth_fused,
        fm.calibration.lag_reason,
    )


def calibration_failed(
    fm: FleetMonitor, unmonitored: dict[int, str], fused_error: str | None
) -> None:
    """No filter could be calibrated: say so once, then collect a new reference period
    (the next steps; the options are kept)."""
    fm.calibration_failures += 1
    reasons = sorted(set(unmonitored.values()))
    fm.calibration_error = "; ".join(([fused_error] if fused_error else []) + reasons)
    log.warning(
        "fleet %s: calibration %d failed (%s); collecting a new reference period",
        fm.fleet,
        fm.calibration_failures,
        fm.calibration_error,
    )
    fm._forget_calibration()
    fm.unmonitored = unmonitored
    fm.phase = "calibration_failed"
    fm.cfg = dataclasses.replace(fm.cfg, calibration_start=None)
    fm._set_status(
        dict.fromkeys(range(fm.n_filters), "unmonitored"),
        summary=f"calibration failed: {fm.calibration_error}",
    )


def _grouped(fused: list[str], bank: dict[int, list[str]]) -> list[str]:
    """The dropped regressors as a few lines: the fused model's per rule, the bank's with the
    filters that share the list ("bank filters 0, 1: x:u1_surge, ...")."""
    out = [f"fused {x}" for x in fused]
    by_list: dict[tuple[str, ...], list[int]] = {}
    for l, xs in sorted(bank.items()):
        by_list.setdefault(tuple(xs), []).append(l)
    for names, ls in by_list.items():
        out.append(f"bank filters {', '.join(map(str, ls))}: {', '.join(names)}")
    return out
