"""The robot's sans-IO core as a state machine (h11's way): inputs in, state and outbox out.

Algorithm 1's phases: partition -> stopped (mode explore, waiting for every mode estimate to be at least
explore) -> wait (tour planned, n T with u = 0) -> tour -> cover; Algorithm 2's broadcast in the robot's
own slot; neighbours' messages taken only from neighbours, and never stale ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents import core
from protocol.config import load_scenario
from protocol.records import CommandMsg, FloodMsg, ModeEvent, Observation, PhaseEvent, RobotStateMsg, TourEvent

# two robots: robot 0 owns the left half of a 4 x 4 basis, robot 1 the right
OVERRIDES = [
    "robots.count=2",
    "basis.per_side=4",
    "integration.resolution=20",
    "control.tdma_period=0.5",
    "estimator.phi_eps_max=0.05",
]
N_T = 2 * 0.5


def params(robot: int = 0, algorithm: str = "robust") -> core.RobotParams:
    return core.make_params(load_scenario(None, [*OVERRIDES, f"run.algorithm={algorithm}"]), robot, 0.05)


def observation(tick: int, position, *, robot: int = 0, neighbours=(1,), dt: float = 0.05) -> Observation:
    p = np.asarray(position, dtype=float)
    return Observation(
        robot=robot,
        seq=tick,
        stamp=tick * dt,
        tick=tick,
        position=p,
        samples=np.array([[p[0], p[1], 0.5]]),
        neighbours=neighbours,
    )


def neighbour_state(seq: int, position=(0.9, 0.5), robot: int = 1) -> RobotStateMsg:
    return RobotStateMsg(
        robot=robot,
        seq=seq,
        stamp=0.0,
        tick=seq,
        position=np.asarray(position, float),
        a_hat=np.full(16, 1e-3),
        mode=0,
        phase="partition",
        used=(),
        centroid=np.array([0.9, 0.5]),
        lam_max=1e-6,
        lam_min=1e-6,
        beta_norm=0.0,
        mass=0.0,
    )


def kinds(out) -> list[str]:
    return [type(m).__name__ for m in out]


def test_a_robust_robot_starts_in_partition_and_a_baseline_in_cover():
    assert core.initial_state(params()).phase == "partition"
    assert core.initial_state(params()).flood.modes == (0, 0)
    assert core.initial_state(params(algorithm="standard")).phase == "cover"


def test_each_step_says_what_happened_then_its_state_then_its_command():
    p = params()
    state, out = core.on_observation(p, core.initial_state(p), observation(0, (0.1, 0.1)), now=0.0)
    assert kinds(out) == ["RobotStateMsg", "CommandMsg"]
    st, cmd = out
    assert (st.seq, cmd.seq, st.tick, cmd.tick) == (0, 0, 0, 0) and st.phase == "partition" and st.mode == 0
    assert np.linalg.norm(cmd.velocity) == pytest.approx(p.v_max)  # partition driving is saturated
    state, out = core.on_observation(p, state, observation(1, (0.11, 0.11)), now=0.05)
    assert [m.seq for m in out] == [1, 1]  # per-kind sequence numbers


def to_the_wait(p: core.RobotParams):
    """Robot 0 through partition and the wait for robot 1's explore: (state, its tour event, its position)."""
    state = core.initial_state(p)
    state, _ = core.on_observation(p, state, observation(0, (0.1, 0.5)), now=0.0)  # learns of robot 1's cell
    state, verdict = core.on_message(p, state, neighbour_state(0))
    assert verdict == "used"
    state, out = core.on_observation(p, state, observation(1, (0.1, 0.5)), now=0.05)
    target = state.position + out[-1].velocity / p.gain  # the mean of its centres
    state, out = core.on_observation(p, state, observation(2, target), now=0.1)
    assert kinds(out) == ["ModeEvent", "RobotStateMsg", "CommandMsg"]
    assert (out[0].mode, out[0].phase, out[0].tick) == ("explore", "stopped", 2)
    assert state.phase == "stopped" and state.flood.modes == (1, 0)
    assert np.all(out[-1].velocity == 0)
    state, out = core.on_observation(p, state, observation(3, target), now=0.15)
    assert kinds(out) == ["RobotStateMsg", "CommandMsg"] and state.phase == "stopped"  # robot 1 is not there yet
    state, verdict = core.on_message(p, state, FloodMsg(robot=1, seq=0, stamp=0.2, modes=(0, 1)))
    assert verdict == "used" and state.flood.modes == (1, 1)  # element-wise max
    state, out = core.on_observation(p, state, observation(4, target), now=0.2)
    assert kinds(out) == ["TourEvent", "RobotStateMsg", "CommandMsg"]
    tour = out[0]
    assert tour.wait_until == pytest.approx(0.2 + N_T) and tour.modes == (1, 1)
    assert set(tour.centres) == {0, 1, 4, 5, 8, 9, 12, 13}  # the left half of the grid, each once
    assert state.phase == "wait" and np.all(out[-1].velocity == 0)
    return state, tour, target


def test_partition_ends_at_the_mean_of_its_centres_then_it_waits_for_everyone():
    to_the_wait(params())


