"""The decision of one window: family-wise levels, evidence ranking, isolation, status, summary.

The alarm families share alpha (Bonferroni across and within them): the bank, the
physical-parameter test when on, the tuning test where it runs, the fused global test when
it joins (``fused_alarm``, once validated). Isolated filters are those with a fired test of
the alarm families, ranked by their most significant test's Bonferroni-adjusted p-value;
``raised_by`` lists the fired tests (``bank:2``, ``physical:2:d11``, ``tuning:2``,
``global``); a tuning test whose change one noise scaling explains says which
(``tuning:2:q_scale``, ``tuning:2:r_scale``); so does a sensor test (``sensor:2:bias_x``,
``sensor:2:latency``), unless the strongest sensor test explains it. If only the fused
test fired, the rules whose min-max (else sensitivity) test fired are isolated. Without an
alarm the summary says which parameter changes the window could have revealed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..schema import (
    FilterStatus,
    FilterTestResult,
    PhysicalTestResult,
    SensorTestResult,
    TuningTestResult,
)
from .config import MonitorConfig
from .families.fused import FusedOutcome
from .results import log_pvalue

__all__ = ["BLIND_CHANGE", "Decision", "Levels", "decide", "levels"]

#: a parameter whose smallest detectable change exceeds this is reported as not revealed
BLIND_CHANGE = 0.05
#: an estimated parameter change this large is no model error (FaultCommand's own range for
#: a parameter fault is (-50 %, 50 %)): the summary says the fault is of another kind
PLAUSIBLE_CHANGE = 0.5


@dataclass(frozen=True)
class Levels:
    """The window's levels: per alarm family (``family``), per filter's detection test
    (``detection``) and per rule's isolation test (``isolation``) [-]."""

    family: float
    detection: float
    isolation: float


def levels(
    cfg: MonitorConfig, n_filters: int, tuning: bool = False, sensor: bool = False
) -> Levels:
    """The Bonferroni levels of the alarm families (module docstring); ``tuning``,
    ``sensor``: whether the fleet runs the tuning and the sensor tests."""
    n_fam = 1 + int(cfg.physical) + int(tuning) + int(sensor) + int(cfg.fused_alarm)
    a_fam = cfg.alpha / n_fam
    return Levels(a_fam, a_fam / n_filters, cfg.alpha / n_filters)


@dataclass(frozen=True)
class Decision:
    """Whether the window alarms, the isolated filters (ranked), the fired tests, every
    filter's new status and the one-line summary."""

    alarm: bool
    isolated: list[int]
    raised_by: list[str]
    status: dict[int, FilterStatus]
    summary: str


def decide(
    cfg: MonitorConfig,
    n_filters: int,
    bank: list[FilterTestResult],
    physical: list[PhysicalTestResult],
    fused: FusedOutcome,
    fused_joins: bool,
    tuning: list[TuningTestResult] | None = None,
    sensor: list[SensorTestResult] | None = None,
) -> Decision:
    """The decision from the window's tests (module docstring); ``fused_joins``: whether the
    fused global test is part of the alarm family in this window."""
    # evidence: every fired test of the alarm families, ranked by its Bonferroni-adjusted
    # p-value p alpha / alpha_test (log, so that p-values that underflow still rank)
    evidence: list[tuple[float, int, str]] = [
        (log_pvalue(r) - np.log(r.alpha / cfg.alpha), r.filter_id, f"bank:{r.filter_id}")
        for r in bank
        if r.exceeded
    ]
    if cfg.physical:
        evidence += [
            (
                log_pvalue(r) - np.log(r.alpha / cfg.alpha),
                r.filter_id,
                f"physical:{r.filter_id}:{r.param}",
            )
            for r in physical
            if r.exceeded
        ]
    evidence += [
        (
            log_pvalue(r) - np.log(r.alpha / cfg.alpha),
            r.filter_id,
            f"tuning:{r.filter_id}" + (f":{r.noise_kind}" if r.noise_kind else ""),
        )
        for r in tuning or []
        if r.exceeded
    ]
    evidence += [
        (
            log_pvalue(r) - np.log(r.alpha / cfg.alpha),
            r.filter_id,
            f"sensor:{r.filter_id}" + (f":{r.fault_kind}" if r.fault_kind else ""),
        )
        for r in sensor or []
        if r.exceeded and r.explained_by is None
    ]
    evidence.sort()
    isolated = list(dict.fromkeys(l for _, l, _ in evidence))
    g = fused.global_
    fused_raised = g is not None and g.exceeded and fused_joins
    raised = (["global"] if fused_raised else []) + [e for *_, e in evidence]
    alarm = bool(raised)
    if alarm and not isolated:
        for family, results in (("minmax", fused.minmax), ("sensitivity", fused.sensitivity)):
            fired = sorted((r for r in results if r.exceeded), key=log_pvalue)
            isolated = [r.filter_id for r in fired]
            if isolated:
                raised += [f"{family}:{l}" for l in isolated]
                break
    status: dict[int, FilterStatus] = {
        l: ("faulty" if l in isolated else "healthy") for l in range(n_filters)
    }
    text = summary(alarm, isolated, raised, physical, tuning or [], sensor or [])
    return Decision(alarm, isolated, raised, status, text)


