"""Prometheus text exposition (format 0.0.4) of the service's figures, hand-written: a
histogram and a rate window are all it needs, and a client library would add a dependency
for a few dozen lines."""

from __future__ import annotations

import bisect
import threading
import time
from collections import deque
from collections.abc import Iterable

#: bucket upper bounds of the duration histograms [s]
BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)


class Histogram:
    """Cumulative-bucket histogram of durations [s], thread-safe."""

    def __init__(self, buckets: tuple[float, ...] = BUCKETS) -> None:
        self.buckets = buckets
        self.counts = [0] * (len(buckets) + 1)
        self.sum = 0.0
        self.n = 0
        self._lock = threading.Lock()

    def observe(self, seconds: float) -> None:
        with self._lock:
            self.counts[bisect.bisect_left(self.buckets, seconds)] += 1
            self.sum += seconds
            self.n += 1

    def lines(self, name: str, labels: str = "") -> list[str]:
        with self._lock:
            counts, total, n = list(self.counts), self.sum, self.n
        sep = "," if labels else ""
        out, cum = [], 0
        for b, c in zip(self.buckets, counts, strict=False):
            cum += c
            out.append(f'{name}_bucket{{{labels}{sep}le="{b}"}} {cum}')
        out.append(f'{name}_bucket{{{labels}{sep}le="+Inf"}} {n}')
        out.append(f"{name}_sum{{{labels}}} {total:.6f}" if labels else f"{name}_sum {total:.6f}")
        out.append(f"{name}_count{{{labels}}} {n}" if labels else f"{name}_count {n}")
        return out


class RateWindow:
    """Events per second over the last ``span`` whole seconds (one counter per second)."""

    def __init__(self, span: int = 10) -> None:
        self.span = span
        self._marks: deque[list[int]] = deque()  # [second, count]
        self._lock = threading.Lock()
        self.total = 0

    def _trim(self, sec: int) -> None:
        while self._marks and self._marks[0][0] <= sec - self.span:
            self._marks.popleft()

    def add(self, n: int = 1) -> None:
        sec = int(time.monotonic())
        with self._lock:
            self.total += n
            if self._marks and self._marks[-1][0] == sec:
                self._marks[-1][1] += n
            else:
                self._marks.append([sec, n])
                self._trim(sec)

    def rate(self) -> float:
        """Mean rate over the last ``span`` complete seconds [1/s]."""
        sec = int(time.monotonic())
        with self._lock:
            self._trim(sec)
            return sum(c for s, c in self._marks if s < sec) / self.span


def family(name: str, kind: str, help_text: str, samples: Iterable[str]) -> list[str]:
    """One metric family: its HELP and TYPE lines, then its samples."""
    return [f"# HELP {name} {help_text}", f"# TYPE {name} {kind}", *samples]


def label(**kv: object) -> str:
    """``k="v",...`` with the values escaped as the format asks."""

    def esc(v: object) -> str:
        return str(v).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")

    return ",".join(f'{k}="{esc(v)}"' for k, v in kv.items())
