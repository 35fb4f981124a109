"""Where the parallel stages run: a process pool on this machine, or Ray (this machine or a cluster).

``povl simulate``, ``povl prepare`` and ``povl plan`` map one function over independent jobs (a
recording, a scenario) whose results depend on the job alone, never on the worker that ran it, so
the same jobs give the same results on either executor, in the same order.

* ``local`` (default): ``concurrent.futures.ProcessPoolExecutor`` with ``workers`` processes (one:
  in this process).
* ``ray``: ``workers`` Ray actors, one CPU each, fed in order by ``ray.util.ActorPool``. Without an
  address a local Ray instance is started with ``workers`` CPUs and stopped afterwards; with one
  (``auto``, ``ray://HEAD:10001``) the jobs go to that cluster. Every node needs the same ``povl``
  installed and the job's inputs (recordings, prepared folders, checkpoints) at the same paths, e.g.
  a shared file system; the results come back to this process, which writes them. Ray is the
  optional ``ray`` extra (``pip install -e ".[ray]"``).

Each worker runs one BLAS/OpenMP thread: two workers each spinning a second thread on two cores
ran at half speed.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

from povl.errors import PovlInputError

EXECUTORS = ("local", "ray")
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class Executor:
    """How to run a stage's jobs.

    Attributes:
        kind: ``local`` or ``ray``.
        workers: parallel workers (``None``: this machine's cores; on a Ray cluster, its CPUs).
        address: Ray only: the cluster to use (``None``: start a local one).
    """

    kind: str = "local"
    workers: int | None = None
    address: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise PovlInputError(f"unknown executor {self.kind!r}: one of {', '.join(EXECUTORS)}")
        if self.workers is not None and self.workers < 1:
            raise PovlInputError(f"workers must be at least 1, got {self.workers}")
        if self.address is not None and self.kind != "ray":
            raise PovlInputError("an executor address is a Ray cluster's: use it with --executor ray")

    def worker_count(self, jobs: int, cluster_cpus: int | None = None) -> int:
        """Workers for ``jobs`` jobs: ``workers``, else the CPUs of a Ray cluster (``cluster_cpus``) or of
        this machine; never more than the jobs."""
        available = self.workers or cluster_cpus or os.cpu_count() or 1
        return max(1, min(available, jobs))


def ordered_map(function: Callable[[Any], Any], jobs: Sequence[Any], executor: Executor | None = None,
                initializer: Callable[..., None] | None = None, initargs: tuple[Any, ...] = (),
                spawn: bool = False) -> Iterator[Any]:
    """``function(job)`` for each of ``jobs``, yielded in their order as they complete.

    ``initializer(*initargs)`` runs once in every worker before its first job (in this process when
    one local worker runs them all). ``spawn``: local worker processes start fresh rather than forked
    (needed where the parent holds threads or a SUMO connection)."""
    executor = executor or Executor()
    if not jobs:
        return iter(())
    if executor.kind == "ray":
        return _ray_map(function, jobs, executor, initializer, initargs)
    workers = executor.worker_count(len(jobs))
    if workers == 1:
        return _serial(function, jobs, initializer, initargs)
    return _pool_map(function, jobs, workers, initializer, initargs, spawn)


def _serial(function: Callable[[Any], Any], jobs: Iterable[Any], initializer: Callable[..., None] | None,
            initargs: tuple[Any, ...]) -> Iterator[Any]:
    if initializer is not None:
        initializer(*initargs)
    for job in jobs:
        yield function(job)


def _pool_map(function: Callable[[Any], Any], jobs: Sequence[Any], workers: int,
              initializer: Callable[..., None] | None, initargs: tuple[Any, ...], spawn: bool) -> Iterator[Any]:
    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    context = multiprocessing.get_context("spawn") if spawn else None  # fresh processes read those variables
    with ProcessPoolExecutor(workers, mp_context=context, initializer=initializer, initargs=initargs) as pool:
        yield from pool.map(function, jobs, chunksize=1)


def _ray_map(function: Callable[[Any], Any], jobs: Sequence[Any], executor: Executor,
             initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> Iterator[Any]:
    try:
        import ray
        from ray.util import ActorPool
    except ImportError:
        raise PovlInputError("--executor ray needs Ray: pip install -e \".[ray]\"") from None
    started = not ray.is_initialized()
    if started:
        threads = {name: "1" for name in THREAD_VARIABLES}
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                   "runtime_env": {"env_vars": threads}, "configure_logging": False}
        try:
            if executor.address is None:
                ray.init(num_cpus=executor.worker_count(len(jobs)), **options)
            else:
                ray.init(address=executor.address, **options)
        except (ConnectionError, RuntimeError, ValueError) as error:
            raise PovlInputError(f"Ray cannot start or reach {executor.address or 'a local instance'}: "
                                 f"{str(error).splitlines()[0] if str(error) else type(error).__name__}") from None
    try:
        workers = executor.worker_count(len(jobs), int(ray.cluster_resources().get("CPU", 1)))
        worker = ray.remote(num_cpus=1)(_RayWorker)
        actors = [worker.remote(initializer, initargs) for _ in range(workers)]
        pool = ActorPool(actors)
        yield from pool.map(lambda actor, job: actor.run.remote(function, job), list(jobs))
    finally:
        if started:
            ray.shutdown()


class _RayWorker:
    """A Ray actor: the stage's worker state, set up once, then one job per call."""

    def __init__(self, initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
        if initializer is not None:
            initializer(*initargs)

    def run(self, function: Callable[[Any], Any], job: Any) -> Any:
        return function(job)
