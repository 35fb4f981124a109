"""The executors of the parallel stages: a local process pool and Ray give the same results in order."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from povl.errors import PovlInputError
from povl.executor import Executor, ordered_map
from tests.conftest import run_povl

_OFFSET: list[int] = []


def _set_offset(offset: int) -> None:
    _OFFSET[:] = [offset]


def _square_plus_offset(x: int) -> int:
    return x * x + _OFFSET[0]


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray instance (2 CPUs) for the module's tests."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


@pytest.mark.parametrize("executor", [Executor(workers=1), Executor(workers=2)], ids=["serial", "pool"])
def test_the_local_executor_maps_in_order_after_each_workers_initializer(executor: Executor) -> None:
    jobs = list(range(7))
    assert list(ordered_map(_square_plus_offset, jobs, executor, _set_offset, (3,))) == [x * x + 3 for x in jobs]


def test_ray_maps_in_order_after_each_actors_initializer(ray_session) -> None:
    jobs = list(range(9))
    got = list(ordered_map(_square_plus_offset, jobs, Executor("ray", workers=2), _set_offset, (5,)))
    assert got == [x * x + 5 for x in jobs]
    assert ray_session.is_initialized(), "a running Ray instance is used, not shut down"


def test_bad_executor_settings_are_one_line_errors() -> None:
    with pytest.raises(PovlInputError, match="unknown executor"):
        Executor("dask")
    with pytest.raises(PovlInputError, match="Ray cluster"):
        Executor("local", address="auto")
    with pytest.raises(PovlInputError, match="at least 1"):
        Executor("ray", workers=0)


def test_a_study_on_ray_stores_the_same_results_as_the_local_pool(short_prepared: Path, tmp_path: Path) -> None:
    """Two scenarios planned by two Ray actors give the per-scenario results of one local process."""
    runs = {}
    for name, flags in (("local", ["--workers", "1"]), ("ray", ["--executor", "ray", "--workers", "2"])):
        out = tmp_path / name
        result = run_povl("plan", "--data", str(short_prepared), "--no-model", "--max-scenarios", "2",
                          "--out", str(out), *flags)
        assert result.returncode == 0, result.stderr
        runs[name] = {f.name: json.loads(f.read_text())["results"] for f in sorted((out / "scenarios").glob("*.json"))}
    assert len(runs["local"]) == 2 and runs["local"].keys() == runs["ray"].keys()
    for key, local in runs["local"].items():
        for mine, theirs in zip(local, runs["ray"][key], strict=True):
            timing = {"solve_ms", "plan_ms", "step_ms"}
            assert {k: v for k, v in mine.items() if k not in timing} == \
                {k: v for k, v in theirs.items() if k not in timing}
    result = run_povl("plan", "--data", str(short_prepared), "--no-model", "--ray-address", "auto",
                      "--out", str(tmp_path / "bad"))
    assert result.returncode == 2 and "Ray cluster" in result.stderr and "Traceback" not in result.stderr
