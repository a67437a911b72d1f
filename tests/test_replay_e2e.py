"""Recorded traffic end to end, as processes on loopback: ``fleet-sim replay`` into the
service, a filter it cannot test said unmonitored (health degraded, ``fdi filters --check``
fails), and ``fdi demo --replay`` on the packaged sample."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .procs import ENV, run_demo, start_service


def _traffic(path: Path) -> None:
    """Six ships sailing east in the west of the area for 100 min, one short report far
    east (so the grid's eastern cell exists but has no traffic): generic format."""
    lines = ["mmsi,time,lat,lon,sog,cog"]
    rng = np.random.default_rng(3)
    for t in range(0, 6000, 10):
        for i in range(6):
            lon = -1.3 + 3.0 * t / 71_600 + rng.normal(0, 3e-5)
            lines.append(
                f"{100 + i},{t},{50.0 + 0.004 * i + rng.normal(0, 2e-5):.6f},{lon:.6f},5.8,90"
            )
    lines.append("200,0,50.0,-0.8,0,90")
    lines.append("200,10,50.0,-0.8,0,90")
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.slow
def test_replay_into_the_service_says_what_it_cannot_test(tmp_path: Path) -> None:
    svc = start_service(tmp_path / "svc", "--fleet", "coast", "--window", "500")
    try:
        f = tmp_path / "coast.csv"
        _traffic(f)
        sim = subprocess.run(
            [
                sys.executable,
                "-m",
                "vessel_sim",
                "replay",
                str(f),
                "--fleet",
                "coast",
                "--grid",
                "1x2",
                "--zenoh-connect",
                svc.endpoint,
                "--linger",
                "1",
            ],
            capture_output=True,
            text=True,
            timeout=120,
            env=ENV,
        )
        assert sim.returncode == 0, sim.stderr
        assert "dropped" in sim.stderr and "replayed 600 of 600 cycles" in sim.stderr
        svc.wait_idle()
        fleet = svc.get("/fleets").json()[0]
        assert fleet["state"] == "monitoring" and fleet["windows"] >= 3
        assert list(fleet["unmonitored"]) == ["1"]
        health = svc.get("/health").json()
        assert health["status"] == "degraded"
        assert any("filter 1: unmonitored" in p for p in health["problems"])
        cal = svc.get("/fleets/coast/calibration").json()
        assert cal["channels"] == ["x", "y"] and cal["dropped"] and cal["unmonitored"]
        filters = {f["filter_id"]: f["status"] for f in svc.get("/fleets/coast/filters").json()}
        assert filters[1] == "unmonitored" and filters[0] in ("healthy", "faulty")
        check = subprocess.run(
            [
                sys.executable,
                "-m",
                "clients.cli",
                "filters",
                "--api",
                svc.api,
                "--fleet",
                "coast",
                "--check",
                "--json",
            ],
            capture_output=True,
            text=True,
            timeout=30,
            env=ENV,
        )
        assert check.returncode == 1, check.stdout + check.stderr
        assert {r["filter_id"]: r["status"] for r in json.loads(check.stdout)}[1] == "unmonitored"
    finally:
        svc.stop()


def test_bad_replay_arguments_are_one_line_and_exit_2(tmp_path: Path) -> None:
    for args, message in [
        (["--cycle", "0"], "--cycle must be a positive number"),
        (["--fault", "filter=1,param=d11,change=x2"], "filter fault is one of"),
        (["--fault", "sensor=9,kind=bias_x,change=5", "--radar-noise", "20"], "the grid has"),
        ([str(tmp_path / "missing.csv")], "No such file"),
    ]:
        r = subprocess.run(
            [sys.executable, "-m", "vessel_sim", "replay", *args],
            capture_output=True,
            text=True,
            timeout=60,
            env=ENV,
        )
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_demo_replay_on_the_packaged_sample(tmp_path: Path) -> None:
    r = run_demo(tmp_path, "--replay")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "fleet default: monitoring" in r.stdout
    assert all(f"window {w} " in r.stdout for w in range(4))  # every window, none skipped
    assert "not identifiable, dropped" in r.stdout
    assert "windows tested" in r.stdout


@pytest.mark.slow
def test_fault_commands_of_every_replay_kind_over_zenoh(tmp_path: Path) -> None:
    """``fdi inject`` to a running replay: a tracker's Q and a sensor's bias are accepted and
    said with their unit; a ship-model parameter is refused with the forms that exist; a
    change the kind does not allow is one line, exit 2."""
    svc = start_service(tmp_path, "--fleet", "solent")
    log = (tmp_path / "replay.log").open("w")
    replay = subprocess.Popen(
        [sys.executable, "-m", "vessel_sim", "replay", "--fleet", "solent", "--speed", "20"]
        + ["--zenoh-connect", svc.endpoint],
        stdout=subprocess.DEVNULL,
        stderr=log,
        env=ENV,
    )

    def inject(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "clients.cli", "inject", "--fleet", "solent", *args]
            + ["--zenoh-connect", svc.endpoint, "--timeout", "20"],
            capture_output=True,
            text=True,
            timeout=60,
            env=ENV,
        )

    try:
        r = inject("--filter", "2", "--kind", "q_scale", "--change", "10")
        assert r.returncode == 0 and r.stdout.startswith("accepted: filter 2: q_scale x10 from")
        r = inject("--sensor", "0", "--kind", "bias_x", "--change", "5", "--at", "3000")
        assert r.returncode == 0 and "accepted: sensor 0: bias_x 5 m from 3000 s" in r.stdout
        r = inject("--filter", "2", "--param", "d11", "--change", "1%")
        assert r.returncode == 1 and "rejected: a replay's trackers have no d11" in r.stdout
        r = inject("--sensor", "3", "--kind", "bias_x", "--change", "5")
        assert r.returncode == 1 and "the only sensor is the feed, sensor=0" in r.stdout
        r = inject("--filter", "2", "--kind", "q_scale", "--change", "0")
        assert r.returncode == 2 and "factor in (0, 1e4]" in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
        r = inject("--sensor", "1", "--kind", "q_scale", "--change", "2")
        assert r.returncode == 2 and "names filter_id, not sensor_id" in r.stderr
    finally:
        replay.terminate()
        replay.wait(timeout=30)
        log.close()
        svc.stop()
    assert "fault command: filter 2: q_scale x10 from" in (tmp_path / "replay.log").read_text()
