"""The robot's asyncio runtime in process, on the memory transport: the test plays the world.

It feeds the agent a start and observations, and checks what the agent publishes, whom it listens to,
what it rejects (and that a rejection changes nothing), and when it stops."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from agents import core
from agents.algorithm import RobotSetup
from agents.geometry import make_geometry
from agents.gp import ALGORITHM as GP
from agents.gp.records import GPStateMsg, RelayedSamples
from agents.paper import ROBUST
from agents.plugins import checked, params_of
from agents.runtime import RobotAgent
from protocol.config import load_scenario
from protocol.faults import FaultModel
from protocol.keys import Keys
from protocol.records import (
    FloodMsg,
    Observation,
    RejectedEvent,
    RobotEvent,
    RobotStateMsg,
    StartMsg,
    StopMsg,
    TourEvent,
)
from protocol.transport import Envelope, MemoryHub, MemoryTransport
from protocol.wire import Limits, decode, encode

OVERRIDES = ["robots.count=3", "basis.per_side=4", "integration.resolution=20", "estimator.phi_eps_max=0.05"]
KEYS = Keys("inproc")


def strictly_increasing_ns():
    """The wall clock in ns, but never the same reading twice: the world's messages have a strict order."""
    last = 0

    def now() -> int:
        nonlocal last
        last = max(last + 1, time.time_ns())
        return last

    return now


class World:
    """The test's side of the hub: publishes like the world, and keeps every envelope per key in order."""

    def __init__(self, hub: MemoryHub) -> None:
        self.transport = MemoryTransport(hub, clock_ns=strictly_increasing_ns())
        self.seen: dict[str, list[Envelope]] = {}
        self.transport.subscribe(KEYS.everything, lambda env: self.seen.setdefault(env.key, []).append(env))
        self.seq = 0

    def publish(self, key: str, payload: bytes | object) -> None:
        data = payload if isinstance(payload, bytes) else encode(payload)
        self.transport.publish(key, data, seq=self.seq, stamp_ns=time.time_ns())
        self.seq += 1

    def on(self, key: str) -> list[Envelope]:
        return self.seen.get(key, [])


async def until(condition, timeout: float = 10.0) -> None:
    """Let the agent's loop run until ``condition()`` holds (each pass yields to it)."""
    async with asyncio.timeout(timeout):
        while not condition():
            await asyncio.sleep(0)


def agent_on(hub: MemoryHub, robot: int = 0, *, faults: list[str] = ()) -> RobotAgent:
    s = load_scenario(None, [*OVERRIDES, *faults])
    return RobotAgent(
        ROBUST,
        core.make_params(s, robot, 0.05),
        robot,
        MemoryTransport(hub),
        KEYS,
        limits=Limits.of(s),
        faults=FaultModel(s.faults, s.run.seed),
    )


def observation(tick: int, neighbours=(1,), robot: int = 0, position=(0.2, 0.2)) -> Observation:
    p = np.asarray(position, float)
    return Observation(
        robot=robot,
        seq=tick,
        stamp=tick * 0.05,
        tick=tick,
        position=p,
        samples=np.array([[p[0], p[1], 0.5]]),
        neighbours=neighbours,
    )


def state_of(robot: int, seq: int) -> RobotStateMsg:
    return RobotStateMsg(
        robot=robot,
        seq=seq,
        stamp=0.0,
        tick=seq,
        position=np.array([0.8, 0.8]),
        a_hat=np.full(16, 0.5),
        mode=0,
        phase="partition",
        used=(),
        centroid=np.array([0.8, 0.8]),
        lam_max=1e-6,
        lam_min=1e-6,
        beta_norm=0.0,
        mass=0.0,
    )


async def started(hub: MemoryHub, agent: RobotAgent) -> tuple[World, asyncio.Task]:
    world = World(hub)
    task = asyncio.create_task(agent.run())
    await until(lambda: KEYS.alive("robot", agent.robot) in hub.tokens)
    world.publish(KEYS.control("start"), StartMsg(start_unix_ns=time.time_ns(), speedup=20.0, run_id="inproc"))
    await until(lambda: agent.clock is not None)
    return world, task


