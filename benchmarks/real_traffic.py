"""The monitor on recorded traffic: the packaged Solent AIS sample through CV trackers.

Per sensor setting (one shared AIS feed; independent coastal radars of sigma 20 m) the file is
replayed R times with the cycles' phase shifted by T / R (other cycles see other reports;
with radars, other noise), at the default options (cycle 10 s: warm-up 30 cycles, reference
150). Fault-free runs give every alarm-family test's false-alarm rate beside the binomial
95 % interval of its level; runs with a tracker fault (filter 2's white-acceleration
intensity x10 from t = 2400 s, after the reference) give the share of post-onset windows
that alarm and isolate filter 2, beside the detectability bound P1 of the detection
benchmark: the power of a clairvoyant 1-dof test whose non-centrality is the energy of what
the fault changed in filter 2's innovations over the window (the same replay without the
fault, run alongside). Filters left unmonitored are counted. The alarm family is the bank
and, for these trackers, the tuning test (``bank:l``, ``tuning:l``); each test is listed.

The fault kinds of real trackers (issue 20) each get a row too, per setting: filter 2's
process noise Q x10 and x0.1, its measurement noise R x4 and x0.25, a position bias of
2 sigma_R east and reports 2 cycles late in the sensor filter 2 uses (with the shared feed,
that feed: every filter sees it) -- the share of post-onset windows that alarm and isolate
filter 2 beside P1, and the share of detected windows that name the kind
(``tuning:2:q_scale``, ``sensor:2:bias_x``) with the true size inside the estimate's 95 %
interval. A heading bias has no row: these trackers measure no heading or course. The sensor
faults of the shared feed cannot be tested (every filter sees them alike; the row says so);
with radars, sensor 2 is cell 2's.

The 84-minute file holds four test windows (N = 2000); the R replays of one window see the
same ships, so they are replicates, not independent draws: each test's rate is also given
over the distinct windows (a window counts as fired if any replicate fired), which is what
the binomial interval can honestly be laid against. So the fault-free level is also
checked on synthetic traffic that follows the trackers' model (:func:`synthetic_traffic`:
60 CV ships at a time, 24 h, ~220 independent windows).

    python -m benchmarks.real_traffic            # 12 runs per setting and case, 4 per kind
    python -m benchmarks.real_traffic --quick    # 2 and 1 (what CI runs)
"""

from __future__ import annotations

import os

# Small stacked matrices: BLAS threads only contend on a 2-core machine (STYLE: 3-30x slower).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import dataclasses
import json
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from fdi_service.monitor import Monitor, MonitorConfig
from fdi_service.schema import Diagnosis, EstimateArrays
from vessel_sim.ais import AisReports, clean, read_reports
from vessel_sim.replay import AIS_SIGMA, Replay, ReplayConfig, parse_replay_fault, sample_path

SETTINGS: dict[str, float | None] = {"shared AIS": None, "radars 20 m": 20.0}
#: vessels at a time in the synthetic traffic (the Solent sample's busy cells hold ~70)
SYNTHETIC_SHIPS = 60
FAULT = "filter=2,param=accel_psd,change=x10,at=2400"
FAULTY = 2
ONSET = 2400.0


def kind_faults(radar: float | None) -> dict[str, tuple[str, str, float]]:
    """The fault-kind rows of one setting: name -> (replay spec, the raised test that names
    it, e.g. ``tuning:2:q_scale``, its true size). A sensor fault is in the sensor filter 2
    uses: cell 2's radar, or the shared feed (sensor 0)."""
    sigma = float(np.hypot(AIS_SIGMA, radar or 0.0))
    sensor = 0 if radar is None else FAULTY
    at = f"at={ONSET:g}"
    bias = float(f"{2 * sigma:.3g}")
    tun, sen = f"tuning:{FAULTY}", f"sensor:{FAULTY}"
    return {
        "Q x10": (f"filter={FAULTY},kind=q_scale,change=10,{at}", f"{tun}:q_scale", 10.0),
        "Q x0.1": (f"filter={FAULTY},kind=q_scale,change=0.1,{at}", f"{tun}:q_scale", 0.1),
        "R x4": (f"filter={FAULTY},kind=r_scale,change=4,{at}", f"{tun}:r_scale", 4.0),
        "R x0.25": (f"filter={FAULTY},kind=r_scale,change=0.25,{at}", f"{tun}:r_scale", 0.25),
        "bias 2 sigma_R": (
            f"sensor={sensor},kind=bias_x,change={bias},{at}",
            f"{sen}:bias_x",
            bias,
        ),
        "latency 2 cycles": (
            f"sensor={sensor},kind=latency,change=20,{at}",
            f"{sen}:latency",
            20.0,
        ),
    }


