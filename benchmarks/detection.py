"""Seeded Monte Carlo of the method through the service's own monitor and core code.

One *realisation* is a fleet (supply vessel, Ts = 1 s, 8 ships, 2x2 grid) on a circle or a
figure-eight, with independent or shared sensors, monitored from its first step by two
:class:`fdi_service.monitor.FleetMonitor` instances with the service's defaults (warm-up 300
steps, a reference of 1500 steps, alpha = 1 %): one with residual target Z, the
own-measurement bank and the physical-parameter test, one with target F and the own-output
bank. When both are calibrated, a filter is drawn at random and *forked*
(:meth:`fdi_service.models.kalman.GridKalmanFilters.fork`): one copy per fault variant
(parameter m11, d11, d22 or d33 off by delta), run on that filter's own measurements.
Every variant's primary residuals go through the monitor's calibrated models and its
decision code (:meth:`FleetMonitor.diagnose`), with the other filters' sums shared.
So each realisation gives, per window, one fault-free run and one faulty run per
(parameter, delta) on common random numbers; windows are tumbling groups of four blocks of
500 samples (N = 2000) and the first block of each group (N = 500).

For every faulty window it also computes the detectability bound of docs/corrections.md:
lambda = sum_k de_k^T S_k^-1 de_k, de = the faulty variant's innovations minus the nominal
filter's on the same data, and P1 = P(chi2_1(lambda) > chi2_1,1-alpha/L).

    python -m benchmarks.detection --quick   # CI (< 5 min): calibration, d11 and d33 at 1 %
    python -m benchmarks.detection           # the full study (30-45 min on 2 cores, by load)

After the model parameters it runs the faults real trackers have -- Q and R mistuned, a cell
sensor's position and heading bias, its latency -- beside them (benchmarks/fault_kinds.py,
its own table and JSON; ``--no-kinds`` leaves them out, ``python -m benchmarks.fault_kinds``
runs them alone).

Runs are windows: the windows of one realisation share its reference (their test
statistics are correlated through it), so the binomial intervals printed are a little too
narrow; the number of realisations is printed with them.
"""

from __future__ import annotations

import os

# Small stacked matrices: BLAS threads only contend on a 2-core machine (STYLE: 3-30x slower).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import stats

from fdi_service.core.body_frame import body_regressors
from fdi_service.core.consistency import WHITENESS_LAGS, ConsistencySums
from fdi_service.core.null import LearnedNull
from fdi_service.core.surrogate import HISTORY
from fdi_service.models.kalman import GridKalmanFilters
from fdi_service.models.twins import score
from fdi_service.monitor import (
    FleetMonitor,
    MonitorConfig,
    TrackRings,
    WindowSums,
    learning_ratio,
    validation_ratio,
)
from fdi_service.monitor.rows import StepRows
from fdi_service.schema import PHYSICAL_PARAMETERS, Diagnosis, FilterTestResult
from vessel_sim.fleet import Fleet, FleetConfig

from . import fault_kinds
from .detection_report import (
    DELTAS,
    PARAMS,
    L,
    Record,
    _ci,
    _plots,
    _rate,
    decisions,
    p1,
    report,
)

Array = npt.NDArray[np.float64]
_WLAG = max(WHITENESS_LAGS)


@dataclass(frozen=True)
class Job:
    path: str
    shared: bool
    seed: int
    variants: tuple[tuple[str, float], ...]
    blocks: int  # tumbling blocks of 500 samples after the reference
    faulty: int  # the filter whose variants run (balanced over realisations)
    every_block: bool = False  # N = 500 on every block, not only the first of each group
    options: tuple[tuple[str, str], ...] = ()  # MonitorConfig overrides (--set)
    physical: bool = True


def _logp(stat: npt.ArrayLike, dof: npt.ArrayLike) -> list[float]:
    return [float(v) for v in np.atleast_1d(stats.chi2.logsf(stat, dof))]


