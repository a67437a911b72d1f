"""``fdi listen`` stops on Ctrl-C and SIGTERM on its normal path, and a teardown that hangs
is bounded: a real listener process (a Zenoh peer alone on loopback), signalled once its
handlers are in place."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from .conftest import free_port
from .procs import ENV

pytestmark = [pytest.mark.zenoh]


def _catches(pid: int, sig: int) -> bool:
    """Whether process ``pid`` has a handler of its own for ``sig`` (``SigCgt``, Linux)."""
    with open(f"/proc/{pid}/status") as f:
        caught = next(int(line.split()[1], 16) for line in f if line.startswith("SigCgt:"))
    return bool(caught >> (sig - 1) & 1)


def _listener() -> subprocess.Popen[str]:
    """``fdi listen`` on a Zenoh peer of its own, waited for until it handles SIGTERM (it
    does from the start of its loop's setup; Python alone handles only SIGINT)."""
    p = subprocess.Popen(
        [sys.executable, "-m", "clients.cli", "listen", "--json", "--duration", "600",
         "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not _catches(p.pid, signal.SIGTERM):
        if p.poll() is not None or time.monotonic() > deadline:
            p.kill()
            out, err = p.communicate()
            pytest.fail(f"the listener did not come up (rc {p.returncode}): {err[-2000:]}")
        time.sleep(0.05)
    return p


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_listen_stops_on_a_signal_with_its_status(sig: int, status: int) -> None:
    p = _listener()
    try:
        p.send_signal(sig)
        out, err = p.communicate(timeout=60)
    finally:
        p.kill()
        p.communicate()
    # the normal path: no traceback (neither a KeyboardInterrupt nor the teardown watchdog's)
    assert p.returncode == status, err
    assert "Traceback" not in err and "Thread 0x" not in err, err


def test_a_teardown_that_hangs_is_cut_short_with_every_threads_traceback() -> None:
    """After the stop signal, a process that does not exit within ``TEARDOWN_S`` prints its
    threads' tracebacks and exits with 1 (here the teardown is a 600 s sleep)."""
    code = (
        "import os, signal, time\n"
        "from clients import cli\n"
        "cli.TEARDOWN_S = 1.0\n"
        "stop = cli._Stop()\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "assert stop.event.wait(60) and stop.status(0) == 143\n"
        "time.sleep(600)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=ENV
    )
    assert r.returncode == 1, r.stderr
    assert "Timeout (0:00:01)!" in r.stderr, r.stderr  # faulthandler's watchdog fired
    assert 'File "<string>", line 7' in r.stderr, r.stderr  # at the sleep it cut short