def sized(d: Diagnosis, named: str, size: float, l: int = FAULTY) -> bool:
    """Whether window ``d``'s estimate of filter l's fault ``named`` (``tuning:2:q_scale``,
    ``sensor:2:latency`` ...) holds its true ``size`` in its 95 % interval."""
    if named.startswith("tuning:"):
        t = next((t for t in d.tuning if t.filter_id == l), None)
        lo, hi = t.noise_scale_ci if t and t.noise_scale_ci else (0.0, 0.0)
        return lo <= size <= hi
    s = next((s for s in d.sensor if s.filter_id == l), None)
    if s is None:
        return False
    if named.endswith("latency"):
        return abs(s.latency - size) <= s.latency_ci
    if named.endswith("bias_psi"):
        return s.bias_psi is not None and abs(s.bias_psi - size) <= (s.bias_psi_ci or 0.0)
    return abs(s.bias_x - size) <= s.bias_ci[0]


def binomial_interval(n: int, p: float) -> tuple[float, float]:
    """The central 95 % interval of the rate of n Bernoulli(p) trials."""
    if n == 0:
        return (0.0, 1.0)
    return (float(stats.binom.ppf(0.025, n, p)) / n, float(stats.binom.ppf(0.975, n, p)) / n)


def synthetic_traffic(hours: float, ships: int, seed: int) -> AisReports:
    """AIS reports of traffic that follows the trackers' own model: ``ships`` vessels at a
    time in a 40 km square off the Solent, each a nearly-constant-velocity track (white
    acceleration of the replay's intensity, 0.01 m^2/s^3) reported every 2-12 s with the
    replay's AIS position noise (3 m); a ship that leaves the square is replaced by a new
    one (a new MMSI) at a random place. Fault-free windows of it are independent draws,
    unlike the replicates of the four windows of the recorded sample."""
    rng = np.random.default_rng(seed)
    side, q, dt = 40_000.0, ReplayConfig.accel_psd, 1.0
    n_t = int(hours * 3600 / dt)
    pos = rng.uniform(0, side, (ships, 2))
    speed, course = rng.uniform(2.0, 8.0, ships), rng.uniform(-np.pi, np.pi, ships)
    vel = np.stack([speed * np.cos(course), speed * np.sin(course)], axis=1)
    mmsi = np.arange(ships, dtype=np.int64) + 200_000_000
    next_report = rng.uniform(0, 12, ships)
    rows: list[Any] = []
    for k in range(n_t):
        t = k * dt
        vel += rng.normal(0.0, np.sqrt(q * dt), vel.shape)
        pos += vel * dt
        out = np.any((pos < 0) | (pos > side), axis=1)
        if out.any():  # replaced by a new ship
            n_out = int(out.sum())
            pos[out] = rng.uniform(0, side, (n_out, 2))
            sp, co = rng.uniform(2.0, 8.0, n_out), rng.uniform(-np.pi, np.pi, n_out)
            vel[out] = np.stack([sp * np.cos(co), sp * np.sin(co)], axis=1)
            mmsi[out] = mmsi.max() + 1 + np.arange(n_out)
        due = np.flatnonzero(next_report <= t)
        if due.size:
            xy = pos[due] + rng.normal(0.0, AIS_SIGMA, (due.size, 2))
            v = vel[due]
            sog, cog = np.hypot(v[:, 0], v[:, 1]), np.arctan2(v[:, 1], v[:, 0])
            rows.append(np.column_stack([mmsi[due], np.full(due.size, t), xy, sog, cog]))
            next_report[due] = t + rng.uniform(2.0, 12.0, due.size)
    a = np.concatenate(rows)
    lat0, lon0 = 50.6, -1.5
    lat = lat0 + a[:, 3] / 111_320.0
    lon = lon0 + a[:, 2] / (111_320.0 * np.cos(np.radians(lat0)))
    n = a.shape[0]
    return clean(
        AisReports(
            a[:, 0].astype(np.int64),
            1.45e9 + a[:, 1],
            lat,
            lon,
            a[:, 4],
            a[:, 5],
            np.full(n, np.nan),
            n,
            Counter(),
        )
    )


