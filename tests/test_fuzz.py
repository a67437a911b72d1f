"""Bad input on Zenoh: more than 10,000 malformed messages mixed into a valid stream. The
service stays up, counts each kind under its reason, and the diagnosis of the valid stream is
the same, window by window, as that of a clean run of the same seeded fleet."""

from __future__ import annotations

import struct
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fdi_service.schema import (
    EstimateArrays,
    decode_estimates,
    encode_estimates,
    estimates_key,
)
from fdi_service.zenoh_config import zenoh_config
from vessel_sim.fleet import Fleet, FleetConfig

from .procs import ENV, _sim, start_service

pytestmark = [pytest.mark.zenoh, pytest.mark.e2e]
STEPS = 2800  # reference 300-1799, then four windows
COUNTS = {
    "random": 4000,  # random bytes of 0-300 B: truncated / bad_magic / bad_length
    "bad_version": 1000,
    "non_finite": 1000,
    "bad_length": 1000,  # a valid batch cut or padded
    "bad_covariance": 500,
    "key_mismatch": 500,  # another fleet's payload on this fleet's key
    "unknown_filter": 1000,  # filter 9 of a 2x2 grid
    "future_step": 500,  # well-formed, but steps far ahead of the stream
    "other_source": 500,  # well-formed, from a second publisher (another source id)
    "too_large": 3,  # 10 MB, a header announcing too many ships
    "huge_random": 2,  # 10 MB of random bytes
}


def _valid(
    rng: np.random.Generator, source: int, *, fleet: str = "default", filter_id: int = 1
) -> bytes:
    n = 3
    return encode_estimates(
        EstimateArrays(
            fleet=fleet,
            filter_id=filter_id,
            step=int(rng.integers(0, 10**6)),
            time=0.0,
            ship_ids=np.arange(n, dtype=np.int64) + 1000,
            track_age=np.zeros(n, np.int64),
            y_pred=rng.normal(size=(n, 3)),
            innovation=rng.normal(size=(n, 3)),
            innovation_cov=np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
            u=rng.normal(size=(n, 3)),
            z=rng.normal(size=(n, 3)),
        ),
        source,
    )


def _malformed(kind: str, rng: np.random.Generator, source: int) -> tuple[str, bytes]:
    """A message of ``kind``; a well-formed one carries ``source``, the simulator's id (a
    forger reads it off the wire), but ``other_source``'s."""
    key = estimates_key("default", int(rng.integers(0, 4)))
    if kind == "random":
        return key, rng.bytes(int(rng.integers(0, 300)))
    if kind == "huge_random":
        return key, rng.bytes(10 * 2**20)
    if kind == "other_source":
        return key, _valid(rng, source ^ 1, filter_id=int(key.split("/")[3]))
    good = bytearray(_valid(rng, source, filter_id=int(key.split("/")[3])))
    if kind == "bad_version":
        good[4:6] = struct.pack("<H", 99)
    elif kind == "non_finite":
        i = len(good) - 8 * int(rng.integers(1, 40))  # somewhere in the float rows
        good[i : i + 8] = np.array([np.inf]).tobytes()
    elif kind == "bad_length":
        good = good[: -int(rng.integers(1, 100))] if rng.random() < 0.5 else good + b"\0" * 8
    elif kind == "bad_covariance":
        bad = _valid(rng, source, filter_id=int(key.split("/")[3]))
        arr = bytearray(bad)
        off = len(arr) - 8 * 18 * 3 + 8 * 6  # first ship's S_xx
        arr[off : off + 8] = np.array([-1.0]).tobytes()
        good = arr
    elif kind == "key_mismatch":
        good = bytearray(_valid(rng, source, fleet="ghost", filter_id=int(key.split("/")[3])))
    elif kind == "future_step":
        good[12:20] = struct.pack("<q", 10**6 + int(rng.integers(0, 10**6)))
    elif kind == "unknown_filter":
        return estimates_key("default", 9), _valid(rng, source, filter_id=9)
    elif kind == "too_large":
        head = struct.pack("<4sHHIqdIH", b"FDIE", 1, 0, 1, 5, 5.0, 10**7, 7)
        return key, head + rng.bytes(10 * 2**20)
    return key, bytes(good)