def _record(d: Diagnosis, rec: Record, which: str, learned: LearnedNull) -> None:
    """Fill ``rec`` with the tests of diagnosis ``d`` (``which`` = "Z" or "F" monitor;
    ``learned``: the fused null it was tested on)."""
    nan = float("nan")
    g = d.global_
    assert g is not None, "the detection benchmark runs with the fused test on"

    def per_filter(results: list[FilterTestResult]) -> list[float]:
        """log p per filter; NaN for a filter whose rule the window's fused tests left out."""
        by = {r.filter_id: r for r in results}
        return [_logp(by[l].statistic, by[l].dof)[0] if l in by else nan for l in range(L)]

    rec.fused[which] = {
        "global": [_logp(g.statistic, g.dof)[0], g.statistic, g.dof],
        "scale": [d.fused_scale or 1.0],
        "ratio": [d.fused_ratio or float("nan")],
        "null": [learned.count, learned.log_mean, learned.log_sd] if learned.count else [0],
        "minmax": per_filter(d.minmax),
        "sensitivity": per_filter(d.sensitivity),
    }
    bank = {r.filter_id: r for r in d.bank}
    stat = [bank[l].statistic if l in bank else nan for l in range(L)]
    dof = next((r.dof for r in d.bank), 6)
    rec.bank[which] = _logp(stat, dof)
    rec.bank_stat[which] = stat
    rec.bank_dof[which] = dof
    if which != "Z":
        return
    phys = {(p.filter_id, p.param): p for p in d.physical}
    names = PHYSICAL_PARAMETERS
    ps = np.array(
        [[phys[l, q].statistic if (l, q) in phys else nan for q in names] for l in range(L)]
    )
    rec.phys_stat = ps.tolist()
    rec.phys = stats.chi2.logsf(ps, 1).tolist()
    # the monitor's levels (weighted Bonferroni), as shares of the family's alpha
    lv = np.array([[phys[l, q].alpha if (l, q) in phys else nan for q in names] for l in range(L)])
    rec.phys_logw = np.log(lv / np.nansum(lv)).tolist()
    rec.phys_delta = [
        [phys[l, q].delta if (l, q) in phys else nan for q in names] for l in range(L)
    ]
    cons = {c.filter_id: c for c in d.consistency}
    rec.nis = [
        float(np.log(max(cons[l].nis_p_value, 1e-300))) if l in cons else nan for l in range(L)
    ]
    rec.mse = [
        float(np.log(max(cons[l].mse_p_value, 1e-300))) if l in cons else nan for l in range(L)
    ]
    rec.alarm = d.alarm
    rec.isolated = d.isolated[0] if d.isolated else -1


@dataclass
class _VariantSums:
    """One block of every variant: its own WindowSums (the fused sums and the faulty filter's
    entries, filled by the monitor's own families' ``add_rows``) and the bound's lambda."""

    v: int
    sums: list[WindowSums] = field(init=False)
    lam: Array = field(init=False)  # the bound's lambda per variant

    def __post_init__(self) -> None:
        self.sums = [WindowSums() for _ in range(self.v)]
        self.lam = np.zeros(self.v)


def _variant_blocks(
    nominal: WindowSums, acc: _VariantSums, faulty: int, with_rest: bool
) -> list[WindowSums]:
    """Per variant, the nominal block with the faulty filter's (and the fused) sums swapped
    for the variant's; ``with_rest`` also swaps its consistency and physical sums."""
    out = []
    for var in acc.sums:
        blk = replace(
            nominal,
            fused_sum=var.fused_sum,
            fused_gram=var.fused_gram,
            fused_outer=var.fused_outer,
            fused_n=var.fused_n,
            bank_sum={**nominal.bank_sum, **var.bank_sum},
            bank_gram={**nominal.bank_gram, **var.bank_gram},
            bank_n={**nominal.bank_n, **var.bank_n},
            consistency=dict(nominal.consistency),
            phys_sum=dict(nominal.phys_sum),
            phys_gram=dict(nominal.phys_gram),
            phys_n=dict(nominal.phys_n),
        )
        if with_rest:
            if faulty in var.consistency and var.consistency[faulty].n:
                blk.consistency[faulty] = var.consistency[faulty]
            blk.phys_sum.update(var.phys_sum)
            blk.phys_gram.update(var.phys_gram)
            blk.phys_n.update(var.phys_n)
        out.append(blk)
    return out


