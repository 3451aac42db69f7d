"""Fault models: their statistics match their configuration, and every decision is a function of the seed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.clock import ClockModel, clock_models
from protocol.config import load_scenario
from protocol.faults import CollisionWindow, FaultModel, ReceiverFaults, gilbert_rates, network_fault_end, unit


def model(*overrides: str, seed: int = 0) -> FaultModel:
    return FaultModel(load_scenario(None, list(overrides)).faults, seed)


def lost_fraction(m: FaultModel, count: int, *, sender: int = 1, receiver: int = 2) -> np.ndarray:
    return np.array([m.decide("flood", sender, receiver, seq, 0.0).lost for seq in range(count)])


def test_unit_draws_are_uniform_and_deterministic():
    u = np.array([unit(7, "x", k) for k in range(20000)])
    assert abs(u.mean() - 0.5) < 0.01 and abs(u.var() - 1 / 12) < 0.005
    assert unit(7, "x", 3) == unit(7, "x", 3) != unit(8, "x", 3)


@pytest.mark.parametrize("p", [0.05, 0.3, 0.7])
def test_bernoulli_loss_rate_within_its_confidence_interval(p):
    lost = lost_fraction(model("faults.loss=bernoulli", f"faults.loss_rate={p}"), 20000)
    sigma = math.sqrt(p * (1 - p) / lost.size)
    assert abs(lost.mean() - p) < 4 * sigma


@pytest.mark.parametrize("loss, burst", [(0.1, 2.0), (0.3, 5.0), (0.5, 10.0)])
def test_gilbert_elliott_mean_loss_and_burst_length(loss, burst):
    lost = lost_fraction(
        model("faults.loss=gilbert", f"faults.loss_rate={loss}", f"faults.burst_length={burst}"), 200_000
    )
    # bursts: runs of consecutive losses
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    # loss is correlated: the effective sample size is about N / (2 B)
    sigma = math.sqrt(loss * (1 - loss) / (lost.size / (2 * burst)))
    assert abs(lost.mean() - loss) < 4 * sigma
    assert runs.mean() == pytest.approx(burst, rel=0.05)
    to_bad, to_good = gilbert_rates(loss, burst)
    assert to_good == pytest.approx(1 / burst) and to_bad / (to_bad + to_good) == pytest.approx(loss)


def test_bursty_loss_does_not_depend_on_arrival_order():
    a = model("faults.loss=gilbert", "faults.loss_rate=0.3", "faults.burst_length=4")
    b = model("faults.loss=gilbert", "faults.loss_rate=0.3", "faults.burst_length=4")
    seqs = np.random.default_rng(0).permutation(500)
    forward = [a.decide("flood", 1, 2, s, 0.0).lost for s in range(500)]
    shuffled = {int(s): b.decide("flood", 1, 2, int(s), 0.0).lost for s in seqs}
    assert forward == [shuffled[s] for s in range(500)]


def test_the_same_seed_gives_the_same_decisions_and_another_seed_others():
    conf = (
        "faults.loss=bernoulli",
        "faults.loss_rate=0.4",
        "faults.delay=exponential",
        "faults.delay_mean=0.1",
        "faults.duplicate_rate=0.2",
        "faults.scope=robots",
    )
    a, b, c = model(*conf, seed=3), model(*conf, seed=3), model(*conf, seed=4)
    ids = [(kind, s, r, q) for kind in ("flood", "state") for s in range(3) for r in range(3) for q in range(50)]
    da = [a.decide(k, s, r, q, 1.0) for k, s, r, q in ids]
    assert da == [b.decide(k, s, r, q, 1.0) for k, s, r, q in ids]
    assert da != [c.decide(k, s, r, q, 1.0) for k, s, r, q in ids]


def test_delay_models_and_duplication():
    const = model("faults.delay=constant", "faults.delay_mean=0.04")
    assert {const.decide("flood", 0, 1, q, 0.0).delays for q in range(20)} == {(0.04,)}
    uni = model("faults.delay=uniform", "faults.delay_mean=0.05", "faults.delay_jitter=0.02")
    d = np.array([uni.decide("flood", 0, 1, q, 0.0).delays[0] for q in range(20000)])
    assert d.min() >= 0.03 and d.max() <= 0.07 and abs(d.mean() - 0.05) < 0.001
    # jitter reorders: a later message can arrive before an earlier one (sent 10 ms apart)
    arrivals = 0.01 * np.arange(d.size) + d
    assert np.count_nonzero(np.diff(arrivals) < 0) > 1000
    exp = model("faults.delay=exponential", "faults.delay_mean=0.1")
    e = np.array([exp.decide("flood", 0, 1, q, 0.0).delays[0] for q in range(20000)])
    assert abs(e.mean() - 0.1) < 4 * 0.1 / math.sqrt(e.size) and abs(np.median(e) - 0.1 * math.log(2)) < 0.005
    dup = model("faults.duplicate_rate=0.25")
    copies = np.array([len(dup.decide("flood", 0, 1, q, 0.0).delays) for q in range(20000)])
    assert abs((copies == 2).mean() - 0.25) < 4 * math.sqrt(0.25 * 0.75 / copies.size)


def test_scope_flood_leaves_states_alone_and_faults_stop_at_active_until():
    m = model("faults.loss=bernoulli", "faults.loss_rate=1.0", "faults.active_until=10")
    assert m.decide("flood", 0, 1, 0, 5.0).lost
    assert not m.decide("state", 0, 1, 0, 5.0).lost
    assert not m.decide("flood", 0, 1, 0, 10.0).lost
    assert network_fault_end(m.faults) == 10.0
    assert network_fault_end(load_scenario(None).faults) == 0.0


def test_partitions_cut_members_off_during_their_window():
    m = model("faults.partitions=[{kind='isolate',robot=2,start=1,end=3,members=[2]}]")
    assert m.decide("flood", 2, 0, 0, 2.0).reason == "partition"
    assert m.decide("flood", 0, 2, 0, 2.0).reason == "partition"
    assert not m.decide("flood", 0, 1, 0, 2.0).lost
    assert not m.decide("flood", 2, 0, 0, 3.0).lost and not m.decide("flood", 2, 0, 0, 0.5).lost


def test_collisions_lose_both_broadcasts_within_the_airtime_only():
    radio = CollisionWindow(0.01)
    radio.offer(1, 0, 1.000, "a")
    radio.offer(2, 0, 1.005, "b")  # overlaps a
    radio.offer(3, 0, 1.030, "c")  # clear
    radio.offer(3, 1, 1.035, "d")  # the same sender again is no collision
    out = {payload: lost for _, _, payload, lost in radio.release(2.0)}
    assert out == {"a": True, "b": True, "c": False, "d": False}
    assert radio.release(3.0) == []


def test_clock_models_follow_the_configuration():
    clocks = load_scenario(
        None, ["clocks.offset_max=0.1", "clocks.drift_ppm_max=200", "clocks.steps=[{robot=1,at=5,jump=-0.3}]"]
    ).clocks
    models = clock_models(clocks, 10, 0)
    assert all(0 <= m.offset <= 0.1 and abs(m.drift_ppm) <= 200 for m in models)
    assert len({m.offset for m in models}) == 10
    stepped = models[1]
    assert stepped.local(5.0) - stepped.local(4.999999) == pytest.approx(-0.3, abs=1e-5)
    for m in models:
        for t in (0.0, 3.3, 7.7):
            assert m.true_at(m.base(t)) == pytest.approx(t, abs=1e-9)
    clocks = load_scenario(None, ["robots.count=2", "clocks.offsets=[0.5, 0.25]"]).clocks
    assert clock_models(clocks, 2, 0)[1].offset == 0.25
    noisy = ClockModel(jitter=0.001, seed=4)
    reads = np.array([noisy.local(k * 0.01) - k * 0.01 for k in range(5000)])
    assert abs(reads.std() - 0.001) < 0.0001 and noisy.local(1.0) == noisy.local(1.0)


class _Msg:
    def __init__(self, robot: int, seq: int) -> None:
        self.robot, self.seq = robot, seq

    def __repr__(self) -> str:
        return f"{self.robot}:{self.seq}"


def test_the_receiver_layer_delivers_now_holds_late_copies_and_logs_every_decision():
    faults = load_scenario(None, ["faults.delay=constant", "faults.delay_mean=0.1", "faults.scope=robots"]).faults
    layer = ReceiverFaults(FaultModel(faults, seed=1), receiver=0)
    assert layer.receive("state", _Msg(1, 0), t=1.0) == []  # delayed: nothing now
    assert layer.next_due() == pytest.approx(1.1)
    assert layer.release(1.05) == []
    late = layer.release(1.1)
    assert [(m.robot, m.seq) for m in late] == [(1, 0)] and layer.next_due() is None
    decisions = layer.drain()
    assert [(d.sender, d.receiver, d.seq, d.reason, d.delays) for d in decisions] == [(1, 0, 0, "delay", (0.1,))]
    assert layer.drain() == []


def test_the_receiver_layer_passes_what_is_out_of_its_scope():
    layer = ReceiverFaults(
        FaultModel(load_scenario(None, ["faults.loss=bernoulli", "faults.loss_rate=1"]).faults, seed=0), receiver=2
    )
    assert not layer.applies_to("state") and layer.applies_to("flood")
    assert layer.receive("flood", _Msg(1, 0), t=0.0) == []  # lost
    assert layer.drain()[0].lost


def test_the_receiver_layer_radio_loses_colliding_broadcasts_and_says_so():
    faults = load_scenario(None, ["faults.airtime=0.01"]).faults
    layer = ReceiverFaults(FaultModel(faults, seed=0), receiver=0)
    assert layer.receive("flood", _Msg(1, 0), t=1.0) == []  # on the air first
    assert layer.receive("flood", _Msg(2, 0), t=1.005) == []
    assert layer.receive("flood", _Msg(3, 0), t=2.0) == []
    out = []
    while layer.next_due() is not None:
        out += layer.release(layer.next_due())
    assert [(m.robot, m.seq) for m in out] == [(3, 0)]  # 1 and 2 collided, 3 was alone
    reasons = [(d.sender, d.reason) for d in layer.drain()]
    assert reasons.count((1, "collision")) == 1 and reasons.count((2, "collision")) == 1