def replay_run(
    radar: float | None,
    run: int,
    runs: int,
    fault: str | None,
    reports: AisReports | None = None,
) -> dict[str, Any]:
    """One replay (of the packaged sample, or of ``reports``) through a fresh monitor: its
    windows and unmonitored filters; with a fault, also each step's share of the
    detectability bound (``lam``, see :func:`p1`) from the same replay without the fault
    run alongside."""
    if reports is None:
        reports = clean(read_reports(sample_path()))
    cfg = ReplayConfig(cycle=10.0, radar_noise=radar, seed=run, phase=run * 10.0 / runs)
    faults = [parse_replay_fault(fault)] if fault else []
    rp = Replay(reports, dataclasses.replace(cfg, faults=faults))
    nominal = Replay(reports, cfg) if faults else None
    m = Monitor(MonitorConfig())
    for d in rp.descriptors():
        m.add_descriptor(d)
    windows: list[Diagnosis] = []
    lam: list[tuple[float, float]] = []  # (time [s], the step's non-centrality)
    while not rp.done:
        step = rp.step()
        if nominal is not None:
            lam.append((step.time, _noncentrality(step.estimates, nominal.step().estimates)))
        for b in step.estimates:
            windows += m.ingest(b)
    fm = m.fleets[cfg.fleet]
    untested = fm.calibration.sensor_untested if fm.calibration is not None else {}
    return {
        "windows": windows,
        "unmonitored": dict(fm.unmonitored),
        "phase": fm.phase,
        "lam": lam,
        "sensor_untested": [f"filter {l}: {why}" for l, why in untested.items()],
    }


def _noncentrality(faulty: list[EstimateArrays], nominal: list[EstimateArrays]) -> float:
    """Sum over filter 2's measured ships of (e_f - e_n)^T S_n^-1 (e_f - e_n): the energy of
    what the fault changed in its innovations (the detection benchmark's bound)."""
    f, n = faulty[FAULTY], nominal[FAULTY]
    if not f.ship_ids.size:
        return 0.0
    ok = n.measured_mask & np.isin(n.ship_ids, f.ship_ids)
    fi = np.searchsorted(f.ship_ids, n.ship_ids[ok])
    de = f.innovation[fi] - n.innovation[ok]
    sol = np.linalg.solve(n.innovation_cov[ok], de[..., None])[..., 0]
    return float(np.einsum("ni,ni->", de, sol))


def p1(lam: float, alpha: float = 0.01, n_filters: int = 4) -> float:
    """Power of the clairvoyant 1-dof test with non-centrality lam at alpha / L (the
    detection benchmark's bound P1)."""
    crit = stats.chi2.isf(alpha / n_filters, 1)
    return float(stats.ncx2.sf(crit, 1, lam)) if lam > 0 else alpha / n_filters