def _configure(cfg: MonitorConfig, options: tuple[tuple[str, str], ...]) -> MonitorConfig:
    """``--set key=value`` overrides of the monitor's options (both monitors)."""
    out = cfg
    for key, text in options:
        if not hasattr(cfg, key) or key in ("window", "stride", "target", "bank_target"):
            raise SystemExit(f"--set {key}: not an option the benchmark can change")
        cur = getattr(cfg, key)
        val: object
        if isinstance(cur, tuple):
            val = tuple(text.split(","))
        elif isinstance(cur, bool):
            val = text.lower() in ("1", "true", "yes", "on")
        elif key in ("lag_depth", "calibration_start"):
            val = None if text.lower() == "none" else int(text)
        elif isinstance(cur, int):
            val = int(text)
        elif isinstance(cur, float):
            val = float(text)
        else:
            val = text
        out = replace(out, **{key: val})  # type: ignore[arg-type]
    return out


def run(job: Job) -> list[Record]:
    """One realisation: its fault-free and faulty windows (module docstring)."""
    fleet = Fleet(FleetConfig(ships=8, path=job.path, seed=job.seed, shared_sensors=job.shared))
    faulty = job.faulty
    descs = fleet.descriptors()
    base = _configure(MonitorConfig(window=500), job.options)
    mz = FleetMonitor("z", replace(base, physical=job.physical), descs)
    mf = FleetMonitor("f", replace(base, target="F", bank_target="output"), descs)
    mons = {"Z": mz, "F": mf}
    _calibrate(fleet, mons)
    scales = _validate(fleet, mons)
    models = [fleet.cfg.vessel.changed(p, d) for p, d in job.variants]
    nv = len(models)
    if not isinstance(fleet.filters, GridKalmanFilters):
        raise SystemExit("the benchmark forks Kalman filters; run it with local_filter='kf'")
    vkf = fleet.filters.fork(faulty, models)
    vr: TrackRings = mz.rings.replicate(faulty, nv)
    ns = mz.ship_ids.size
    acc = {w: _VariantSums(nv) for w in mons}
    lags = np.array(WHITENESS_LAGS)
    blocks: dict[str, list[tuple[WindowSums, list[WindowSums]]]] = {w: [] for w in mons}
    lam_blocks: list[Array] = []
    out: list[Record] = []
    while len(lam_blocks) < job.blocks:
        res = fleet.step()
        k = res.step
        before = {w: m.windows.open for w, m in mons.items()}
        for m in mons.values():
            for e in res.estimates:
                m.ingest(e)
        if mz.ship_ids.size != ns:
            raise RuntimeError("a ship appeared after the reference; the benchmark assumes not")
        vout = vkf.step(
            np.repeat(res.z[faulty][None], nv, axis=0),
            res.u,
            np.repeat(res.coverage[faulty][None], nv, axis=0),
        )
        sel = np.nonzero(vout.tracked[0])[0]
        idx = mz.slots.find(sel.astype(np.int64))
        z_var = np.zeros((nv, ns, 3))
        s_var = np.tile(np.eye(3), (nv, ns, 1, 1))
        for v in range(nv):
            z_var[v, idx] = vr.push(
                v,
                idx,
                k,
                vout.y_pred[v, sel],
                vout.innovation[v, sel],
                vout.innovation_cov[v, sel],
                res.u[sel],
            )
        s_var[:, idx] = vout.innovation_cov[:, sel]
        valid = mz.last_valid
        ships = np.nonzero(valid.any(axis=0))[0]
        if ships.size:
            _accumulate(mons, acc, vr, z_var, s_var, valid, ships, faulty, lags)
        if mz.windows.open is not before["Z"]:
            for w, m in mons.items():
                if m.windows.open is before[w]:
                    raise RuntimeError("the two monitors closed blocks at different steps")
                blocks[w].append(
                    (
                        m.windows.blocks[-1],
                        _variant_blocks(m.windows.blocks[-1], acc[w], faulty, w == "Z"),
                    )
                )
            lam_blocks.append(acc["Z"].lam)
            acc = {w: _VariantSums(nv) for w in mons}
    out.extend(_diagnose_windows(job, mons, blocks, lam_blocks, scales))
    return out


