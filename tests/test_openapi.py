"""Schemathesis against the service's own OpenAPI document, every check, on a service that
monitors a calibrated fleet: no request may make the server fail (5xx)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from .procs import ENV, _sim, start_service

pytestmark = [pytest.mark.zenoh, pytest.mark.e2e]


@pytest.mark.slow
def test_no_request_makes_the_server_fail(tmp_path: Path) -> None:
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent))
    assert exe is not None, "schemathesis is in the dev extra"
    svc = start_service(tmp_path)
    try:
        subprocess.run(_sim(svc, steps=2300), check=True, timeout=120, capture_output=True, env=ENV)
        svc.wait_window_end(2049)
        r = subprocess.run(
            [exe, "run", f"{svc.api}/openapi.json", "--checks", "all",
             "--exclude-path-regex", "events",  # a stream that never ends by itself
             "-H", f"Authorization: Bearer {svc.token}", "--max-examples", "30",
             "--request-timeout", "10", "--seed", "1", "--no-color"],
            capture_output=True, text=True, timeout=300, env=ENV,
        )  # fmt: skip
        out = r.stdout + r.stderr
        assert "API Operations" in out and "Tested: 14" in out, out[-3000:]
        assert "Server error" not in out, out[-6000:]
        assert svc.get("/health").json()["status"] == "ok"
        log = svc.log_path.read_text()
        assert "Traceback" not in log, log[-3000:]
    finally:
        svc.stop()
