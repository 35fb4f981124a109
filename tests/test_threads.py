"""The thread policy: the cores busy with other work are left out; a user's setting wins."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from threadpoolctl import threadpool_info

from povl.threads import allowed_cores, busy_cores, configure_threads

BUSY = "import os, sys\nos.sched_setaffinity(0, {int(sys.argv[1])})\nwhile True:\n    pass\n"


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_a_core_running_a_busy_loop_counts_as_busy() -> None:
    core = allowed_cores()[0]
    loop = subprocess.Popen([sys.executable, "-c", BUSY, str(core)])
    try:
        import time

        time.sleep(0.3)
        assert busy_cores([core], sample_s=0.3) == 1
    finally:
        loop.kill()
        loop.wait()


def test_the_requested_threads_win_and_blas_gets_one(restore_threads, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("POVL_THREADS", "2")
    assert configure_threads(1) == 1 and torch.get_num_threads() == 1
    blas = [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]
    assert blas and all(n == 1 for n in blas)
    assert configure_threads() == 2, "POVL_THREADS without a request"
    monkeypatch.delenv("POVL_THREADS")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert configure_threads() == 1
    monkeypatch.delenv("OMP_NUM_THREADS")
    chosen = configure_threads()
    assert 1 <= chosen <= len(os.sched_getaffinity(0))