def _diagnose_windows(
    job: Job,
    mons: dict[str, FleetMonitor],
    blocks: dict[str, list[tuple[WindowSums, list[WindowSums]]]],
    lam_blocks: list[Array],
    scales: dict[str, dict[int, LearnedNull]],
) -> list[Record]:
    """Every run's windows through the monitors' own decision (FleetMonitor.diagnose)."""
    out: list[Record] = []
    faulty, nv = job.faulty, len(job.variants)
    # N = 2000: tumbling groups of four blocks; N = 500: the first block of each group (as
    # many runs as N = 2000, and a quarter of the diagnoses of every block). The fused
    # factor keeps learning from each run's own alarm-free windows, the nominal's and every
    # variant's apart, as a service watching that stream would (fused_learning_steps; with
    # N = 500 from a quarter of the windows a service sees)
    for n_blocks in (1, 4):
        learned = {w: [scales[w][n_blocks]] * (1 + nv) for w in mons}
        step = 1 if n_blocks == 1 and job.every_block else 4
        for start in range(0, job.blocks - 3 if step == 4 else job.blocks, step):
            sl = slice(start, start + n_blocks)
            lam = np.sum(lam_blocks[sl], axis=0)
            recs = [Record(job.path, job.shared, job.seed, 500 * n_blocks, faulty, None, 0.0, 0.0)]
            recs += [
                Record(job.path, job.shared, job.seed, 500 * n_blocks, faulty, p, d, float(lam[v]))
                for v, (p, d) in enumerate(job.variants)
            ]
            for w, m in mons.items():
                part = blocks[w][sl]
                sums = [WindowSums.merged([b[0] for b in part], start)]
                sums += [WindowSums.merged([b[1][v] for b in part], start) for v in range(nv)]
                for i, win in enumerate(sums):
                    m.fused.learned = learned[w][i]
                    m.fused.scale = learned[w][i].factor
                    d = m.diagnose(win)
                    _record(d, recs[i], w, learned[w][i])
                    learned[w][i] = _learn(m, d, learned[w][i])
            out.extend(recs)
    return out


def _calibrate(fleet: Fleet, mons: dict[str, FleetMonitor]) -> None:
    """Run the fleet until every monitor is calibrated."""
    for _ in range(10_000):
        res = fleet.step()
        for m in mons.values():
            for e in res.estimates:
                m.ingest(e)
        if all(m.phase == "monitoring" for m in mons.values()):
            return
    raise RuntimeError("the monitors never calibrated")


def _learn(m: FleetMonitor, d: Diagnosis, state: LearnedNull) -> LearnedNull:
    """``state`` after window ``d``, by the monitor's learning rule (monitor.learning_ratio)."""
    ratio = learning_ratio(m.cfg, d, m.ref_steps[1])
    return state if ratio is None else state.add(ratio)


def _validate(fleet: Fleet, mons: dict[str, FleetMonitor]) -> dict[str, dict[int, LearnedNull]]:
    """Run the fleet through the monitors' fused validation period, fault-free; return each
    monitor's validation (core.null.LearnedNull: the factor and the learned null) for
    windows of 1 and 4 blocks (N = 500 and 2000), measured as a service configured with
    that N measures it."""
    blocks: dict[str, list[WindowSums]] = {w: [] for w in mons}
    for _ in range(100_000):
        if all(m.fused.validated for m in mons.values()):
            break
        res = fleet.step()
        before = {w: m.windows.open for w, m in mons.items()}
        for m in mons.values():
            for e in res.estimates:
                m.ingest(e)
        for w, m in mons.items():
            if m.windows.open is not before[w]:
                blocks[w].append(m.windows.blocks[-1])
    else:
        raise RuntimeError("the monitors never validated")
    out: dict[str, dict[int, LearnedNull]] = {}
    for w, m in mons.items():
        out[w] = {}
        for n_blocks in (1, 4):
            m.fused.scale = None
            learned = LearnedNull()
            for start in range(0, len(blocks[w]) - n_blocks + 1, n_blocks):
                d = m.diagnose(WindowSums.merged(blocks[w][start : start + n_blocks], start))
                if (r := validation_ratio(d)) is not None:
                    learned = learned.add(r)
            out[w][n_blocks] = learned
    return out


