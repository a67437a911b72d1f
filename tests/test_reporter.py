"""Bring your own filters: the reporter SDK checks what it sends as the service would, and a
FilterPy KalmanFilter running one cell of the grid is monitored like the simulator's own."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.reporter import Reporter, ReportError
from vessel_sim.fleet import Fleet, FleetConfig

from .procs import ENV, start_service

ONSET = 2100


def _batch(n: int = 3) -> dict[str, Any]:
    return {
        "ship_ids": np.arange(n),
        "track_age": np.full(n, 400),
        "y_pred": np.zeros((n, 3)),
        "innovation": np.full((n, 3), 0.1),
        "innovation_cov": np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
        "u": np.zeros((n, 3)),
        "z": np.full((n, 3), 0.1),
    }


def test_reporter_rejects_what_the_service_would_drop() -> None:
    d = Fleet(FleetConfig()).descriptors()[1]
    rep = Reporter(None, d)  # batch() needs no session
    assert rep.batch(5, 5.0, **_batch())[:4] == b"FDIE"

    def reason(**change: Any) -> str:
        with pytest.raises(ReportError) as exc:
            rep.batch(5, 5.0, **{**_batch(), **change})
        return exc.value.reason

    nan = _batch()["innovation"]
    nan[1, 2] = np.nan
    assert reason(innovation=nan) == "non_finite"
    bad = _batch()["innovation_cov"]
    bad[0] = -np.eye(3)
    assert reason(innovation_cov=bad) == "bad_covariance"
    assert reason(ship_ids=np.array([0, 0, 1])) == "bad_ids"
    assert reason(u=np.zeros((2, 3))) == "bad_shape"
    assert reason(y_pred=np.zeros((3, 2))) == "bad_shape"
    with pytest.raises(ReportError) as exc:
        Reporter(None, {**d.model_dump(), "cell_spread": -1.0})
    assert exc.value.reason == "bad_descriptor" and "cell_spread" in str(exc.value)
    with pytest.raises(RuntimeError, match="not started"):
        rep.publish(5, 5.0, **_batch())


@pytest.mark.slow
def test_filterpy_cell_is_monitored_like_the_simulators_filters(tmp_path: Path) -> None:
    svc = start_service(tmp_path)
    try:
        subprocess.run(
            [sys.executable, "-m", "clients.examples.filterpy_cell", "--cell", "2", "--steps",
             "3600", "--model-error", "d11=1%", "--error-at", str(ONSET), "--zenoh-connect",
             svc.endpoint],
            check=True, timeout=180, capture_output=True, env=ENV,
        )  # fmt: skip
        reports = svc.wait_window_end(3600 - 51)
    finally:
        svc.stop()
    before = [r for r in reports if r["window_end"] < ONSET]
    after = [r for r in reports if r["window_start"] >= ONSET]
    assert before and not any(r["alarm"] for r in before)
    nis = {c["filter_id"]: c["nis_mean"] for c in before[0]["consistency"]}
    assert 2.7 < nis[2] < 3.3  # the FilterPy filter is as consistent as the others
    assert len(after) >= 5 and all(r["isolated"][:1] == [2] for r in after)


def test_reporter_waits_for_the_service_and_reads_its_queue(tmp_path: Path) -> None:
    """wait_for_service sees the service's liveliness token; queue_fill reads its ingest
    queue through fdi/services/{instance}/ingest (None when no service answers)."""
    import zenoh

    from fdi_service.zenoh_config import zenoh_config

    from .conftest import free_port

    lonely = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(listen=[lonely])) as s:
        rep = Reporter(s, Fleet(FleetConfig()).descriptors()[0])
        assert rep.wait_for_service(timeout=1.0) is False
        assert rep.queue_fill() is None
    svc = start_service(tmp_path)
    try:
        with zenoh.open(zenoh_config(connect=[svc.endpoint])) as s:
            rep = Reporter(s, Fleet(FleetConfig()).descriptors()[0])
            assert rep.wait_for_service(timeout=20.0) is True
            fill = rep.queue_fill()
            assert fill is not None and 0.0 <= fill <= 1.0
            rep.pace()  # an empty queue: returns at once
            assert rep.paused == 0.0
    finally:
        svc.stop()
