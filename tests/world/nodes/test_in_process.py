"""A whole multi-process run in one process: the world process, the recorder and every robot agent, the
same classes the processes run, on the memory transport in one event loop on virtual time.

It shows the runtime code end to end in seconds, without sockets and without depending on the
machine's speed (virtual time never lets a deadline pass while something computes): the run converges
to the lockstep runner's result, the log it writes reads back whole, and losing every robot is an
outcome."""

from __future__ import annotations

import asyncio
import json

import pytest
from conftest import rac_in_process, small_scenario
from virtual_time import run_virtual

from agents.algorithm import RobotSetup
from agents.plugins import algorithm_of, params_of
from agents.runtime import RobotAgent
from protocol.clock import clock_models
from protocol.config import scenario_to_toml
from protocol.faults import FaultModel
from protocol.keys import Keys
from protocol.transport import MemoryHub, MemoryTransport
from protocol.wire import Limits, encode
from world.analysis.checkers import run_checks
from world.analysis.runlog import read_run
from world.nodes.recorder import RecorderProcess
from world.nodes.world_process import WorldProcess
from world.sim.lockstep import run_lockstep, summary
from world.sim.resolve import resolve_scenario
from world.sim.truth import compute_truth, run_context


def in_process(tmp_path, *overrides: str, stop_robots_at: float | None = None, with_context: bool = True):
    """Run a small scenario with every node in this process; (world summary, log path, robot agents).
    ``with_context=False``: the recorder got no run context from the world (its query timed out)."""
    scenario = small_scenario("network.speedup=1", *overrides)
    truth = compute_truth(scenario)
    resolved = resolve_scenario(scenario, truth)
    hub = MemoryHub()
    keys = Keys("inproc")
    n = resolved.robots.count
    algorithm = algorithm_of(resolved)
    clocks = clock_models(resolved.clocks, n, resolved.run.seed)
    path = tmp_path / "inproc.mcap"
    nodes = {}

    def build(loop):
        wall = loop.wall_ns
        nodes["agents"] = [
            RobotAgent(
                algorithm,
                algorithm.configure(RobotSetup(i, resolved, truth.geometry), params_of(resolved)),
                i,
                MemoryTransport(hub, clock_ns=wall),
                keys,
                limits=Limits.of(resolved),
                clock_model=clocks[i],
                faults=FaultModel(resolved.faults, resolved.run.seed),
                wall=wall,
            )
            for i in range(n)
        ]
        nodes["world"] = WorldProcess(scenario, truth, MemoryTransport(hub, clock_ns=wall), keys, wall=wall)
        nodes["recorder"] = RecorderProcess(
            MemoryTransport(hub, clock_ns=wall),
            keys,
            path,
            scenario_toml=scenario_to_toml(resolved, with_docs=False).encode(),
            context=run_context(truth) if with_context else None,
            flush_interval=0.2,
            wall=wall,
        )
        return main()

    async def main():
        agents, world, recorder = nodes["agents"], nodes["world"], nodes["recorder"]
        tasks = [asyncio.create_task(a.run()) for a in agents]
        recording = asyncio.create_task(recorder.run())
        if stop_robots_at is not None:

            async def kill_all():
                while world.model.t < stop_robots_at:
                    await asyncio.sleep(0.01)  # a poll of the simulated clock, in the test's own loop
                for task, agent in zip(tasks, agents):
                    task.cancel()  # the agent ends; its transport's close below takes its token away
                    agent.transport.close()

            asyncio.create_task(kill_all())
        result = await asyncio.wait_for(world.run(), 120)
        await asyncio.wait_for(asyncio.gather(*tasks, return_exceptions=True), 30)
        await asyncio.wait_for(recording, 30)
        return result

    result = run_virtual(build)
    return result, path, nodes["agents"], (scenario, truth)