async def test_it_answers_each_observation_with_a_state_and_a_command_and_listens_to_its_neighbours_only():
    hub = MemoryHub()
    agent = agent_on(hub)
    world, task = await started(hub, agent)
    world.publish(KEYS.observation(0), observation(0, neighbours=(1,)))
    await until(lambda: world.on(KEYS.robot(0, "cmd")))
    state = decode(RobotStateMsg, world.on(KEYS.robot(0, "state"))[0].payload, agent.limits)
    assert state.tick == 0 and state.phase == "partition"
    subscribed = {expr for expr, _ in hub.subscriptions}
    assert {KEYS.robot(1, "state"), KEYS.robot(1, "flood")} <= subscribed
    assert KEYS.robot(2, "state") not in subscribed  # not a neighbour: not listened to
    world.publish(KEYS.observation(0), observation(1, neighbours=(2,)))  # the graph changes
    await until(lambda: len(world.on(KEYS.robot(0, "cmd"))) == 2)
    subscribed = {expr for expr, _ in hub.subscriptions}
    assert KEYS.robot(2, "state") in subscribed and KEYS.robot(1, "state") not in subscribed
    world.publish(KEYS.control("stop"), StopMsg(reason="test"))
    await asyncio.wait_for(task, 5)


@pytest.mark.parametrize(
    "key, payload, reason",
    [
        (KEYS.observation(0), b"[" * 300_000, "observation: message of"),
        (KEYS.observation(0), b"5", "expected `object`, got `int`"),
        (KEYS.robot(1, "state"), b'{"robot": NaN}', "JSON is malformed"),
        (KEYS.robot(1, "state"), encode(state_of(2, 0)), "claims to be robot 2"),
        (KEYS.robot(1, "flood"), b'{"robot": 1, "seq": 0, "stamp": 0, "modes": [0]}', "flood.modes: expected 3"),
        (KEYS.control("start"), b"\xff", "start: JSON is malformed"),
    ],
)
async def test_a_bad_message_is_rejected_counted_and_said_and_changes_nothing(key, payload, reason):
    hub = MemoryHub()
    agent = agent_on(hub)
    world, task = await started(hub, agent)
    world.publish(KEYS.observation(0), observation(0))
    await until(lambda: world.on(KEYS.robot(0, "cmd")))
    before = agent.state
    world.publish(key, payload)
    if key.startswith(KEYS.robot(1, "")):  # a neighbour's message waits for the next step
        world.publish(KEYS.observation(0), observation(1))
    await until(lambda: world.on(KEYS.robot(0, "event")))
    event = decode(RobotEvent, world.on(KEYS.robot(0, "event"))[0].payload, agent.limits)
    assert isinstance(event, RejectedEvent) and reason in event.reason and event.key == key
    assert agent.state.known == before.known and agent.state.flood.modes == before.flood.modes
    assert sum(v for k, v in agent.counts.items() if k.startswith("rejected:")) == 1
    world.publish(KEYS.control("stop"), StopMsg(reason="test"))
    await asyncio.wait_for(task, 5)


async def test_only_a_valid_stop_stops_it():
    hub = MemoryHub()
    agent = agent_on(hub)
    world, task = await started(hub, agent)
    world.publish(KEYS.control("stop"), b"garbage")
    world.publish(KEYS.control("stop"), b'{"why": 1}')
    world.publish(KEYS.observation(0), observation(0))
    await until(lambda: world.on(KEYS.robot(0, "cmd")))
    assert not task.done()
    world.publish(KEYS.control("stop"), StopMsg(reason="done"))
    await asyncio.wait_for(task, 5)
    assert KEYS.alive("robot", 0) not in hub.tokens  # its token went with it
    assert agent.counts["rejected:stop"] == 2


async def test_it_broadcasts_its_tuple_in_its_own_slot_by_its_clock():
    hub = MemoryHub()
    agent = agent_on(hub, robot=2)
    world, task = await started(hub, agent)
    await until(lambda: len(world.on(KEYS.robot(2, "flood"))) >= 2, timeout=10)
    floods = [decode(FloodMsg, e.payload, agent.limits) for e in world.on(KEYS.robot(2, "flood"))]
    period = agent.config.tdma_period
    for f in floods:  # slot [2 T / 3, T) of each period, by its own (here: perfect) clock
        phase = (f.stamp % period) / period
        assert 2 / 3 <= phase < 1.0
    assert [f.seq for f in floods][:2] == [0, 1]
    world.publish(KEYS.control("stop"), StopMsg(reason="test"))
    await asyncio.wait_for(task, 5)