def summarise(
    runs: list[dict[str, Any]],
    faulty: bool,
    named_as: str | None = None,
    size: float = 1.0,
) -> dict[str, Any]:
    """Rates per test (fault-free) or the detect-and-isolate share (faulty); with the test
    ``named_as`` that names the fault (``tuning:2:q_scale``), also the share of detected
    windows that raise it with the true ``size`` inside the estimate's interval."""
    fired: dict[str, int] = defaultdict(int)
    tested: dict[str, int] = defaultdict(int)
    level: dict[str, float] = {}
    distinct: dict[str, dict[int, bool]] = defaultdict(dict)
    n_win = alarms = hits = post = named = n_sized = 0
    bounds: list[float] = []
    isolated: Counter[str] = Counter()
    for r in runs:
        for d in r["windows"]:
            n_win += 1
            alarms += d.alarm
            tested_now = [("bank", b) for b in d.bank] + [("tuning", t) for t in d.tuning]
            for family, b in tested_now + [("sensor", s) for s in d.sensor]:
                key = f"{family}:{b.filter_id}"
                tested[key] += 1
                fired[key] += b.exceeded
                level[key] = b.alpha
                w = distinct[key]
                w[d.window_index] = w.get(d.window_index, False) or b.exceeded
            if faulty and d.window_start >= ONSET:
                post += 1
                hit = d.alarm and d.isolated[:1] == [FAULTY]
                hits += hit
                isolated[",".join(map(str, d.isolated)) or "-"] += 1
                if hit and named_as is not None and named_as in d.raised_by:
                    named += 1
                    n_sized += sized(d, named_as, size)
                lam = sum(x for t, x in r["lam"] if d.window_start <= t <= d.window_end)
                bounds.append(p1(lam))
    out: dict[str, Any] = {
        "runs": len(runs),
        "windows": n_win,
        "unmonitored": sum(len(r["unmonitored"]) for r in runs),
        "alarm_rate": alarms / max(n_win, 1),
        "alarm_interval": binomial_interval(n_win, 0.01),
    }
    if faulty:
        out["post_onset_windows"] = post
        out["detect_isolate"] = hits / max(post, 1)
        out["P1"] = float(np.mean(bounds)) if bounds else 0.0
        out["isolated"] = dict(isolated)
        out["sensor_untested"] = sorted({w for r in runs for w in r["sensor_untested"]})
        if named_as is not None:
            out["named"] = named / max(hits, 1)
            out["sized"] = n_sized / max(hits, 1)
    else:
        out["tests"] = {
            k: {
                "windows": tested[k],
                "rate": fired[k] / tested[k],
                "alpha": level[k],
                "interval": binomial_interval(tested[k], level[k]),
                "distinct_windows": len(distinct[k]),
                "distinct_fired": sum(distinct[k].values()),
            }
            for k in sorted(tested)
        }
    return out