def _accumulate(
    mons: dict[str, FleetMonitor],
    acc: dict[str, _VariantSums],
    vr: TrackRings,
    z_var: Array,
    s_var: Array,
    valid: npt.NDArray[np.bool_],
    ships: npt.NDArray[np.intp],
    faulty: int,
    lags: npt.NDArray[np.int64],
) -> None:
    """Add this step's samples of every variant to its block sums, through the monitor's
    own families (FusedFamily.rows and add_rows, BankFamily.add_rows, PhysicalFamily.add_rows,
    the core's ConsistencySums and twin score)."""
    nv, m = z_var.shape[0], ships.size
    mz = mons["Z"]
    r = mz.rings

    def tiled(nom: Array, var: Array) -> Array:
        t = np.repeat(nom[:, None, ships], nv, axis=1)
        t[faulty] = var[:, ships]
        return t.reshape(L, nv * m, *nom.shape[2:])

    hy, he, hu = tiled(r.hy, vr.hy), tiled(r.he, vr.he), tiled(r.hu, vr.hu)
    z, hm = tiled(mz.last_z, z_var), tiled(r.hm, vr.hm).astype(bool)
    v_t = np.tile(valid[:, ships], (1, nv))
    fsel = ships[valid[faulty, ships]]
    for w, mon in mons.items():
        sums = acc[w].sums
        # every variant's ships in one set of rows, one group of m ships per variant
        mon.fused.add_rows(mon.fused.rows(StepRows(0, 0.0, ships, v_t, hy, he, hu, z, hm)), sums)
        if fsel.size:
            zt = None if mon.cfg.bank_target == "output" else z_var[:, fsel]
            phi_b, tgt_b = body_regressors(vr.hy[:, fsel], vr.he[:, fsel], vr.hu[:, fsel], zt)
            ch = mon.bank.channels
            for v in range(nv):
                ph, tg = phi_b[v][:, ch], tgt_b[v][:, ch]
                mon.bank.add_rows(faulty, ph, np.zeros(tg.shape), tg, sums[v])
    a = acc["Z"]
    if not fsel.size:
        return
    eps = vr.he[:, fsel, HISTORY]  # (V, n, 3)
    s = s_var[:, fsel]
    hw = vr.hw[:, fsel]
    lag_ok = vr.run[:, fsel, None] > lags
    for v in range(nv):
        hv = hw[v]
        cons = a.sums[v].consistency.setdefault(faulty, ConsistencySums())
        cons.add(eps[v], hv[:, _WLAG], hv[:, _WLAG - lags], lag_ok[v])
    de = eps - r.he[faulty, fsel, HISTORY][None]
    a.lam = a.lam + np.einsum("vni,vni->v", de, np.linalg.solve(s, de[..., None])[..., 0])
    twin = mz.physical.last_twin.get(faulty)
    if twin is not None and twin[0].size:
        slots, g_t = twin
        for v in range(nv):
            h, gram = score(g_t, vr.he[v, slots, HISTORY], s_var[v, slots])
            mz.physical.add_rows(faulty, h, gram, a.sums[v])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="the short form CI runs (< 2 min)")
    p.add_argument("--realisations", type=int, default=None, help="per (path, sensors)")
    p.add_argument("--blocks", type=int, default=None, help="blocks of 500 samples per realisation")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--paths", default=None, help="comma-separated, default circle,eight")
    p.add_argument("--sensors", default=None, help="independent,shared (default both)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="JSON and PNG")
    p.add_argument("--records", action="store_true", help="also every window's p-values")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="monitor option for both monitors, e.g. bank_channels=x,y or lag_depth=3",
    )
    p.add_argument("--params", default=None, help="comma-separated subset of m11,d11,d22,d33")
    p.add_argument(
        "--no-kinds",
        action="store_true",
        help="leave out the noise and sensor fault kinds (benchmarks/fault_kinds.py)",
    )
    a = p.parse_args(argv)
    if a.quick:
        variants: tuple[tuple[str, float], ...] = (("d11", 0.01), ("d33", 0.01))
        paths, sensors, reals, blocks = ["eight"], [False], a.realisations or 4, a.blocks or 16
    else:
        chosen = (a.params or ",".join(PARAMS)).split(",")
        variants = tuple((q, d) for q in PARAMS if q in chosen for d in DELTAS)
        paths = (a.paths or "circle,eight").split(",")
        sensors = [s == "shared" for s in (a.sensors or "independent,shared").split(",")]
        reals, blocks = a.realisations or 13, a.blocks or 32
    if any("=" not in o for o in a.set):
        raise SystemExit("--set wants KEY=VALUE")
    options = tuple((k, v) for k, _, v in (o.partition("=") for o in a.set))
    if a.quick and not any(k == "fused_validation_steps" for k, _ in options):
        # half the default validation period keeps the CI run under 2 min; the quick checks
        # do not read the fused tests
        options += (("fused_validation_steps", "1000"),)
    jobs = [
        Job(
            path,
            shared,
            1000 * i + 17 * j + (7 if shared else 0),
            variants,
            blocks,
            j % L,
            a.quick,
            options,
        )
        for i, path in enumerate(paths)
        for shared in sensors
        for j in range(reals)
    ]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as ex:
        records = [r for rs in ex.map(run, jobs) for r in rs]
    wall = time.perf_counter() - t0
    text, summary = report(records, wall, len(jobs), a.quick)
    print(text)
    a.out.mkdir(parents=True, exist_ok=True)
    name = "detection_quick" if a.quick else "detection"
    doc: dict[str, Any] = {"summary": summary, "wall_s": wall, "realisations": len(jobs)}
    if a.records:
        doc["records"] = [asdict(r) for r in records]
    (a.out / f"{name}.json").write_text(json.dumps(doc, indent=1))
    if not a.quick:  # the text the results page shows (python -m benchmarks.results_page)
        (a.out / "detection.txt").write_text(text.rstrip() + "\n")
    for png in _plots(summary, a.out) if not a.quick else []:
        print(f"wrote {png}")
    status = _quick_check(records) if a.quick else 0
    if not a.no_kinds:
        print("\nThe noise and sensor fault kinds (benchmarks/fault_kinds.py):", flush=True)
        status = max(
            status, fault_kinds.main(["--out", str(a.out)] + (["--quick"] if a.quick else []))
        )
    return status