async def test_a_step_takes_in_only_what_arrived_before_its_observation():
    """A process behind its inbox steps observation k with what came before it: a flood that came after
    waits for the next step. Taken in early, it let a robot plan its tour at a tick when the last robot to
    stop was still moving."""
    hub = MemoryHub()
    agent = agent_on(hub)
    world, task = await started(hub, agent)
    target = tuple(agent.config.tour_centres.mean(axis=0))  # its partition target while it knows no neighbour
    commands = lambda: len(world.on(KEYS.robot(0, "cmd")))  # noqa: E731
    world.publish(KEYS.observation(0), observation(0, position=target))
    await until(lambda: commands() == 1)  # it stops, in explore, and listens to robot 1
    world.publish(KEYS.observation(0), observation(1, position=target))
    world.publish(KEYS.robot(1, "flood"), FloodMsg(robot=1, seq=0, stamp=0.05, modes=(0, 1, 1)))
    await until(lambda: commands() == 2)  # both were waiting when it stepped observation 1
    world.publish(KEYS.observation(0), observation(2, position=target))
    await until(lambda: commands() == 3)
    events = [decode(RobotEvent, e.payload, agent.limits) for e in world.on(KEYS.robot(0, "event"))]
    assert [e.tick for e in events if isinstance(e, TourEvent)] == [2]
    world.publish(KEYS.control("stop"), StopMsg(reason="test"))
    await asyncio.wait_for(task, 5)


async def test_the_fault_layer_holds_late_copies_and_logs_its_decisions():
    hub = MemoryHub()
    agent = agent_on(hub, faults=["faults.scope=robots", "faults.delay=constant", "faults.delay_mean=1.0"])
    world, task = await started(hub, agent)
    world.publish(KEYS.observation(0), observation(0))
    await until(lambda: world.on(KEYS.robot(0, "cmd")))
    sent = time.monotonic()
    world.publish(KEYS.robot(1, "state"), state_of(1, 3))
    await until(lambda: agent.counts["state:used"] == 1)
    assert time.monotonic() - sent >= 1.0 / 20 * 0.9  # 1 s of run time at speed-up 20
    await until(lambda: world.on(KEYS.faults(0)), timeout=5)
    world.publish(KEYS.control("stop"), StopMsg(reason="test"))
    await asyncio.wait_for(task, 5)


def gp_agent_on(hub: MemoryHub) -> RobotAgent:
    s = checked(load_scenario(None, [*OVERRIDES, "algorithm.kind=gp"]))
    config = GP.configure(RobotSetup(0, s, make_geometry(s)), params_of(s))
    return RobotAgent(GP, config, 0, MemoryTransport(hub), KEYS, limits=Limits.of(s))


def gp_state(robot: int, seq: int, **changes) -> GPStateMsg:
    fields = dict(
        robot=robot, seq=seq, stamp=0.0, tick=seq, position=(0.8, 0.8), mode=1, phase="tour", used=(),
        centroid=(0.8, 0.8), target=(0.8, 0.8), weights=np.zeros(3), held=1,
        samples=RelayedSamples(x=(0.9,), y=(0.9,), phi=(0.7,), origin=(robot,), serial=(seq,)),
    )  # fmt: skip
    return GPStateMsg(**{**fields, **changes})


async def test_the_runtime_drives_a_plugin_with_its_own_records_and_rejects_what_does_not_decode_as_them():
    hub = MemoryHub()
    agent = gp_agent_on(hub)
    world, task = await started(hub, agent)
    world.publish(KEYS.observation(0), observation(0, neighbours=(1,)))
    await until(lambda: world.on(KEYS.robot(0, "cmd")))
    sent = decode(GPStateMsg, world.on(KEYS.robot(0, "state"))[0].payload, agent.limits)
    assert sent.phase == "tour" and sent.held == 1
    subscribed = {expr for expr, _ in hub.subscriptions}
    assert KEYS.robot(1, "state") in subscribed and KEYS.robot(1, "flood") not in subscribed  # no flood channel
    world.publish(KEYS.robot(1, "state"), encode(state_of(1, 0)))  # the paper's record: not a GP state
    world.publish(KEYS.robot(1, "state"), gp_state(1, 1, samples=RelayedSamples(x=(0.9,))))  # columns differ
    world.publish(KEYS.robot(1, "state"), gp_state(1, 2))  # a good one
    world.publish(KEYS.observation(0), observation(1, neighbours=(1,)))
    await until(lambda: len(world.on(KEYS.robot(0, "event"))) >= 2 and len(world.on(KEYS.robot(0, "cmd"))) == 2)
    reasons = [decode(RobotEvent, e.payload, agent.limits).reason for e in world.on(KEYS.robot(0, "event"))]
    assert any("object contains unknown field `a_hat`" in r for r in reasons), reasons
    assert any("state.samples: expected columns of one length" in r for r in reasons), reasons
    assert agent.counts["state:used"] == 1 and sum(v for k, v in agent.counts.items() if k.startswith("rejected")) == 2
    assert agent.state.heard[1].seq == 2 and agent.state.seen.has(1, 2)  # the good one's sample was taken
    world.publish(KEYS.control("stop"), StopMsg(reason="test"))
    await asyncio.wait_for(task, 5)