def _print_tests(summary: dict[str, Any]) -> None:
    """One line per alarm-family test: its fault-free rate beside its binomial interval."""
    for k, t in summary["tests"].items():
        inside = t["interval"][0] <= t["rate"] <= t["interval"][1]
        print(
            f"  {k}: {t['rate']:.3f} of {t['windows']} at level {t['alpha']:.4f} "
            f"(interval {t['interval'][0]:.3f}-{t['interval'][1]:.3f}) "
            f"{'inside' if inside else 'OUTSIDE'}; fired in {t['distinct_fired']} of "
            f"{t['distinct_windows']} distinct windows"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 runs per setting and case")
    ap.add_argument("--runs", type=int, default=None)
    ap.add_argument(
        "--kind-runs",
        type=int,
        default=None,
        help="runs per fault kind and setting (default 4; --quick: 1; 0: no fault-kind rows)",
    )
    ap.add_argument(
        "--fault",
        default=FAULT,
        help=f"the tracker fault of the faulty runs (filter 2, onset 2400 s; default {FAULT})",
    )
    ap.add_argument(
        "--synthetic-hours",
        type=float,
        default=None,
        help="hours of synthetic model-following traffic for the fault-free level check "
        "(default 24: ~220 windows; --quick: 6)",
    )
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    a = ap.parse_args(argv)
    runs = a.runs or (2 if a.quick else 12)
    kind_runs = a.kind_runs if a.kind_runs is not None else (1 if a.quick else 4)
    hours = a.synthetic_hours or (6.0 if a.quick else 24.0)
    t0 = time.perf_counter()
    if parse_replay_fault(a.fault).filter_id != FAULTY or parse_replay_fault(a.fault).at != ONSET:
        ap.error(f"--fault must name filter {FAULTY} with at={ONSET:g}")
    result: dict[str, Any] = {"runs": runs, "fault": a.fault, "settings": {}}
    for name, radar in SETTINGS.items():
        per: dict[str, Any] = {}
        for case, fault in (("fault-free", None), ("faulty", a.fault)):
            done = []
            for i in range(runs):
                done.append(replay_run(radar, i, runs, fault))
                print(
                    f"[{time.perf_counter() - t0:6.1f} s] {name}, {case}: run {i + 1}/{runs}, "
                    f"{len(done[-1]['windows'])} windows",
                    flush=True,
                )
            per[case] = summarise(done, fault is not None)
        kinds: dict[str, Any] = {}
        for label, (spec, named_as, size) in (kind_faults(radar) if kind_runs else {}).items():
            done = [replay_run(radar, i, kind_runs, spec) for i in range(kind_runs)]
            kinds[label] = {"fault": spec, **summarise(done, True, named_as, size)}
            print(
                f"[{time.perf_counter() - t0:6.1f} s] {name}, {label}: {kind_runs} run(s)",
                flush=True,
            )
        per["kinds"] = kinds
        result["settings"][name] = per
    traffic = synthetic_traffic(hours, SYNTHETIC_SHIPS, seed=1)
    syn = replay_run(None, 0, 1, None, reports=traffic)
    print(
        f"[{time.perf_counter() - t0:6.1f} s] synthetic CV traffic, {hours:g} h, "
        f"{SYNTHETIC_SHIPS} ships at a time: {len(syn['windows'])} windows",
        flush=True,
    )
    result["synthetic"] = {"hours": hours, "ships": SYNTHETIC_SHIPS, **summarise([syn], False)}
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    for name, per in result["settings"].items():
        ff, fy = per["fault-free"], per["faulty"]
        lo, hi = ff["alarm_interval"]
        print(
            f"\n{name}: {ff['windows']} fault-free windows, alarm rate {ff['alarm_rate']:.3f} "
            f"(alpha 0.01: 95 % interval {lo:.3f}-{hi:.3f}); "
            f"unmonitored filters {ff['unmonitored']}"
        )
        _print_tests(ff)
        target = "met" if fy["detect_isolate"] >= 0.9 * fy["P1"] else "NOT met"
        print(
            f"  {a.fault}: detected and isolated in {fy['detect_isolate']:.3f} of "
            f"{fy['post_onset_windows']} post-onset windows; bound P1 {fy['P1']:.3f} "
            f"(target >= 0.9 P1 where P1 >= 0.5: "
            f"{target if fy['P1'] >= 0.5 else 'P1 < 0.5, no target'})"
        )
        for label, k in per["kinds"].items():
            target = (
                ("met" if k["detect_isolate"] >= 0.9 * k["P1"] else "NOT met")
                if k["P1"] >= 0.5
                else "P1 < 0.5, no target"
            )
            named = (
                f"; named {k['named']:.2f}, size inside its interval {k['sized']:.2f} "
                "of the detected"
                if "named" in k
                else ""
            )
            why = [w for w in k["sensor_untested"] if w.startswith(f"filter {FAULTY}:")]
            if k["detect_isolate"] == 0 and why and "sensor" in k["fault"]:
                named += f"; sensor test of {why[0]}"
            print(
                f"  {label} ({k['fault']}): detected and isolated {k['detect_isolate']:.2f} of "
                f"{k['post_onset_windows']}, P1 {k['P1']:.2f} ({target}){named}; isolated "
                f"{k['isolated']}"
            )
    sy = result["synthetic"]
    lo, hi = sy["alarm_interval"]
    print(
        f"\nsynthetic CV traffic ({sy['hours']:g} h, {sy['ships']} ships at a time, shared "
        f"feed; windows independent): {sy['windows']} windows, alarm rate "
        f"{sy['alarm_rate']:.3f} (alpha 0.01: 95 % interval {lo:.3f}-{hi:.3f}); "
        f"unmonitored filters {sy['unmonitored']}"
    )
    _print_tests(sy)
    a.out.mkdir(parents=True, exist_ok=True)
    name = "real_traffic_quick.json" if a.quick else "real_traffic.json"
    (a.out / name).write_text(json.dumps(result, indent=1) + "\n")
    print(f"\nwrote {a.out / name} ({result['wall_s']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