def _run(tmp: Path, *, fuzz: bool) -> tuple[list[dict[str, Any]], dict[str, Any], dict[str, int]]:
    """One seeded run; with ``fuzz`` a second session floods the keys meanwhile."""
    import zenoh

    svc = start_service(tmp)
    sent: dict[str, int] = dict.fromkeys(COUNTS, 0)
    sent["replayed"] = 0
    try:
        with zenoh.open(zenoh_config(connect=[svc.endpoint])) as s:
            stop = threading.Event()
            seen: list[int] = []  # the simulator's source id, as a forger reads it
            tap = s.declare_subscriber(  # noqa: F841 -- kept for the session's life
                estimates_key("default", 0),
                lambda smp: seen.append(decode_estimates(smp.payload.to_bytes()).source),
            )
            sim = subprocess.Popen(_sim(svc, steps=STEPS), env=ENV, stdout=subprocess.DEVNULL)

            def flood() -> None:
                rng = np.random.default_rng(7)
                plan = [k for k, n in COUNTS.items() for _ in range(n)]
                rng.shuffle(plan)
                # the simulator's fleet, run here too (same seed): its exact batches, re-sent
                # once the service has processed them, are duplicates and out-of-order steps
                twin = Fleet(FleetConfig(ships=8, path="eight"))
                copies: list[list[tuple[str, bytes]]] = []

                def newest() -> int:
                    return max((f["last_step"] for f in svc.get("/fleets").json()), default=-1)

                deadline = time.monotonic() + 30  # from the stream's first steps on
                while newest() < 10 and time.monotonic() < deadline:
                    time.sleep(0.05)
                last = newest()
                assert seen, "no batch of the simulator seen"
                source = seen[0]
                for i, kind in enumerate(plan):
                    if stop.is_set():
                        break
                    if i % 100 == 0:
                        last = newest()
                    while len(copies) <= last:
                        copies.append(
                            [(estimates_key("default", e.filter_id), encode_estimates(e, source))
                             for e in twin.step().estimates]
                        )  # fmt: skip
                    key, payload = _malformed(kind, rng, source)
                    s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                    sent[kind] += 1
                    if i % 3 == 0 and last >= 0:
                        back = int(rng.integers(0, 30)) if rng.random() < 0.9 else 200
                        for k, p in copies[max(last - back, 0)]:
                            s.put(k, p, congestion_control=zenoh.CongestionControl.BLOCK)
                            sent["replayed"] += 1
                    time.sleep(0.0005)

            flooder = threading.Thread(target=flood, daemon=True)
            if fuzz:
                flooder.start()
            assert sim.wait(timeout=180) == 0
            if fuzz:
                flooder.join(timeout=120)  # the flood goes on past the stream's end
                stop.set()
        reports = svc.wait_window_end(STEPS - 51, timeout=120)
        svc.wait_idle()
        health = svc.get("/health").json()
        assert svc.proc.poll() is None
        # the only problem a flood may leave: its second source, if it sent the last batches
        assert all("a second source" in p for p in health["problems"]), health
        assert health["status"] == ("degraded" if health["problems"] else "ok")
    finally:
        svc.stop()
    return reports, health, sent


@pytest.mark.slow
def test_malformed_messages_are_counted_and_change_nothing(tmp_path: Path) -> None:
    clean, _, _ = _run(tmp_path / "clean", fuzz=False)
    fuzzed, health, sent = _run(tmp_path / "fuzzed", fuzz=True)
    total = sum(sent.values())
    assert total >= 10_000 and sum(COUNTS.values()) == total - sent["replayed"], sent
    drops = health["ingest"]["dropped"]
    assert drops.get("bad_version") == sent["bad_version"]
    assert drops.get("non_finite") == sent["non_finite"]
    assert drops.get("bad_covariance") == sent["bad_covariance"]
    assert drops.get("key_mismatch") == sent["key_mismatch"]
    assert drops.get("too_large") == sent["too_large"]
    assert drops.get("future_step") == sent["future_step"]
    assert drops.get("other_source") == sent["other_source"]
    framing = sum(drops.get(k, 0) for k in ("truncated", "bad_magic", "bad_length"))
    assert framing == sent["random"] + sent["bad_length"] + sent["huge_random"]
    # unknown filter: waits (1000 at most) for a descriptor that never comes, then counted
    assert drops.get("unknown_filter", 0) == sent["unknown_filter"] - 1000
    replays = sum(drops.get(k, 0) for k in ("late_step", "duplicate", "stale_step"))
    assert replays == sent["replayed"] > 0
    assert drops.get("internal_error", 0) == 0 and drops.get("overload", 0) == 0
    # the valid stream's diagnosis: the same windows, statistics and decisions
    assert [r["window_index"] for r in fuzzed] == [r["window_index"] for r in clean]
    for a, b in zip(clean, fuzzed, strict=True):
        assert a["isolated"] == b["isolated"] and a["alarm"] == b["alarm"]
        sa = [x["statistic"] for x in a["bank"]] + [a["global"]["statistic"]]
        sb = [x["statistic"] for x in b["bank"]] + [b["global"]["statistic"]]
        np.testing.assert_allclose(sb, sa, rtol=1e-9)