def test_a_whole_run_in_process_converges_to_the_lockstep_result_and_logs_it(tmp_path):
    result, path, agents, (scenario, truth) = in_process(tmp_path)
    assert result.outcome == "converged", result
    assert result.missed_ticks == 0 and result.worst_lateness_s < 1e-9, result  # virtual time: never late
    lock = summary(run_lockstep(scenario, truth), truth)
    assert result.cost == pytest.approx(lock["cost"], rel=0.02)
    assert result.l2 == pytest.approx(lock["l2"], rel=0.05)
    run = read_run(path)
    assert run.damage.ok, run.damage.describe()
    assert run.final_status.status == "done" and run.recorder_summary.status == "finished"
    assert run.rejected == 0 and run.sequences.total_gaps == 0
    verdicts = {v.name: v.status for v in run_checks(run)}
    assert all(status == "true" for name, status in verdicts.items() if name != "cost-monotone"), verdicts
    assert all(agent.counts["sent:state"] > 100 for agent in agents)


def test_losing_every_robot_in_process_ends_the_run_with_that_outcome(tmp_path):
    result, path, _, _ = in_process(tmp_path, stop_robots_at=2.0)
    assert result.outcome.startswith("every robot is gone at t = ") and result.alive == 0
    run = read_run(path)
    assert run.final_status.status == "failed" and run.final_status.reason == result.outcome
    assert any(line.level >= 4 and "every robot is gone" in line.message for line in run.world_log)
    assert encode(result)  # the summary is strict JSON: no NaN reached the encoder


def test_a_log_recorded_without_the_run_context_still_carries_its_scenario(tmp_path):
    """A recorder whose context query timed out keeps the scenario it was served: the log reads back and
    every log tool works on it and says what it lacks."""
    _, path, _, (scenario, _) = in_process(tmp_path, with_context=False)
    run = read_run(path)
    assert run.scenario is not None and run.scenario.robots.count == scenario.robots.count
    assert run.basis is None and run.grids == {}
    missing = "missing: attachment phi.npy; attachment phi_optimal.npy; attachment basis.json"
    inspect = rac_in_process("inspect", str(path))
    assert inspect.returncode == 0 and missing in inspect.stdout, inspect.stderr
    check = rac_in_process("check", str(path))
    assert missing in check.stdout, check.stdout
    assert "whether it is vacuous is unknown: the log has no basis.json" in check.stdout, check.stdout
    verdicts = json.loads(rac_in_process("check", str(path), "--json").stdout)["verdicts"]
    bound = next(v for v in verdicts if v["name"] == "bound-17")
    assert bound["status"] == "true" and bound["stats"]["vacuous"] is None
    plot = rac_in_process("plot", str(path), "--out", str(tmp_path / "plots"))
    assert plot.returncode == 0, plot.stderr
    drawn = {p.name for p in (tmp_path / "plots").glob("*.png")}
    assert "fig4_trajectories.png" in drawn, drawn  # Q from the scenario
    assert "fig3_weighting_functions.png" not in drawn, drawn  # no phi grids, no basis for phi_hat


@pytest.mark.parametrize("kind", ["gp"])
def test_a_plugins_run_in_process_lands_where_its_lockstep_run_does(tmp_path, kind):
    """The robot runtime drives a plugin unchanged: the same run in virtual time, every node in this process,
    ends near the lockstep runner's (the GP's relays arrive in another order, so not bit for bit)."""
    result, path, _, (scenario, truth) = in_process(tmp_path, f"algorithm.kind={kind}", "algorithm.params.explore_s=8")
    assert result.outcome == "converged", result
    lock = summary(run_lockstep(scenario, truth), truth)
    assert result.cost == pytest.approx(lock["cost"], rel=0.02)  # measured: 1.4% apart, L2 10% (0.084, 0.076)
    assert result.l2 <= 1.25 * lock["l2"] and abs(result.t - lock["end_time"]) < 2.0
    run = read_run(path)
    assert run.rejected == 0 and run.sequences.total_gaps == 0 and run.algorithm.name == kind
    assert {v.name: v.status for v in run_checks(run) if v.status != "not applicable"} == {
        name: "true" for name in run.algorithm.properties
    }