#: the noise kinds' names in a summary
NOISE_NAMES = {"q_scale": "process noise", "r_scale": "measurement noise"}


def noise_text(r: TuningTestResult) -> str:
    """'process noise x9.8 (x6.1-x15.7)' of a tuning test that names its noise."""
    assert r.noise_kind is not None and r.noise_scale is not None and r.noise_scale_ci
    lo, hi = r.noise_scale_ci
    return (
        f"{NOISE_NAMES[r.noise_kind]} x{r.noise_scale:.2g} "
        f"({'<=' if lo <= 2.0**-6 else ''}x{lo:.2g}-{'>=' if hi >= 2.0**6 else ''}x{hi:.2g})"
    )


def summary(
    alarm: bool,
    isolated: list[int],
    raised: list[str],
    physical: list[PhysicalTestResult],
    tuning: list[TuningTestResult] | None = None,
    sensor: list[SensorTestResult] | None = None,
) -> str:
    """The window's one-line summary: what fired and what was isolated, each isolated
    filter's estimated parameter change or noise factor, or what the window could have
    revealed."""
    if not alarm:
        return "no fault detected" + detectability(physical)
    if isolated:
        text = f"fault detected by {', '.join(raised)}; isolated filter(s) " + ", ".join(
            map(str, isolated)
        )
    else:
        text = "fault detected by the fused global test; no filter isolated"
    for l in isolated:
        fired_p = [p for p in physical if p.filter_id == l and p.exceeded]
        if fired_p:
            best = max(fired_p, key=lambda p: p.statistic)
            change = f"{best.param} off by {100 * best.delta:+.2f} % (±{100 * best.delta_ci:.2f} %)"
            if abs(best.delta) < PLAUSIBLE_CHANGE:
                text += f"; filter {l}: {change}"
            else:  # e.g. the onset of a sensor bias: the twins' scores follow the jump
                text += (
                    f"; filter {l}: its model's parameters would have to change beyond any "
                    f"model error ({change}): not a model-parameter fault"
                )
        named = [r for r in tuning or [] if r.filter_id == l and r.exceeded and r.noise_kind]
        if named:
            text += f"; filter {l}: {noise_text(named[0])}"
        fired_s = [r for r in sensor or [] if r.filter_id == l and r.exceeded and r.fault_kind]
        if fired_s:
            text += f"; {sensor_text(fired_s[0])}"
    return text


def sensor_text(r: SensorTestResult) -> str:
    """'sensor 2: 5.1 m east bias (±0.4 m)', 'sensor 2: heading bias 0.4° (±0.05°)' (the
    angle channel: course where the filter measures course) or 'sensor 2: reports 2.1 s
    late (±0.6 s)'."""
    if r.fault_kind == "latency":
        return f"sensor {r.filter_id}: reports {r.latency:.2g} s late (±{r.latency_ci:.2g} s)"
    if r.fault_kind == "bias_psi" and r.bias_psi is not None and r.bias_psi_ci is not None:
        deg, ci_deg = np.degrees(r.bias_psi), np.degrees(r.bias_psi_ci)
        return f"sensor {r.filter_id}: heading bias {deg:.2g}° (±{ci_deg:.2g}°)" + _mirrors(r)
    east = r.fault_kind == "bias_x"
    b, ci = (r.bias_x, r.bias_ci[0]) if east else (r.bias_y, r.bias_ci[1])
    way = ("east" if b >= 0 else "west") if east else ("north" if b >= 0 else "south")
    return f"sensor {r.filter_id}: {abs(b):.2g} m {way} bias (±{ci:.2g} m)" + _mirrors(r)


def _mirrors(r: SensorTestResult) -> str:
    """', or the opposite in sensor 3 (...)' where a mirrored test says it could be that."""
    if not r.mirrored_by:
        return ""
    who = ", ".join(map(str, r.mirrored_by))
    return (
        f", or the opposite bias in sensor {who} (they share their ships: the tests cannot "
        "tell which)"
    )


def detectability(physical: list[PhysicalTestResult]) -> str:
    """What this window could have revealed: per parameter the smallest change (best filter)."""
    best: dict[str, float] = {}
    for p in physical:
        best[p.param] = min(best.get(p.param, np.inf), p.detectable)
    if not best:
        return ""
    ranked = sorted(best.items(), key=lambda kv: kv[1])
    seen = ", ".join(f"{k} {100 * v:.2g} %" for k, v in ranked if v <= BLIND_CHANGE)
    blind = [k for k, v in best.items() if v > BLIND_CHANGE]
    text = f"; this window detects (90 %) changes of at least {seen}" if seen else ""
    if blind:
        text += f"; this traffic cannot reveal changes of {', '.join(sorted(blind))} under 5 %"
    return text
