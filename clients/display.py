"""How the ``fdi`` CLI prints: JSON, and a window's diagnosis as a table."""

from __future__ import annotations

import json
from typing import Any

from fdi_service.schema import Diagnosis

__all__ = ["fmt_test", "print_diagnosis", "print_json"]


def print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, default=str))


def fmt_test(t: dict[str, Any] | None) -> str:
    if not t:
        return "-"
    mark = "!" if t["exceeded"] else " "
    return f"{t['statistic']:8.1f}/{t['threshold']:6.1f}{mark}"


def print_diagnosis(d: Diagnosis) -> None:
    g = d.global_
    print(
        f"fleet {d.fleet}  window {d.window_index}  [{d.window_start:.0f} s, "
        f"{d.window_end:.0f} s]  N={d.n_samples}  alarm={'YES' if d.alarm else 'no'}"
    )
    if g is None:
        print("  fused test off")
    else:
        scale = "validating" if d.fused_scale is None else f"variance factor {d.fused_scale:.2f}"
        if d.fused_null == "empirical":
            scale += f", empirical null (t/dof {d.fused_ratio:.2f})"
        if d.fused_rules and len(d.fused_rules) < len(d.status):
            scale += "; rules " + ", ".join(map(str, d.fused_rules))
        print(
            f"  fused global chi2: {g.statistic:.1f} (dof {g.dof}, threshold {g.threshold:.1f}, "
            f"p={g.p_value:.3g}; {scale})"
        )
    print(f"  {d.summary}")
    for p in sorted((p for p in d.physical if p.exceeded), key=lambda p: -p.statistic)[:5]:
        print(
            f"  physical: filter {p.filter_id} {p.param} {100 * p.delta:+.2f} % "
            f"(±{100 * p.delta_ci:.2f} %), t = {p.statistic:.1f} > {p.threshold:.1f}"
        )
    print(f"  {'filter':>6} {'status':>11} {'bank':>16} {'sensitivity':>16} {'min-max':>16}")
    for l_str, status in d.status.items():
        l = int(l_str)
        row = [
            next((r.model_dump() for r in res if r.filter_id == l), None)
            for res in (d.bank, d.sensitivity, d.minmax)
        ]
        print(f"  {l:>6} {status:>11} " + " ".join(f"{fmt_test(t):>16}" for t in row))
