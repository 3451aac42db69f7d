"""The wire codec: round trips, and a clear WireError for every kind of bad payload."""

from __future__ import annotations

import json

import numpy as np
import pytest

from protocol.errors import WireError
from protocol.messages import CommandMsg, EventMsg, FloodMsg, Limits, Observation, RobotStateMsg, encode_f64

LIMITS = Limits(n=5, m=4)


def state(**changes) -> RobotStateMsg:
    base = dict(robot=2, seq=7, stamp=1.25, tick=25, position=np.array([0.1, 0.2]), a_hat=np.arange(4.0) / 10,
                mode=1, phase="tour", used=(1, 3), centroid=np.array([0.3, 0.4]), lam_max=2.0, lam_min=1e-6,
                beta_norm=0.5, mass=0.1)
    base.update(changes)
    return RobotStateMsg(**base)


def test_every_message_round_trips_exactly():
    obs = Observation(robot=1, seq=3, stamp=0.15, tick=3, position=np.array([0.5, 0.25]),
                      samples=np.array([[0.45, 0.2, 0.3], [0.5, 0.25, 0.31]]), neighbours=(0, 2))
    back = Observation.decode(obs.encode(), LIMITS)
    assert np.array_equal(back.samples, obs.samples) and back.neighbours == (0, 2)
    s = state(a_hat=np.array([0.1, 1 / 3, 2 / 7, 1e-300]))
    back = RobotStateMsg.decode(s.encode(), LIMITS)
    assert np.array_equal(back.a_hat, s.a_hat)  # floats survive JSON bit for bit
    assert back.used == (1, 3) and back.phase == "tour"
    assert FloodMsg.decode(FloodMsg(1, 0, 0.5, (0, 1, 2, 0, 1)).encode(), LIMITS).modes == (0, 1, 2, 0, 1)
    cmd = CommandMsg.decode(CommandMsg(4, 9, 2.0, 40, np.array([0.2, -0.1])).encode(), LIMITS)
    assert cmd.velocity.tolist() == [0.2, -0.1]
    ev = EventMsg.decode(EventMsg(0, 0, 1.0, "tour", {"centres": [1, 2]}).encode(), LIMITS)
    assert ev.data == {"centres": [1, 2]}


def patched(**changes) -> bytes:
    obj = json.loads(state().encode())
    obj.update(changes)
    return json.dumps(obj).encode()


@pytest.mark.parametrize("payload, message", [
    (b"\x00\xff garbage", "not valid JSON"),
    (b"[1, 2, 3]", "expected a JSON object, got list"),
    (b"{}", "state.robot: missing"),
    (patched(robot=9), "state.robot: expected an integer in [0, 4], got 9"),
    (patched(robot=-1), "state.robot: expected an integer in [0, 4], got -1"),
    (patched(robot=True), "state.robot: expected an integer, got bool"),
    (patched(robot="2"), "state.robot: expected an integer, got str"),
    (patched(seq=1.5), "state.seq: expected an integer, got float"),
    (patched(stamp="now"), "state.stamp: expected a number, got str"),
    (patched(position=[0.1]), "state.position: expected a list of 2 numbers, got a list of 1"),
    (patched(a_hat=[0.1, 0.2, 0.3, 0.4]), "state.a_hat: expected a base64 string of 4 float64, got list"),
    (patched(a_hat="not base64!"), "state.a_hat: not valid base64"),
    (patched(a_hat=encode_f64(np.zeros(5))), "state.a_hat: expected 4 float64 (32 bytes), got 40 bytes"),
    (patched(a_hat=encode_f64(np.array([0.1, np.nan, 0.2, np.inf]))),
     "state.a_hat: expected finite numbers, got 2 NaN or infinite"),
    (patched(mode=3), "state.mode: expected an integer in [0, 2], got 3"),
    (patched(phase="dancing"), "state.phase: expected one of partition, stopped, wait, tour, cover"),
    (patched(used=[1, 7]), "state.used[1]: expected a robot id in [0, 5), got 7"),
    (b'{"robot": 1, "seq": 0, "stamp": NaN}', "state.stamp: expected a finite number, got nan"),
    (b'{"robot": 1, "seq": 0, "stamp": 1e999}', "state.stamp: expected a finite number, got inf"),
    (b"[" * 100_000 + b"]" * 100_000, "exceeds the limit"),
])
def test_bad_state_payloads_are_rejected_with_a_reason(payload, message):
    with pytest.raises(WireError) as info:
        RobotStateMsg.decode(payload, LIMITS)
    assert message in str(info.value)


def test_deep_nesting_is_rejected():
    limits = Limits(n=50, m=225)
    deep = b"[" * 5000 + b"]" * 5000
    assert len(deep) < limits.max_bytes
    with pytest.raises(WireError, match="nested too deeply"):
        RobotStateMsg.decode(deep, limits)


def test_nan_in_a_list_is_rejected():
    payload = state().encode().replace(b'"position":[0.1', b'"position":[NaN')
    with pytest.raises(WireError, match=r"state.position\[0\]: expected a finite number"):
        RobotStateMsg.decode(payload, LIMITS)


def test_a_huge_message_is_rejected_before_parsing():
    huge = b'{"robot": 1, "pad": "' + b"x" * (LIMITS.max_bytes + 1) + b'"}'
    with pytest.raises(WireError, match="exceeds the limit"):
        FloodMsg.decode(huge, LIMITS)


@pytest.mark.parametrize("payload, message", [
    (b'{"robot": 0, "seq": 0, "stamp": 0, "modes": [0, 1]}', "flood.modes: expected a list of 5 modes"),
    (b'{"robot": 0, "seq": 0, "stamp": 0, "modes": [0, 1, 2, 3, 0]}', "flood.m: expected an integer in [0, 2]"),
])
def test_bad_flood_payloads(payload, message):
    with pytest.raises(WireError) as info:
        FloodMsg.decode(payload, LIMITS)
    assert message in str(info.value)


def test_bad_observation_samples():
    good = json.loads(Observation(robot=1, seq=0, stamp=0.0, tick=0, position=np.zeros(2),
                                  samples=np.zeros((1, 3)), neighbours=()).encode())
    for samples, message in (([], "1 to 64"), ([[0, 0]], "expected a list of 3 numbers"),
                             ([[0, 0, "x"]], "expected a number")):
        bad = dict(good, samples=samples)
        with pytest.raises(WireError, match=message):
            Observation.decode(json.dumps(bad).encode(), LIMITS)


def test_event_data_must_be_an_object():
    with pytest.raises(WireError, match="event.data: expected a JSON object"):
        EventMsg.decode(b'{"robot": 0, "seq": 0, "stamp": 0, "event": "x", "data": 3}', LIMITS)


def test_sending_a_non_finite_number_is_refused():
    with pytest.raises(WireError, match="non-finite"):
        state(lam_max=float("nan")).encode()
