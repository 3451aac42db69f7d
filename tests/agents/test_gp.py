"""The Gaussian-process plugin as a sans-IO core: what a step sends, when it stops exploring, which samples
it takes in and relays (each a bounded number of times, once per receiver), and its record's checks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import small_scenario
from hypothesis import given
from hypothesis import strategies as st

from agents.algorithm import RobotSetup
from agents.geometry import make_geometry
from agents.gp import ALGORITHM as GP
from agents.gp import relay
from agents.gp.records import GPStateMsg, RelayedSamples
from agents.plugins import checked, params_of
from protocol.errors import WireError
from protocol.records import Observation
from protocol.wire import Limits, decode, encode

LIMITS = Limits(n=4, m=36, bounds=(0.0, 1.0, 0.0, 1.0))


def setup(robot: int = 0, *params: str):
    s = checked(small_scenario("algorithm.kind=gp", *(f"algorithm.params.{p}" for p in params)))
    return GP.configure(RobotSetup(robot, s, make_geometry(s)), params_of(s))


def obs(tick: int, position=(0.3, 0.3), reading: float = 0.4, neighbours=(1,), robot: int = 0) -> Observation:
    return Observation(
        robot=robot, seq=tick, stamp=tick * 0.05, tick=tick, position=position,
        samples=[(*position, reading)], neighbours=(robot, *neighbours),
    )  # fmt: skip


def neighbour(seq: int, samples: RelayedSamples | None = None, robot: int = 1, position=(0.8, 0.7)) -> GPStateMsg:
    return GPStateMsg(
        robot=robot, seq=seq, stamp=0.0, tick=seq, position=position, mode=1, phase="tour", used=(0,),
        centroid=position, target=position, weights=np.zeros(4), samples=samples or RelayedSamples(), held=0,
    )  # fmt: skip


def columns(samples: list[tuple[float, float, float, int, int]]) -> RelayedSamples:
    x, y, phi, origin, serial = zip(*samples)
    return RelayedSamples(x=x, y=y, phi=phi, origin=origin, serial=serial)


def test_a_step_sends_one_state_and_one_command_and_explores_until_its_cell_is_known_or_time_is_up():
    config = setup(0, "explore_s=1.0")
    state = GP.initial(config)
    assert state.phase == "tour"
    state, out = GP.on_observation(config, state, obs(0), 0.0)
    assert [type(m).__name__ for m in out] == ["GPStateMsg", "CommandMsg"]
    report, cmd = out
    assert report.mode == 1 and report.phase == "tour" and report.max_std > 0 and report.held == 1
    assert not np.allclose(report.target, report.centroid)  # it drives to where it is unsure, not the centroid
    assert np.linalg.norm(cmd.velocity) <= config.v_max + 1e-12
    for tick in range(1, 21):  # one simulated second by its clock
        state, out = GP.on_observation(config, state, obs(tick), tick * 0.05)
    assert [type(m).__name__ for m in out] == ["ModeEvent", "GPStateMsg", "CommandMsg"]
    assert out[0].mode == "cover" and out[1].mode == 2 and np.allclose(out[1].target, out[1].centroid)
    state, out = GP.on_observation(config, state, obs(21), 21 * 0.05)
    assert [type(m).__name__ for m in out] == ["GPStateMsg", "CommandMsg"]  # the mode moves on once
    assert [m.seq for m in out] == [21, 21]  # the 22nd state and command


def test_with_no_exploration_it_covers_from_its_first_step():
    config = setup(0, "explore_s=0")
    state = GP.initial(config)
    state, (report, cmd) = GP.on_observation(config, state, obs(0), 0.0)
    assert state.phase == "cover" and report.mode == 2 and report.max_std is None
    assert np.allclose(report.target, report.centroid)
    toward = report.centroid - report.position
    cross = cmd.velocity[0] * toward[1] - cmd.velocity[1] * toward[0]
    assert np.dot(cmd.velocity, toward) > 0 and abs(cross) < 1e-12  # straight for it


@pytest.mark.parametrize("novelty, most", [("0.05", 1), ("0.02", 2)])
def test_a_reading_where_it_is_already_sure_is_not_taken_in_and_one_elsewhere_is(novelty, most):
    """Standing still, it takes in readings until the variance there is below ``novelty`` of the prior's: one
    at 5% (a sample leaves noise^2 + ... = 2.8% of it), two at 2% (the noise averaged), then none."""
    config = setup(0, "explore_s=0", f"novelty={novelty}")
    state = GP.initial(config)
    held = []
    for tick in range(8):
        state, (report, _) = GP.on_observation(config, state, obs(tick, reading=0.4), tick * 0.05)
        held.append(report.held)
    assert held[-1] == most and held[most - 1 :] == [most] * (9 - most) and state.serial == most
    state, (report, _) = GP.on_observation(config, state, obs(8, position=(0.7, 0.2)), 0.4)
    assert report.held == most + 1 and state.serial == most + 1


def test_each_sample_is_relayed_a_bounded_number_of_times_and_taken_once_whatever_path_brings_it():
    config = setup(0, "explore_s=0", "relay_repeats=2", "message_samples=3", "novelty=0.05")
    state = GP.initial(config)
    state, (first, _) = GP.on_observation(config, state, obs(0, neighbours=(1, 2)), 0.0)  # it learns its neighbours
    far = [(0.9, 0.9, 0.8, 3, 0), (0.1, 0.9, 0.2, 3, 1), (0.9, 0.1, 0.3, 1, 4), (0.5, 0.9, 0.6, 2, 0)]
    msgs = [neighbour(1, columns(far[:3])), neighbour(1, columns(far[1:]), robot=2), neighbour(2, robot=3)]
    state, verdicts = GP.on_messages(config, state, msgs)
    assert verdicts == ["used", "used", "not-neighbour"]
    assert len(state.pending) == 4  # the duplicate through robot 2 taken once
    state, verdicts = GP.on_messages(config, state, [neighbour(0, columns([(0.3, 0.3, 0.4, 0, 0)]))])
    assert verdicts == ["stale"] and len(state.pending) == 4  # its own sample, echoed back, is not taken
    sent = list(zip(first.samples.origin, first.samples.serial))  # its own first reading
    for tick in range(1, 8):
        state, (report, _) = GP.on_observation(config, state, obs(tick, neighbours=(1, 2)), tick * 0.05)
        assert len(report.samples) <= 3
        sent += list(zip(report.samples.origin, report.samples.serial))
    assert report.held == 5  # its own first reading and the four relayed to it
    counts = {key: sent.count(key) for key in set(sent)}
    assert counts == {key: 2 for key in [(0, 0), (3, 0), (3, 1), (1, 4), (2, 0)]}


@given(
    batches=st.lists(st.integers(0, 12), min_size=1, max_size=8),
    per_message=st.integers(1, 6),
    repeats=st.integers(1, 4),
)
def test_the_outbox_sends_every_sample_exactly_its_repeats_however_they_queue(batches, per_message, repeats):
    outbox, serial, sent = relay.Outbox(), 0, []
    for size in batches:
        new = [relay.Sample(0.0, 0.0, 0.0, 1, serial + k) for k in range(size)]
        serial += size
        outbox = relay.queue(outbox, new, repeats=repeats)
        batch, outbox = relay.take(outbox, per_message)
        assert len(batch) <= per_message
        sent += [s.serial for s in batch]
    while outbox.entries:
        batch, outbox = relay.take(outbox, per_message)
        sent += [s.serial for s in batch]
    assert sorted(sent) == sorted(k for k in range(serial) for _ in range(repeats))


@given(serials=st.lists(st.integers(0, 5000), min_size=1, max_size=400), probe=st.integers(0, 5000))
def test_what_is_marked_seen_stays_seen_and_the_window_is_bounded(serials, probe):
    seen = relay.Seen()
    for start in range(0, len(serials), 37):
        seen = relay.mark(seen, [relay.Sample(0, 0, 0, 2, s) for s in serials[start : start + 37]])
    assert all(seen.has(2, s) for s in serials) and not seen.has(3, serials[0])
    assert len(seen.recent[2]) <= relay.WINDOW
    if probe not in serials and probe > max(serials):
        assert not seen.has(2, probe)  # a newer one is news
    fresh = relay.fresh(seen, [relay.Sample(0, 0, 0, 2, probe), relay.Sample(0, 0, 0, 2, probe)], robot=0)
    assert len(fresh) == (0 if seen.has(2, probe) else 1)


def test_the_estimate_it_sends_is_the_posterior_mean_and_a_wrong_size_is_none():
    config = setup(0, "explore_s=0")
    state = GP.initial(config)
    state, (report, _) = GP.on_observation(config, state, obs(0, reading=0.9), 0.0)
    g = config.geometry.grid
    mean = GP.estimate(config, report, g.xs, g.ys)
    assert mean.shape == (g.ys.size, g.xs.size)
    ix, iy = np.abs(g.xs - 0.3).argmin(), np.abs(g.ys - 0.3).argmin()
    assert mean[iy, ix] > 0.8 and abs(mean[0, -1] - config.mean) < 1e-3  # learnt where it sampled, prior far away
    assert GP.estimate(config, neighbour(0), g.xs, g.ys) is None


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda w: {**w, "samples": {**w["samples"], "y": []}}, "state.samples: expected columns of one length"),
        (lambda w: {**w, "samples": {k: v * 70 for k, v in w["samples"].items()}}, "up to 64"),
        (lambda w: {**w, "samples": {**w["samples"], "origin": [9]}}, "state.samples.origin: expected a robot id"),
        (lambda w: {**w, "samples": {**w["samples"], "x": [7.0]}}, "state.samples[0]: expected a point in Q's box"),
        (lambda w: {**w, "samples": {**w["samples"], "phi": [1e9]}}, "readings of at most 1e6"),
        (lambda w: {**w, "target": {"x": 2.0, "y": 0.5}}, "state.target: expected a point in Q's box"),
        (lambda w: {**w, "samples": {**w["samples"], "serial": [-1]}}, "expected `int` >= 0"),
        (lambda w: {**w, "weights": "AAAA"}, "expected a whole number of float64"),
        (lambda w: {**w, "max_std": None}, "expected `float`, got `null`"),
        (lambda w: {k: v for k, v in w.items() if k != "held"}, "missing required field `held`"),
    ],
)
def test_a_bad_gp_state_on_the_wire_is_refused_in_one_line(change, message):
    wire = json.loads(encode(neighbour(3, columns([(0.2, 0.3, 0.4, 1, 7)]))))
    with pytest.raises(WireError) as caught:
        decode(GPStateMsg, json.dumps(change(wire)).encode(), LIMITS)
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_a_good_one_round_trips():
    msg = neighbour(3, columns([(0.2, 0.3, 0.4, 1, 7), (0.5, 0.5, 0.1, 3, 0)]))
    back = decode(GPStateMsg, encode(msg), LIMITS)
    assert encode(back) == encode(msg) and isinstance(back, GPStateMsg)
