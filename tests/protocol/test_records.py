"""The wire records: round trips, the schemas the log carries, and a WireError (never anything else)
for every kind of bad payload."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agents.gp.records import GPStateMsg, RelayedSamples
from protocol import foxglove
from protocol.errors import WireError
from protocol.keys import TOPICS, decode_topic, schema_name
from protocol.log_records import (
    BasisInfo,
    GridF64,
    RecorderSummary,
    RejectedPayload,
    RunContext,
    SequenceCounts,
)
from protocol.records import (
    CommandMsg,
    CoverageStateMsg,
    ErrorSet,
    FaultBatch,
    FaultDecision,
    FloodMsg,
    ModeEvent,
    Observation,
    PhaseEvent,
    ProcessFaultMsg,
    RejectedEvent,
    RobotEvent,
    RobotStateMsg,
    StartMsg,
    StatusMsg,
    StopMsg,
    TourEvent,
    TruthMsg,
    WorldSummary,
)
from protocol.schema import json_schema
from protocol.wire import Limits, decode, dumps, encode, f64_from_bytes, to_builtins

LIMITS = Limits(n=5, m=4, a_min=1e-3, a_max=1.0, bounds=(0.0, 1.0, 0.0, 1.0))


def state(**changes) -> RobotStateMsg:
    base = dict(
        robot=2,
        seq=7,
        stamp=1.25,
        tick=25,
        position=np.array([0.1, 0.2]),
        a_hat=np.arange(1, 5) / 10,
        mode=1,
        phase="tour",
        used=(1, 3),
        centroid=np.array([0.3, 0.4]),
        lam_max=2.0,
        lam_min=1e-6,
        beta_norm=0.5,
        mass=0.1,
    )
    base.update(changes)
    return RobotStateMsg(**base)


def truth(n: int = 5) -> TruthMsg:
    nan = np.full(n, np.nan)
    return TruthMsg.of(
        t=1.0,
        tick=20,
        positions=np.full((n, 2), 0.5),
        cost=0.01,
        cost_model=None,
        lyapunov=np.nan,
        centroid_error=nan,
        consensus=0.1,
        param_error=np.arange(n) / 10,
        bound=None,
        min_eig_sum=1e-6,
        errors=ErrorSet(linf=nan, l2=nan, linf_opt=nan, l2_opt=nan),
        modes=np.array([-1, 0, 1, 2, 2])[:n],
        alive=np.ones(n, bool),
        converged=False,
        missed_ticks=0,
    )


def _basis() -> BasisInfo:
    return BasisInfo(
        cx=np.array([0.0, 1.0]),
        cy=np.array([0.0, 1.0]),
        sigma=0.25,
        scale=0.6,
        grid_x=np.array([0.25, 0.5, 0.75]),
        grid_y=np.array([0.25, 0.75]),
        region=np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]),
        a_optimal=np.full(4, 0.5),
        phi_eps_max=0.03,
        optimal_l2=0.02,
        kmeans_cost=None,
    )


def plugin_records() -> list:
    """The state records of the algorithms that are not the paper's: the common one, and the GP's."""
    common = dict(robot=2, seq=5, stamp=0.25, tick=5, position=(0.5, 0.25), mode=2, phase="cover", used=(1, 3))
    samples = RelayedSamples(x=(0.1, 0.2), y=(0.3, 0.4), phi=(0.5, 0.25), origin=(2, 4), serial=(0, 7))
    return [
        CoverageStateMsg(**common, centroid=(0.4, 0.3)),
        GPStateMsg(
            **{**common, "mode": 1, "phase": "tour"},
            centroid=(0.4, 0.3),
            target=(0.9, 0.1),
            weights=np.array([0.1, -2.0, 1 / 3]),
            samples=samples,
            held=12,
            max_std=0.2,
        ),  # fmt: skip
        GPStateMsg(
            **common, centroid=(0.4, 0.3), target=(0.4, 0.3), weights=np.zeros(3), samples=RelayedSamples(), held=0
        ),  # fmt: skip
    ]


def every_record() -> list:
    obs = Observation(
        robot=1,
        seq=3,
        stamp=0.15,
        tick=3,
        position=np.array([0.5, 0.25]),
        samples=np.array([[0.45, 0.2, 0.3], [0.5, 0.25, 0.31]]),
        neighbours=(0, 2),
    )
    grid = GridF64.of(np.arange(6.0).reshape(2, 3))
    basis = _basis()
    return [
        obs,
        state(a_hat=np.array([0.1, 1 / 3, 2 / 7, 1e-3])),
        FloodMsg(robot=1, seq=0, stamp=0.5, modes=(0, 1, 2, 0, 1)),
        CommandMsg(robot=4, seq=9, stamp=2.0, tick=40, velocity=np.array([0.2, -0.1])),
        ModeEvent(robot=0, seq=0, stamp=1.0, tick=20, mode="explore", phase="stopped"),
        PhaseEvent(robot=0, seq=1, stamp=2.0, tick=40, phase="tour"),
        TourEvent(
            robot=0,
            seq=2,
            stamp=1.5,
            tick=30,
            waypoints=np.array([[0.1, 0.1], [0.2, 0.1]]),
            centres=(0, 1),
            start=np.array([0.0, 0.1]),
            wait_until=3.5,
            modes=(1, 1, 1, 1, 1),
        ),
        RejectedEvent(robot=3, seq=4, stamp=2.0, key="rac/x/robot/1/state", reason="bad", count=1),
        *plugin_records(),
        truth(),
        StatusMsg(
            status="done",
            t=3.0,
            reason="converged",
            summary=WorldSummary(
                outcome="converged",
                t=3.0,
                ticks=60,
                missed_ticks=0,
                worst_lateness_s=0.0,
                zeroed_commands=0,
                received={"cmd": 3},
                alive=5,
                cost=0.1,
            ),
        ),
        StartMsg(start_unix_ns=1_700_000_000_000_000_000, speedup=1.0, run_id="r"),
        StopMsg(reason="done"),
        FaultBatch(
            receiver=2,
            decisions=(FaultDecision(t=1.0, kind="flood", sender=1, receiver=2, seq=3, reason="loss", delays=()),),
        ),
        ProcessFaultMsg(kind="crash", robot=3, t=4.0, pid=1234),
        RunContext(basis=basis, phi=grid, phi_optimal=grid),
        RejectedPayload(key="rac/x/y", reason="r", payload=b"\x00\xff", seq=None, stamp_ns=5),
        RecorderSummary(
            status="finished", messages=3, bytes=30, rejected=0, per_topic={"/x": 3}, sequences=SequenceCounts()
        ),
        foxglove.log_line(1_700_000_000_000_000_000, "warning", "hello", name="world"),
        foxglove.grid(1, np.ones((2, 3)), origin=(0, 0), cell_size=(0.1, 0.1)),
        foxglove.scene_update(
            1,
            np.array([[0.1, 0.2], [0.3, 0.4]]),
            [0, 2],
            [np.array([[0, 0], [1, 0], [1, 1.0]])],
            [np.array([[0, 0], [0.1, 0.1]])],
            [True, False],
            np.array([[0, 0], [1, 0], [1, 1.0]]),
        ),
    ]


@pytest.mark.parametrize("record", every_record(), ids=lambda r: type(r).__name__)
def test_every_record_round_trips_exactly_and_matches_its_schema(record):
    kind = RobotEvent if type(record).__name__.endswith("Event") else type(record)
    back = decode(kind, encode(record), LIMITS if not isinstance(record, RunContext) else None)
    assert type(back) is type(record)
    assert encode(back) == encode(record)  # floats survive JSON bit for bit; arrays come back exact
    schema = json_schema(kind, schema_name(kind))  # the log's schema says what is sent, under either draft
    for validator in (jsonschema.Draft7Validator, jsonschema.Draft202012Validator):
        validator(schema).validate(json.loads(encode(record)))


def test_parameter_vectors_are_exact_and_unknowns_are_left_out():
    s = state(a_hat=np.array([0.1, 1 / 3, 2 / 7, 1e-3]))
    assert np.array_equal(decode(RobotStateMsg, encode(s), LIMITS).a_hat, s.a_hat)
    assert json.loads(encode(s))["a_hat"] == f64(s.a_hat)  # standard base64 of the little-endian bytes
    wire = json.loads(encode(truth()))
    assert {"lyapunov", "cost_model", "bound"}.isdisjoint(wire) and wire["cost"] == 0.01
    assert [sorted(r) for r in wire["robots"][:2]] == [
        ["alive", "id", "mode", "param_error", "position"],
        ["alive", "id", "mode", "param_error", "position"],
    ]  # centroid_error and the reconstruction errors are unknown
    back = decode(TruthMsg, encode(truth()), LIMITS)
    assert np.isnan(back.centroid_error).all() and back.lyapunov is None
    np.testing.assert_array_equal(back.param_error, np.arange(5) / 10)
    np.testing.assert_array_equal(back.positions, np.full((5, 2), 0.5))
    assert back.modes.tolist() == [-1, 0, 1, 2, 2] and back.alive.all()


def test_points_are_objects_and_samples_are_columns_on_the_wire():
    (obs, *_), wire = every_record(), None
    wire = json.loads(encode(obs))
    assert wire["position"] == {"x": 0.5, "y": 0.25}
    assert wire["samples"] == {"x": [0.45, 0.5], "y": [0.2, 0.25], "phi": [0.3, 0.31]}
    back = decode(Observation, encode(obs), LIMITS)
    assert back.samples.shape == (2, 3)
    np.testing.assert_array_equal(back.samples, obs.samples)
    moved = back.position + 0.1  # what is computed from a record's array is a plain array
    assert type(moved) is np.ndarray and type(back.samples[:, 2] * 2) is np.ndarray


def test_an_explicit_null_is_refused_where_a_value_may_be_left_out():
    wire = json.loads(encode(truth()))
    with pytest.raises(WireError, match="expected `float`, got `null` - at `\\$.lyapunov`"):
        decode(TruthMsg, json.dumps({**wire, "lyapunov": None}).encode(), LIMITS)
    wire["robots"][0]["centroid_error"] = None
    with pytest.raises(WireError, match="got `null` - at `\\$.robots\\[0\\].centroid_error`"):
        decode(TruthMsg, json.dumps(wire).encode(), LIMITS)


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=12))
def test_a_parameter_vector_is_refused_exactly_when_a_value_is_not_finite(floats):
    values = np.array(floats, dtype="<f8")
    raw = values.tobytes()
    if np.isfinite(values).all():
        assert np.array_equal(f64_from_bytes(raw, "x"), values)
    else:
        with pytest.raises(WireError, match="NaN or infinite"):
            f64_from_bytes(raw, "x")


def patched(**changes) -> bytes:
    obj = json.loads(encode(state()))
    obj.update(changes)
    return json.dumps(obj).encode()


def f64(values) -> str:
    import base64

    return base64.b64encode(np.asarray(values, "<f8").tobytes()).decode()


@pytest.mark.parametrize(
    "payload, message",
    [
        (b"\x00\xff garbage", "state: JSON is malformed"),
        (b"5", "expected `object`, got `int`"),
        (b"null", "expected `object`, got `null`"),
        (b"[1, 2, 3]", "expected `object`, got `array`"),
        (b"{}", "object missing required field"),
        (patched(robot=9), "state.robot: expected a robot id in [0, 5), got 9"),
        (patched(robot=-1), "expected `int` >= 0 - at `$.robot`"),
        (patched(robot=True), "expected `int`, got `bool` - at `$.robot`"),
        (patched(robot="2"), "expected `int`, got `str` - at `$.robot`"),
        (patched(seq=1.5), "expected `int`, got `float` - at `$.seq`"),
        (patched(seq=2**60), "expected `int` <= 9007199254740991 - at `$.seq`"),
        (patched(stamp="now"), "expected `float`, got `str` - at `$.stamp`"),
        (patched(position=[0.1, 0.2]), "expected `object`, got `array` - at `$.position`"),
        (patched(position={"x": 0.1}), "object missing required field `y` - at `$.position`"),
        (patched(position={"x": 0.1, "y": 7.0}), "state.position: expected a point in Q's box"),
        (patched(a_hat=[0.1, 0.2, 0.3, 0.4]), "state: expected a base64 string, got `array` - at `$.a_hat`"),
        (patched(a_hat="not base64!"), "state: invalid base64 encoded string - at `$.a_hat`"),
        (patched(a_hat="AAAAAAA="), "state.a_hat: expected a whole number of float64, got 5 bytes"),
        (patched(a_hat=f64(np.full(5, 0.5))), "state.a_hat: expected 4 float64 (32 bytes), got 5"),
        (
            patched(a_hat=f64([0.1, np.nan, 0.2, np.inf])),
            "state.a_hat: expected finite numbers, got 2 NaN or infinite",
        ),
        (patched(a_hat=f64([0.1, 1e308, 0.2, 0.3])), "state.a_hat: expected parameters in [0.001, 1]"),
        (patched(mode=3), "expected `int` <= 2 - at `$.mode`"),
        (patched(phase="dancing"), "invalid enum value 'dancing' - at `$.phase`"),
        (patched(used=[1, 7]), "state.used[1]: expected a robot id in [0, 5), got 7"),
        (patched(used=[1, 1]), "state.used: expected distinct robot ids"),
        (patched(lam_min=0.0), "expected 0 < lam_min <= lam_max"),
        (patched(extra=1), "object contains unknown field `extra`"),
        (patched(stamp=1e300).replace(b"1e+300", b"1e999"), "number out of range - at `$.stamp`"),
        (patched(mass=1e300), "expected `float` <= 1000000000000000.0 - at `$.mass`"),
        (b'{"robot": 1, "seq": 0, "stamp": NaN}', "JSON is malformed"),
        (b"[" * 100_000 + b"]" * 100_000, "exceeds the limit"),
        (b"[" * 3000 + b"]" * 3000, "expected `object`, got `array`"),
        ('{"robot": "\u00b2"}'.encode(), "expected `int`, got `str`"),
    ],
)
def test_bad_state_payloads_are_rejected_with_a_reason(payload, message):
    with pytest.raises(WireError) as info:
        decode(RobotStateMsg, payload, LIMITS)
    assert message in str(info.value)


def test_deep_nesting_inside_an_object_is_a_wire_error_not_a_recursion_error():
    bomb = b'{"robot": 0, "seq": 0, "stamp": 0, "kind": "rejected", "key": ' + b"[" * 20000 + b"]" * 20000 + b"}"
    with pytest.raises(WireError):
        decode(RobotEvent, bomb, Limits(n=5, m=4))
    with pytest.raises(WireError):
        decode(TruthMsg, b'{"t": 0, "robots": ' + b"[" * 200000 + b"}", LIMITS)


def test_a_huge_message_is_rejected_before_parsing():
    huge = b'{"robot": 1, "pad": "' + b"x" * (LIMITS.max_bytes(FloodMsg) + 1) + b'"}'
    with pytest.raises(WireError, match="exceeds the limit"):
        decode(FloodMsg, huge, LIMITS)


def observation(**samples) -> bytes:
    return json.dumps(
        {
            "robot": 1,
            "seq": 0,
            "stamp": 0,
            "tick": 0,
            "position": {"x": 0, "y": 0},
            "samples": samples,
            "neighbours": [],
        }
    ).encode()


@pytest.mark.parametrize(
    "kind, payload, message",
    [
        (FloodMsg, b'{"robot": 0, "seq": 0, "stamp": 0, "modes": [0, 1]}', "flood.modes: expected 5 entries"),
        (FloodMsg, b'{"robot": 0, "seq": 0, "stamp": 0, "modes": [0, 1, 2, 3, 0]}', "expected `int` <= 2"),
        (Observation, observation(x=[], y=[], phi=[]), "1 to 64"),
        (
            Observation,
            observation(x=[0], y=[0], phi=[]),
            "expected columns x, y and phi of one length, got lengths 1, 1, 0",
        ),
        (Observation, observation(x=[0], y=[0], phi=["x"]), "expected `float`, got `str` - at `$.samples.phi[0]`"),
        (Observation, observation(x=[0], y=[0]), "object missing required field `phi` - at `$.samples`"),
        (Observation, observation(x=[[0]], y=[0], phi=[0]), "expected `float`, got `array` - at `$.samples.x[0]`"),
        (RobotEvent, b'{"robot": 0, "seq": 0, "stamp": 0, "kind": "dance"}', "invalid value 'dance' - at `$.kind`"),
        (RobotEvent, b'{"robot": 0, "seq": 0, "stamp": 0, "event": "phase"}', "missing required field `kind`"),
        (StartMsg, b'{"start_unix_ns": 0, "speedup": 1, "run_id": "x"}', "expected `int` >= 1 - at `$.start_unix_ns`"),
        (StartMsg, b'{"start_unix_ns": 5, "speedup": 1000, "run_id": "x"}', "expected `float` <= 100"),
        (StopMsg, b"\x00garbage", "JSON is malformed"),
        (StopMsg, b'{"reason": 5}', "expected `str`, got `int`"),
        (TruthMsg, encode(truth(3)), "truth.robots: expected 5 entries (one per robot), got 3"),
        (
            TruthMsg,
            encode(truth()).replace(b'"id":1', b'"id":4'),
            "truth.robots[1].id: expected 1 (one entry per robot, in id order), got 4",
        ),
        (
            FaultBatch,
            b'{"receiver": 1, "decisions": [{"t": 0.0, "kind": "flood", "sender": 1, "receiver": 2, "seq": 0, '
            b'"reason": "loss", "delays": []}]}',
            "faults.decisions[0].receiver: expected 1, got 2",
        ),
        (
            FaultBatch,
            b'{"receiver": 1, "decisions": [[0.0, "flood", 1, 2, 0, "loss", []]]}',
            "expected `object`, got `array` - at `$.decisions[0]`",
        ),
    ],
)
def test_bad_payloads_of_every_kind(kind, payload, message):
    with pytest.raises(WireError) as info:
        decode(kind, payload, LIMITS)
    assert message in str(info.value)


def test_a_record_refuses_to_be_built_with_a_non_finite_number():
    with pytest.raises(WireError, match="non-finite"):
        state(lam_max=float("nan"))
    with pytest.raises(WireError, match="finite numbers"):
        state(position=np.array([np.inf, 0.0]))
    assert truth().cost_model is None  # where unknown is allowed, it becomes null


def test_a_key_names_the_sender_and_the_record_must_agree():
    payload = encode(state(robot=2))
    assert decode_topic("/robot/2/state", payload, LIMITS).robot == 2
    with pytest.raises(WireError, match="claims robot 2"):
        decode_topic("/robot/3/state", payload, LIMITS)
    with pytest.raises(WireError, match="not a topic"):
        decode_topic("/robot/\u00b2/state", payload, LIMITS)


def test_the_strict_json_helper_writes_nan_as_null():
    assert json.loads(dumps({"a": float("nan"), "b": np.float64(1.5), "c": np.arange(2), "d": np.int64(3)})) == {
        "a": None,
        "b": 1.5,
        "c": [0, 1],
        "d": 3,
    }
    assert to_builtins(StopMsg(reason="x")) == {"reason": "x"}


KINDS = [kind for kind in {t.kind for t in TOPICS}]
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5),
    max_leaves=30,
)


@given(kind=st.sampled_from(KINDS), value=json_values)
def test_any_json_is_a_record_or_a_wire_error(kind, value):
    payload = json.dumps(value, allow_nan=True).encode()
    try:
        decode(kind, payload, LIMITS)
    except WireError:
        pass


@given(kind=st.sampled_from(KINDS), payload=st.binary(max_size=300))
def test_any_bytes_are_a_record_or_a_wire_error(kind, payload):
    try:
        decode(kind, payload, LIMITS)
    except WireError:
        pass


@given(record=st.sampled_from(every_record()), cut=st.integers(0, 400), flip=st.integers(0, 255))
def test_a_damaged_record_is_a_record_or_a_wire_error(record, cut, flip):
    kind = RobotEvent if type(record).__name__.endswith("Event") else type(record)
    data = bytearray(encode(record))
    data[cut % len(data)] ^= flip
    try:
        decode(kind, bytes(data), LIMITS)
    except WireError:
        pass


_coordinate = st.sampled_from([0.0, 0.5, 1.0, 1.0 + 1e-7, -1e-7, 1.1, -3.0, float("nan")])


@given(st.lists(st.tuples(_coordinate, _coordinate), max_size=40))
def test_points_outside_the_box_are_refused_and_unknown_ones_are_not(rows):
    """The first known point outside is refused, whatever unknown points come before it."""
    ps = np.array(rows, dtype=float).reshape(-1, 2)
    box = Limits(n=2, m=1, bounds=(0.0, 1.0, 0.0, 1.0))
    outside = [
        k
        for k, (x, y) in enumerate(rows)
        if not (np.isnan(x) or np.isnan(y)) and not (-1e-6 <= x <= 1 + 1e-6 and -1e-6 <= y <= 1 + 1e-6)
    ]
    if outside:
        with pytest.raises(WireError, match=rf"^p\[{outside[0]}\]: expected a point in Q's box"):
            box.points(ps, "p")
    else:
        box.points(ps, "p")


@pytest.mark.parametrize("inside", [1, 40])
def test_an_unknown_point_does_not_hide_a_known_one_outside_the_box(inside):
    ps = np.array([(np.nan, 5.0)] + [(0.5, 0.5)] * inside + [(7.0, 0.5)])
    with pytest.raises(WireError, match=rf"^p\[{inside + 1}\]: expected a point in Q's box"):
        Limits(n=2, m=1, bounds=(0.0, 1.0, 0.0, 1.0)).points(ps, "p")
