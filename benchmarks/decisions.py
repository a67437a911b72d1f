"""Every window's decision of the monitor on seeded fleets: the record a restructuring compares.

Three settings (figure-eight with the physical test and target Z, circle with target F, and
figure-eight without the physical test), 8 ships, seed 3, d11 +1 % in filter 2 from step
4200, 6000 steps; per window: alarm, isolated filters, the tests that fired, the summary,
the fused global statistic and every filter's bank statistic (6 decimals). Run it before and
after a change that must not change behaviour, and compare the two files:

    python -m benchmarks.decisions --out before.json      # on the old commit
    python -m benchmarks.decisions --out after.json       # on the new one
    python -m benchmarks.decisions --compare before.json after.json
"""

from __future__ import annotations

import os

# Small stacked matrices: BLAS threads only contend on a 2-core machine (STYLE: 3-30x slower).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Literal

from fdi_service.monitor import FleetMonitor, MonitorConfig
from fdi_service.schema import FaultCommand
from vessel_sim.fleet import Fleet, FleetConfig

SETTINGS: tuple[tuple[str, bool, Literal["F", "Z"]], ...] = (
    ("eight", True, "Z"),
    ("circle", True, "F"),
    ("eight", False, "Z"),
)
STEPS, ONSET = 6000, 4200


def record() -> list[list[Any]]:
    """The windows of every setting (module docstring), with a progress line per setting."""
    out: list[list[Any]] = []
    for path, physical, target in SETTINGS:
        t0 = time.perf_counter()
        fleet = Fleet(FleetConfig(ships=8, path=path, seed=3))
        cfg = MonitorConfig(physical=physical, target=target)
        fm = FleetMonitor("default", cfg, fleet.descriptors())
        for k in range(STEPS):
            if k == ONSET:
                fleet.inject(FaultCommand(fleet="default", filter_id=2, param="d11", change=0.01))
            for e in fleet.step().estimates:
                for d in fm.ingest(e):
                    g = None if d.global_ is None else round(d.global_.statistic, 6)
                    bank = [round(b.statistic, 6) for b in d.bank]
                    out.append(
                        [path, physical, target, d.window_index, d.alarm, d.isolated]
                        + [d.raised_by, d.summary, g, bank]
                    )
        print(
            f"{path}, physical {physical}, target {target}: "
            f"{sum(r[:3] == [path, physical, target] for r in out)} windows, "
            f"{time.perf_counter() - t0:.0f} s",
            file=sys.stderr,
        )
    return out


def compare(old: Path, new: Path) -> int:
    """0 if the two records agree window by window, else 1 (the first differences printed)."""
    a, b = json.loads(old.read_text()), json.loads(new.read_text())
    diff = [(x, y) for x, y in zip(a, b, strict=False) if x != y]
    if len(a) != len(b):
        print(f"{len(a)} windows against {len(b)}")
    for x, y in diff[:5]:
        print(f"- {x}\n+ {y}")
    same = not diff and len(a) == len(b)
    print(f"{len(a)} windows: {'the same decisions and statistics' if same else 'DIFFERENT'}")
    return 0 if same else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.decisions", description=__doc__)
    p.add_argument("--out", type=Path, help="write the record here")
    p.add_argument("--compare", type=Path, nargs=2, metavar=("OLD", "NEW"))
    a = p.parse_args(argv)
    if a.compare:
        return compare(*a.compare)
    if a.out is None:
        p.error("--out FILE or --compare OLD NEW")
    a.out.write_text(json.dumps(record(), indent=0))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
