"""The detection benchmark's analysis: decisions per test family, rates with their binomial
intervals, the detectability bound P1, the printed tables and the figures
(:mod:`benchmarks.detection` runs the realisations)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import stats

from fdi_service.schema import PHYSICAL_PARAMETERS

Array = npt.NDArray[np.float64]
PARAMS = ("m11", "d11", "d22", "d33")
DELTAS = (0.001, 0.002, 0.003, 0.005, 0.0075, 0.01)
L = 4
#: the chapter's Table 10.5: global chi2 statistic (p = 40, threshold 40) per delta [%]
CHAPTER_TABLE_10_5 = {0.2: 44.45, 0.3: 101.21, 0.5: 187.87, 0.75: 365.88}


@dataclass
class Record:
    """Log p-values and statistics of one window of one run (fault-free or one variant)."""

    path: str
    shared: bool
    seed: int
    n_window: int
    faulty: int
    param: str | None
    delta: float
    lam: float  # detectability bound's lambda (0 for fault-free)
    fused: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    bank: dict[str, list[float]] = field(default_factory=dict)
    bank_stat: dict[str, list[float]] = field(default_factory=dict)
    bank_dof: dict[str, int] = field(default_factory=dict)
    phys: list[list[float]] = field(default_factory=list)  # (L, P) log p
    phys_logw: list[list[float]] = field(default_factory=list)  # (L, P) log of level / sum
    phys_stat: list[list[float]] = field(default_factory=list)
    phys_delta: list[list[float]] = field(default_factory=list)
    nis: list[float] = field(default_factory=list)  # log p
    mse: list[float] = field(default_factory=list)  # log p of the one-sided MSE test
    alarm: bool = False  # the product's decision at alpha = 1 %
    isolated: int = -1


def _ci(k: int, n: int) -> tuple[float, float]:
    if n == 0:
        return (float("nan"), float("nan"))
    lo, hi = stats.binomtest(k, n).proportion_ci(0.95)
    return float(lo), float(hi)


def _rate(k: int, n: int) -> str:
    lo, hi = _ci(k, n)
    return f"{k / max(n, 1):.3f} [{lo:.3f}, {hi:.3f}] ({k}/{n})"


Decision = tuple[bool, int]  # detected, isolated filter (-1 = none)


def _argmin(x: list[float]) -> int:
    a = np.asarray(x, float)
    return int(np.nanargmin(a)) if np.isfinite(a).any() else -1


def _family(logp: list[float], n_tests: int, alpha: float) -> Decision:
    """Bonferroni over ``n_tests`` tests: detected if min p < alpha / n; isolated = argmin."""
    a = np.asarray(logp, float)
    if not np.isfinite(a).any():
        return False, -1
    j = int(np.nanargmin(a))
    return bool(a[j] < np.log(alpha / n_tests)), j


def _physical_adjusted(r: Record) -> Array:
    """The physical tests' log p-values adjusted by their levels: log(p_j / w_j), (L, P).

    w_j = the monitor's level of test j over the family's alpha (uniform: 1 / (L P)). At an
    alpha other than the service's, the same shares are used: still a weighted Bonferroni.
    """
    ph = np.asarray(r.phys, float)
    w = np.asarray(r.phys_logw, float) if r.phys_logw else np.full(ph.shape, -np.log(ph.size))
    return ph - w


def decisions(r: Record, alpha: float) -> dict[str, Decision]:
    """Every test's decision on one window at family-wise level ``alpha``."""
    out: dict[str, Decision] = {}
    for w in ("F", "Z"):
        f = r.fused[w]
        det = f["global"][0] < np.log(alpha)
        out[f"fused {w}"] = (det, _argmin(f["minmax"]) if det else -1)
    out["bank meas."] = _family(r.bank["Z"], L, alpha)
    out["bank output"] = _family(r.bank["F"], L, alpha)
    ph = _physical_adjusted(r)
    if ph.size:
        det, j = _family(list(ph.ravel()), 1, alpha)
        out["physical"] = (det, j // ph.shape[1] if j >= 0 else -1)
    out["NIS"] = _family(r.nis, L, alpha)
    out["MSE"] = _family(r.mse, L, alpha)
    # the product's decision (FleetMonitor.diagnose): the own-measurement bank and the
    # physical-parameter test, Bonferroni across the two families
    fam = [np.asarray(r.bank["Z"], float) + np.log(L)]
    fam += [ph.ravel()] if ph.size else []
    adj = [x + np.log(len(fam)) for x in fam]
    best = min((float(np.nanmin(x)), i) for i, x in enumerate(adj) if np.isfinite(x).any())
    j = int(np.nanargmin(adj[best[1]]))
    iso = j // ph.shape[1] if best[1] == 1 else j
    out["combined"] = (best[0] < np.log(alpha), iso)
    return out


def _named(r: Record, alpha: float) -> bool:
    ph = _physical_adjusted(r)
    if not ph.size or r.param is None:
        return False
    det, j = _family(list(ph.ravel()), 1, alpha)
    return det and divmod(j, ph.shape[1]) == (r.faulty, PHYSICAL_PARAMETERS.index(r.param))


def p1(lam: float, alpha: float) -> float:
    """Power of the clairvoyant 1-dof test with non-centrality lam at alpha / L."""
    return float(stats.ncx2.sf(stats.chi2.isf(alpha / L, 1), 1, lam)) if lam > 0 else alpha / L


FAMILIES = ("fused F", "fused Z", "bank meas.", "bank output", "physical", "NIS", "MSE", "combined")


def report(
    records: list[Record], wall: float, n_real: int, quick: bool
) -> tuple[str, dict[str, Any]]:
    """The printed tables and a JSON-able summary."""
    lines: list[str] = [
        f"fleet-fdi detection benchmark: {n_real} realisations, {len(records)} window runs, "
        f"{wall:.0f} s wall; supply vessel, Ts = 1 s, 8 ships, 2x2 grid, reference 1500 steps"
    ]
    summary: dict[str, Any] = {"cells": []}
    settings = sorted({(r.path, r.shared, r.n_window) for r in records})
    for path, shared, nw in settings:
        rs = [r for r in records if (r.path, r.shared, r.n_window) == (path, shared, nw)]
        lines += _fault_free(rs, path, shared, nw, summary)
        lines += _power(rs, path, shared, nw, summary)
    lines += _targets(summary)
    lines += _table_10_5(records)
    return "\n".join(lines), summary


def _fault_free(
    rs: list[Record], path: str, shared: bool, nw: int, summary: dict[str, Any]
) -> list[str]:
    """One setting's fault-free statistics and false-alarm rates (added to ``summary``)."""
    lines: list[str] = []
    add = lines.append
    free = [r for r in rs if r.param is None]
    reals = len({r.seed for r in free})
    sens = "shared" if shared else "independent"
    add(
        f"\n=== {path}, {sens} sensors, N = {nw}: {len(free)} fault-free windows "
        f"from {reals} realisations"
    )
    add("fault-free statistics (mean, sd against the dof):")
    for w in ("F", "Z"):
        st = np.array([r.fused[w]["global"][1] for r in free])
        dof = free[0].fused[w]["global"][2]
        add(f"  fused global {w}: {st.mean():7.1f} +- {st.std():6.1f}  (dof {dof})")
    for w, name in (("Z", "bank meas."), ("F", "bank output")):
        st = np.array([x for r in free for x in r.bank_stat[w] if np.isfinite(x)])
        dof = free[0].bank_dof.get(w, 6)
        add(f"  {name} (per filter): {st.mean():6.2f} +- {st.std():5.2f}  (dof {dof})")
    st = np.array([x for r in free for row in r.phys_stat for x in row if np.isfinite(x)])
    if st.size:
        add(f"  physical (per filter, parameter): {st.mean():5.2f} +- {st.std():4.2f}  (dof 1)")
    add("false-alarm rate (family-wise), at alpha = 1 % and 5 %:")
    free_dec = {a: [decisions(r, a) for r in free] for a in (0.01, 0.05)}
    for fam in FAMILIES:
        ks = [sum(d[fam][0] for d in free_dec[a] if fam in d) for a in (0.01, 0.05)]
        add(f"  {fam:>12}: {_rate(ks[0], len(free)):>28}   {_rate(ks[1], len(free)):>28}")
        summary["cells"].append(
            {
                "path": path,
                "shared": shared,
                "N": nw,
                "test": fam,
                "param": None,
                "fa_1": ks[0] / len(free),
                "fa_5": ks[1] / len(free),
                "runs": len(free),
            }
        )
    return lines


def _power(
    rs: list[Record], path: str, shared: bool, nw: int, summary: dict[str, Any]
) -> list[str]:
    """One setting's detection and isolation per (parameter, change), beside P1."""
    lines: list[str] = []
    add = lines.append
    add("detection / isolation (detected and the faulty filter ranked first), alpha = 1 %:")
    add("  param delta%    P1  " + "  ".join(f"{f:>11}" for f in FAMILIES) + "  named")
    for param in PARAMS:
        for delta in DELTAS:
            cell = [r for r in rs if r.param == param and r.delta == delta]
            if not cell:
                continue
            pp = float(np.mean([p1(r.lam, 0.01) for r in cell]))
            dec = [decisions(r, 0.01) for r in cell]
            row = []
            entry = {
                "path": path,
                "shared": shared,
                "N": nw,
                "param": param,
                "delta": delta,
                "runs": len(cell),
                "P1": pp,
            }
            for fam in FAMILIES:
                det = np.mean([d[fam][0] for d in dec if fam in d]) if fam in dec[0] else np.nan
                iso = (
                    np.mean(
                        [
                            d[fam][0] and d[fam][1] == r.faulty
                            for d, r in zip(dec, cell, strict=True)
                            if fam in d
                        ]
                    )
                    if fam in dec[0]
                    else np.nan
                )
                row.append(f"{det:4.2f}/{iso:4.2f}")
                entry[fam] = {"detected": float(det), "isolated": float(iso)}
            named = float(np.mean([_named(r, 0.01) for r in cell]))
            entry["named"] = named
            entry["median_global_Z"] = float(np.median([r.fused["Z"]["global"][1] for r in cell]))
            entry["median_global_F"] = float(np.median([r.fused["F"]["global"][1] for r in cell]))
            summary["cells"].append(entry)
            add(
                f"  {param:>5} {100 * delta:5.2f} {pp:5.2f}  "
                + "  ".join(f"{x:>11}" for x in row)
                + f"  {named:5.2f}"
            )
    return lines


def _targets(summary: dict[str, Any]) -> list[str]:
    """Where the targets of the alarm family are met."""
    lines: list[str] = []
    add = lines.append
    add("\ntargets (issue 3): where P1 >= 0.5, detected and isolated by the alarm family in")
    add(">= 0.9 P1 of the runs (N = 2000, alpha = 1 %):")
    for c in summary["cells"]:
        if c.get("param") and c["N"] == 2000 and c["P1"] >= 0.5:
            iso = c["combined"]["isolated"]
            sens = "shared" if c["shared"] else "independent"
            verdict = "met" if iso >= 0.9 * c["P1"] else "NOT met"
            add(
                f"  {c['path']:>6} {sens:>11} {c['param']} {100 * c['delta']:4.2f} %: "
                f"P1 {c['P1']:.2f}, isolated {iso:.2f} ({verdict})"
            )
    return lines


def _table_10_5(records: list[Record]) -> list[str]:
    """The chapter's Table 10.5 beside the fused statistics of this run."""
    lines: list[str] = []
    add = lines.append
    add(
        "\nTable 10.5 analogue (median fused global statistic per delta, d11, eight, independent,"
        " N = 2000) beside the chapter's (p = 40):"
    )
    for delta in DELTAS:
        cell = [
            r
            for r in records
            if r.param == "d11"
            and r.delta == delta
            and r.n_window == 2000
            and r.path == "eight"
            and not r.shared
        ]
        if cell:
            mz = np.median([r.fused["Z"]["global"][1] for r in cell])
            mf = np.median([r.fused["F"]["global"][1] for r in cell])
            ch = CHAPTER_TABLE_10_5.get(round(100 * delta, 2), float("nan"))
            add(f"  {100 * delta:5.2f} %: Z {mz:8.1f}  F {mf:8.1f}  chapter {ch:7.2f}")
    return lines


def _plots(summary: dict[str, Any], out: Path) -> list[Path]:
    """Fig. 10.55 / 10.56 analogues as PNG (needs matplotlib, the ``plots`` extra)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    cells = [
        c
        for c in summary["cells"]
        if c.get("param") == "d11" and c["N"] == 2000 and c["path"] == "eight" and not c["shared"]
    ]
    if not cells:
        return []
    paths = []
    d = [100 * c["delta"] for c in cells]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(d, [c["median_global_Z"] for c in cells], "o-", label="fused global, target Z")
    ax.plot(d, [c["median_global_F"] for c in cells], "s-", label="fused global, target F")
    ax.axhline(stats.chi2.isf(0.01, 92), color="k", ls="--", label="threshold, alpha = 1 %")
    ax.set_xlabel("change of d11 [%]")
    ax.set_ylabel("median statistic")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("Fig. 10.55 analogue (eight, independent sensors, N = 2000)")
    fig.tight_layout()
    paths.append(out / "fig_10_55.png")
    fig.savefig(paths[-1], dpi=110)
    fig, ax = plt.subplots(figsize=(6, 4))
    for fam in ("fused Z", "bank meas.", "bank output", "physical", "combined"):
        ax.plot(d, [c[fam]["isolated"] for c in cells], "o-", label=fam)
    ax.plot(d, [c["P1"] for c in cells], "k--", label="bound P1")
    ax.set_xlabel("change of d11 [%]")
    ax.set_ylabel("isolation success")
    ax.legend()
    ax.set_title("Fig. 10.56 analogue (eight, independent sensors, N = 2000)")
    fig.tight_layout()
    paths.append(out / "fig_10_56.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close("all")
    return paths