def test_the_n_T_wait_then_the_tour_then_cover():
    p = params()
    state, tour, position = to_the_wait(p)
    tick, now = 5, 0.25
    while now < tour.wait_until - 1e-9:  # u = 0 for n T
        state, out = core.on_observation(p, state, observation(tick, position), now=now)
        assert np.all(out[-1].velocity == 0) and state.phase == "wait"
        tick, now = tick + 1, now + 0.05
    state, out = core.on_observation(p, state, observation(tick, position), now=now)
    assert isinstance(out[0], PhaseEvent) and out[0].phase == "tour" and state.phase == "tour"
    visited = []
    for _ in range(2000):  # drive the tour exactly as commanded
        command = out[-1]
        position = state.position + command.velocity * p.dt
        tick, now = tick + 1, now + 0.05
        state, out = core.on_observation(p, state, observation(tick, position), now=now)
        visited += [c for c, w in zip(tour.centres, tour.waypoints) if np.allclose(w, position, atol=1e-9)]
        if state.phase == "cover":
            break
    assert state.phase == "cover" and isinstance(out[0], ModeEvent) and out[0].mode == "cover"
    assert sorted(set(visited)) == sorted(tour.centres)  # every waypoint reached
    assert state.flood.own == 2


def test_messages_from_non_neighbours_themselves_or_the_past_are_not_used():
    p = params()
    state, _ = core.on_observation(p, core.initial_state(p), observation(0, (0.1, 0.5), neighbours=()), now=0.0)
    assert core.on_message(p, state, neighbour_state(0))[1] == "not-neighbour"
    assert core.on_message(p, state, neighbour_state(0, robot=0))[1] == "self"
    state, _ = core.on_observation(p, state, observation(1, (0.1, 0.5)), now=0.05)
    state, verdict = core.on_message(p, state, neighbour_state(5))
    assert verdict == "used"
    assert core.on_message(p, state, neighbour_state(5))[1] == "stale"
    assert core.on_message(p, state, neighbour_state(4))[1] == "stale"
    state, _ = core.on_observation(p, state, observation(2, (0.1, 0.5), neighbours=()), now=0.1)
    assert state.known == {}  # forgets a robot that stops being a neighbour


def test_it_broadcasts_once_a_period_in_its_own_slot():
    p = params(robot=1)  # slot [0.25, 0.5) of each 0.5 s period, broadcasting at its middle
    state = core.initial_state(p)
    assert core.next_deadline(p, state, 0.0) == pytest.approx(0.375)
    state, out = core.on_timer(p, state, 0.2)
    assert out == []
    state, out = core.on_timer(p, state, 0.38)
    assert kinds(out) == ["FloodMsg"] and out[0].modes == (0, 0) and out[0].seq == 0
    state, again = core.on_timer(p, state, 0.45)
    assert again == []  # once a period
    assert core.next_deadline(p, state, 0.45) == pytest.approx(0.875)
    state, out = core.on_timer(p, state, 0.9)
    assert out[0].seq == 1


def test_a_baseline_covers_from_the_first_step():
    p = params(algorithm="standard")
    state, out = core.on_observation(p, core.initial_state(p), observation(0, (0.3, 0.3)), now=0.0)
    assert kinds(out) == ["RobotStateMsg", "CommandMsg"] and out[0].phase == "cover" and out[0].mode == 2
    assert isinstance(out[1], CommandMsg)


def test_a_rejection_is_numbered_with_the_events():
    p = params()
    state, ev = core.rejected(p, core.initial_state(p), key="rac/x/robot/1/state", reason="bad", count=1, now=0.5)
    assert (ev.seq, ev.robot, ev.count) == (0, 0, 1)
    state, ev = core.rejected(p, state, key="k", reason="r" * 1000, count=2, now=0.6)
    assert ev.seq == 1 and len(ev.reason) == 400
    assert not isinstance(ev, TourEvent)


def test_a_batch_of_messages_is_taken_in_as_one_at_a_time():
    p = params()
    state, _ = core.on_observation(p, core.initial_state(p), observation(0, (0.1, 0.5)), now=0.0)
    batch = [
        neighbour_state(5),
        neighbour_state(4),  # stale, behind the one just taken
        FloodMsg(robot=1, seq=0, stamp=0.1, modes=(0, 1)),
        neighbour_state(2, robot=0),  # itself
        neighbour_state(3, robot=3),  # not a neighbour
        neighbour_state(6, position=(0.8, 0.4)),
        FloodMsg(robot=1, seq=1, stamp=0.2, modes=(2, 0)),
    ]
    one_by_one, verdicts = state, []
    for msg in batch:
        one_by_one, verdict = core.on_message(p, one_by_one, msg)
        verdicts.append(verdict)
    together, batch_verdicts = core.on_messages(p, state, batch)
    assert batch_verdicts == verdicts == ["used", "stale", "used", "self", "not-neighbour", "used", "used"]
    assert together.flood.modes == one_by_one.flood.modes == (2, 1)
    assert together.known.keys() == one_by_one.known.keys() == {1}
    assert together.known[1].seq == 6 and np.array_equal(together.known[1].position, (0.8, 0.4))
    assert core.on_messages(p, state, [])[0] is state
