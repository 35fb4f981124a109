"""How many threads a process computes with, chosen for a machine that may be doing other work.

PyTorch's intra-op threads wait for each other at every operation, so one core taken by another
process slows a two-thread training to the pace of the thread that shares it — measured at 0.41×
of its quiet speed on 2 cores (``benchmarks/threads.py``), where one thread keeps its own speed.
So by default a process uses the cores that are **free when it starts**: each core of its affinity
is sampled over ``SAMPLE_S`` from ``/proc/stat``, and one more than ``BUSY_SHARE`` busy with other
work is left out (at least one thread; every allowed core where ``/proc/stat`` cannot be read).

numpy's OpenBLAS gets one thread in such a process: its small products gain nothing from more, and
its spinning threads beside PyTorch's took 2.5× the time of a streaming step.

A user overrides the choice with ``--threads N`` (``train``, ``evaluate``, ``predict``) or the
environment variable ``POVL_THREADS``; PyTorch's ``OMP_NUM_THREADS`` is honoured as well.
"""

from __future__ import annotations

import os
import time

SAMPLE_S = 0.2  # [s] how long the cores' load is sampled
BUSY_SHARE = 0.5  # a core busier than this with other work is not used
THREADS_VARIABLE = "POVL_THREADS"


def allowed_cores() -> list[int]:
    """The cores this process may run on."""
    try:
        return sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return list(range(os.cpu_count() or 1))


def busy_cores(cores: list[int], sample_s: float = SAMPLE_S) -> int | None:
    """How many of ``cores`` were more than ``BUSY_SHARE`` busy over ``sample_s`` (``None``: unknown)."""
    first = _core_times()
    if first is None:
        return None
    time.sleep(sample_s)
    second = _core_times()
    if second is None:
        return None
    busy = 0
    for core in cores:
        if core not in first or core not in second:
            continue
        (idle0, total0), (idle1, total1) = first[core], second[core]
        elapsed = total1 - total0
        if elapsed > 0 and 1.0 - (idle1 - idle0) / elapsed > BUSY_SHARE:
            busy += 1
    return busy


def _core_times() -> dict[int, tuple[int, int]] | None:
    """Per core: (idle, total) jiffies from ``/proc/stat``; ``None`` where it cannot be read."""
    try:
        with open("/proc/stat", encoding="ascii") as stat:
            lines = [line.split() for line in stat if line.startswith("cpu") and line[3:4].isdigit()]
    except OSError:
        return None
    out = {}
    for fields in lines:
        values = [int(v) for v in fields[1:]]
        idle = values[3] + (values[4] if len(values) > 4 else 0)  # idle + iowait
        out[int(fields[0][3:])] = (idle, sum(values[:8]))
    return out


def free_core_count() -> int:
    """The allowed cores not busy with other work now (at least 1)."""
    cores = allowed_cores()
    busy = busy_cores(cores)
    return max(1, len(cores) - (busy or 0))


def configure_threads(requested: int | None = None) -> int:
    """Set this process's PyTorch intra-op threads — ``requested``, else ``POVL_THREADS``, else
    ``OMP_NUM_THREADS``, else the free cores (:func:`free_core_count`) — and one OpenBLAS thread;
    return the PyTorch threads."""
    import torch
    from threadpoolctl import threadpool_limits

    threads = requested
    for variable in (THREADS_VARIABLE, "OMP_NUM_THREADS"):
        if threads is None and os.environ.get(variable, "").isdigit() and int(os.environ[variable]) > 0:
            threads = int(os.environ[variable])
    threads = max(1, threads if threads is not None else free_core_count())
    torch.set_num_threads(threads)
    threadpool_limits(limits=1, user_api="blas")
    return threads