def _quick_check(records: list[Record]) -> int:
    """CI: calibration of the alarm family at the service's alpha, power at 1 % for d11, d33."""
    free = [r for r in records if r.param is None and r.n_window == 500]
    n = len(free)
    k = sum(decisions(r, 0.01)["combined"][0] for r in free)
    lo, _hi = _ci(k, n)
    ok = lo <= 0.01
    print(
        f"\nquick check: alarm family's false-alarm rate at alpha = 1 %, N = 500: {_rate(k, n)} "
        f"(its 95 % interval must reach 0.01): {'ok' if ok else 'FAILED'}"
    )
    agree = sum(decisions(r, 0.01)["combined"][0] == r.alarm for r in records)
    same = agree == len(records)
    ok &= same
    print(
        f"quick check: the benchmark's decision equals the monitor's in {agree}/{len(records)} "
        f"windows: {'ok' if same else 'FAILED'}"
    )
    for param in ("d11", "d33"):
        cell = [r for r in records if r.param == param and r.n_window == 2000]
        iso = float(np.mean([decisions(r, 0.01)["combined"] == (True, r.faulty) for r in cell]))
        bound = float(np.mean([p1(r.lam, 0.01) for r in cell]))
        good = iso >= 0.9 * bound - 0.15
        ok &= good
        print(
            f"quick check: {param} +1 %, N = 2000: detected and isolated {iso:.2f} against "
            f"0.9 P1 = {0.9 * bound:.2f} (tolerance 0.15 for {len(cell)} windows): "
            f"{'ok' if good else 'FAILED'}"
        )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
