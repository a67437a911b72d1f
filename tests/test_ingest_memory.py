"""The service's glibc tuning (``fdi_service.ingest.tune_malloc``): a worker thread's per-step
temporaries must stay in the heap instead of being handed back to the OS and faulted in
again at every step (the cost measured through the routers by ``benchmarks.routed``).

Each case runs in a fresh interpreter, because the thresholds are the process's: a thread
makes and frees 2.4 MB temporaries 200 times, and counts its own minor page faults. Page
faults count pages, not time: the figures do not depend on the machine's load.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from fdi_service.ingest import tune_malloc

CHURN = """
import resource, sys, threading
import numpy as np
from fdi_service.ingest import tune_malloc
tuned = tune_malloc() if sys.argv[1] == "tuned" else False
out = {}
def run():
    a = np.ones((300, 1000))
    r0 = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
    for _ in range(200):
        b = a * 2.0
        c = b + a
        del b, c
    out["faults"] = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - r0
t = threading.Thread(target=run)
t.start()
t.join()
print(int(tuned), out["faults"])
"""

#: pages of one 2.4 MB temporary (4 kB pages)
PAGES = 300 * 1000 * 8 // 4096

glibc = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc only")


def _churn(mode: str, **env: str) -> tuple[bool, int]:
    out = subprocess.run(
        [sys.executable, "-c", CHURN, mode],
        capture_output=True, text=True, check=True, timeout=120,
        env=dict(os.environ, OPENBLAS_NUM_THREADS="1", **env),
    )  # fmt: skip
    tuned, faults = out.stdout.split()
    return tuned == "1", int(faults)


@glibc
def test_tuned_thresholds_keep_a_threads_temporaries_in_the_heap():
    plain_tuned, plain = _churn("plain")
    tuned, faults = _churn("tuned")
    assert not plain_tuned and tuned
    # untuned, each round's temporaries are mapped afresh: about two of them faulted in
    assert plain > 100 * PAGES, plain
    # tuned, the heap keeps them: the first rounds' pages, and little after
    assert faults < 10 * PAGES, faults


@glibc
def test_the_tuning_can_be_turned_off():
    tuned, faults = _churn("tuned", FDI_MALLOC_TUNING="off")
    assert not tuned
    assert faults > 100 * PAGES, faults


def test_tune_malloc_says_whether_it_took():
    if platform.libc_ver()[0] == "glibc":
        assert tune_malloc() is True
    else:
        assert tune_malloc() is False
