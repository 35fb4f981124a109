"""One scenario run once per forecaster, each from the same world state.

A world that is expensive to bring to a scenario's warm-up start (the SUMO co-simulation re-runs the
recording's simulation from time 0 to get there, 1.5-6 s) says so with ``forkable``: it is brought
there once, and every forecaster's run happens in a forked copy of this process, which starts from
exactly that state and hands its trace back through a pipe; the parent's simulation stays the
recording's, so the next scenario of the recording goes straight on from it. What a run leaves in
the world beyond the simulation (``World.carried``: the SUMO world's next new track id) is handed
back, so the runs give what they gave one after the other in one process. Everything else (the
replay world, a platform without ``fork``) runs the forecasters one after the other.

The pipe carries a NumPy archive (:mod:`povl.closed_loop.trace_transport`, read without pickle). A
parent that has run PyTorch or OpenMP work in threads must not fork; the study's parent runs
PyTorch on one thread only (which starts no thread pool: its forecasters' warm-up, so that no
child's first step sets up the kernels) and steps SUMO; the forecasts are made in the children.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from povl.closed_loop.forecasters import Forecaster
from povl.closed_loop.scenario_runner import ClosedLoop
from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.closed_loop.scoring import ScenarioTrace
from povl.closed_loop.trace_transport import error_bytes, read_trace, trace_bytes
from povl.closed_loop.world import World
from povl.errors import PovlInputError, SimulationError


def run_forecasters(loop: ClosedLoop, scene: RecordingScene, scenario: Scenario, forecasters: Sequence[Forecaster],
                    world: World, record: bool = False) -> list[ScenarioTrace]:
    """``loop.run`` of ``scenario`` in ``world`` with each of ``forecasters``, in order."""
    if not (getattr(world, "forkable", False) and hasattr(os, "fork")):
        return [loop.run(scene, scenario, f, record=record, world=world) for f in forecasters]
    world.reset(scenario, loop.warm_up_steps(scene, scenario))  # the shared state every run starts from
    return [_forked_run(loop, scene, scenario, f, world, record) for f in forecasters]


def _forked_run(loop: ClosedLoop, scene: RecordingScene, scenario: Scenario, forecaster: Forecaster, world: World,
                record: bool) -> ScenarioTrace:
    """One run in a forked child of this process; its trace (or its error) comes back through a pipe."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: run, send, and leave without the parent's exit handlers (SUMO, temp files)
        os.close(read_end)
        status = 0
        try:
            trace = loop.run(scene, scenario, forecaster, record=record, world=world)
            payload = trace_bytes(trace, world.carried())
        except BaseException as error:  # handed to the parent, which raises it
            payload, status = error_bytes(error), 1
        try:
            with os.fdopen(write_end, "wb") as pipe:
                pipe.write(payload)
        finally:
            os._exit(status)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as pipe:
        payload = pipe.read()
    _, wait_status = os.waitpid(pid, 0)
    if not payload:
        raise RuntimeError(f"the run of {forecaster.name} on scenario {scenario} ended without a result "
                           f"(status {wait_status})")
    outcome, carried = read_trace(payload)
    if not isinstance(outcome, ScenarioTrace):  # the child's error, in one line
        raise {"SimulationError": SimulationError, "PovlInputError": PovlInputError}.get(
            outcome["type"], RuntimeError)(outcome["message"])
    world.carry(carried)  # what a run in this process would have left behind (SUMO: the next new track id)
    return outcome
