"""Bring your own tracker on recorded traffic: the FilterPy and Stone Soup CV trackers of
``clients/examples`` publish what the replay's built-in tracker publishes, and through the
Reporter SDK the service tests them as it tests the built-in one."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clients.examples.replay_driver import cell_batches
from fdi_service.monitor import Monitor, MonitorConfig
from vessel_sim.ais import clean, read_reports
from vessel_sim.replay import Replay, ReplayConfig, sample_path

from .procs import ENV, start_service


def _same_batches(module: str, cycles: int) -> None:
    mod = pytest.importorskip(f"clients.examples.{module}")
    reports = clean(read_reports(sample_path()))
    builtin, own = Replay(reports, ReplayConfig()), Replay(reports, ReplayConfig())
    worst = 0.0
    for k, batches in enumerate(cell_batches(own, mod.trackers(own))):
        for a, b in zip(builtin.step().estimates, batches, strict=True):
            np.testing.assert_array_equal(a.ship_ids, b.ship_ids)
            np.testing.assert_array_equal(a.track_age, b.track_age)
            np.testing.assert_array_equal(a.measured_mask, b.measured_mask)
            if a.ship_ids.size:
                scale = max(1.0, float(np.abs(a.innovation).max()))
                worst = max(worst, float(np.abs(a.innovation - b.innovation).max()) / scale)
                np.testing.assert_allclose(a.innovation_cov, b.innovation_cov, rtol=1e-9)
                np.testing.assert_allclose(a.y_pred, b.y_pred, rtol=1e-12, atol=1e-6)
        if k + 1 == cycles:
            break
    assert worst < 1e-9


def test_filterpy_cv_is_the_builtin_tracker() -> None:
    pytest.importorskip("filterpy")
    _same_batches("filterpy_cv", 509)


@pytest.mark.slow
def test_stonesoup_cv_is_the_builtin_tracker() -> None:
    pytest.importorskip("stonesoup")
    _same_batches("stonesoup_cv", 120)


@pytest.mark.slow
@pytest.mark.parametrize("module, cycles", [("filterpy_cv", None), ("stonesoup_cv", 300)])
def test_sdk_examples_end_to_end(tmp_path: Path, module: str, cycles: int | None) -> None:
    """Through Zenoh and the service: the windows' bank and tuning statistics are those of
    the built-in tracker's batches in an in-process monitor."""
    pytest.importorskip("filterpy" if module == "filterpy_cv" else "stonesoup")
    svc = start_service(tmp_path, "--fleet", "solent")
    try:
        args = ["--fleet", "solent", "--zenoh-connect", svc.endpoint]
        args += [] if cycles is None else ["--cycles", str(cycles)]
        r = subprocess.run(
            [sys.executable, "-m", f"clients.examples.{module}", *args],
            capture_output=True,
            text=True,
            timeout=240,
            env=ENV,
        )
        assert r.returncode == 0, r.stderr
        svc.wait_idle()
        reports = svc.get("/fleets/solent/reports", limit=100).json()
        assert reports, "no window tested"
        got = {
            d["window_index"]: [b["statistic"] for b in d["bank"] + d["tuning"]] for d in reports
        }
        # the built-in tracker's batches, the same cycles, in an in-process monitor
        rp = Replay(clean(read_reports(sample_path())), ReplayConfig(fleet="solent"))
        m = Monitor(MonitorConfig())
        for d in rp.descriptors():
            m.add_descriptor(d)
        want = {}
        for _ in range(cycles or rp.n_steps):
            for b in rp.step().estimates:
                for d in m.ingest(b):
                    want[d.window_index] = [x.statistic for x in d.bank + d.tuning]
        assert set(got) == set(want)
        for w in got:
            np.testing.assert_allclose(got[w], want[w], rtol=1e-6)
    finally:
        svc.stop()
