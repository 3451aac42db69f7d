"""The lean records the log tools read robot states, observations and commands into
(``world.analysis.lean``): the same fields as the full records, as strict for every field kept, and a
read of a log with them the same as a strict read but for the two fields skipped."""

from __future__ import annotations

import dataclasses
import json

import msgspec
import numpy as np
import pytest
from test_runlog import LogBuilder

from protocol.errors import WireError
from protocol.reading import scan_log
from protocol.records import CommandMsg, Observation, RobotStateMsg
from protocol.wire import Limits, decode, encode
from world.analysis.lean import LEAN, decode_lean
from world.analysis.runlog import read_run

LIMITS = Limits(n=4, m=36, a_min=1e-3, a_max=1.0, bounds=(0.0, 1.0, 0.0, 1.0))
KINDS = {"state": RobotStateMsg, "obs": Observation, "cmd": CommandMsg}


@pytest.fixture(scope="module")
def payloads(lockstep_log) -> dict[str, list[bytes]]:
    """The lockstep log's state, observation and command payloads, as stored."""
    out: dict[str, list[bytes]] = {name: [] for name in KINDS}

    def take(message, _log) -> None:
        kind = "obs" if message.topic.startswith("/world/obs/") else message.topic.rsplit("/", 1)[-1]
        if kind in out:
            out[kind].append(message.data)

    scan_log(lockstep_log, take)
    return out


def test_a_lean_record_has_the_full_records_fields_and_only_its_skipped_ones_are_raw():
    for kind, lean in LEAN.items():
        struct = lean.decoder.type
        assert struct.__struct_fields__ == kind.__struct_fields__
        raw = {
            name for name, tp in zip(struct.__struct_fields__, msgspec.structs.fields(struct)) if tp.type is msgspec.Raw
        }
        assert raw == set(lean.skipped)


def test_lean_and_full_decoding_agree_on_every_record_of_a_run(payloads):
    for name, kind in KINDS.items():
        assert payloads[name], name
        for data in payloads[name]:
            full, lean = decode(kind, data, LIMITS), decode_lean(kind, data, LIMITS)
            for field in kind.__struct_fields__:
                if field in LEAN[kind].skipped:
                    continue
                want, got = getattr(full, field), getattr(lean, field)
                assert np.array_equal(np.asarray(want), np.asarray(got)), (name, field)


def _mutated(payload: bytes, **changes) -> bytes:
    obj = json.loads(payload)
    for key, value in changes.items():
        if value is KeyError:
            del obj[key]
        else:
            obj[key] = value
    return json.dumps(obj).encode()


BAD_KEPT = {  # damage in a field the tools read: both decoders refuse it
    "state": [
        dict(robot=7),
        dict(position=[2.0, 0.5]),
        dict(position=[0.5]),
        dict(centroid="x"),
        dict(used=[1, 1]),
        dict(used=[9]),
        dict(lam_min=0.0),
        dict(lam_max=1e-9),
        dict(mode=3),
        dict(phase="dance"),
        dict(tick=-1),
        dict(stamp=1e10),
        dict(mass=-1.0),
        dict(pad=1),
        dict(tick=KeyError),
        dict(position=[1e400, 0.5]),
    ],
    "obs": [
        dict(robot=4),
        dict(position=[0.5, -3.0]),
        dict(neighbours=[2, 2]),
        dict(neighbours=[0, 5]),
        dict(tick=-1),
        dict(neighbours=KeyError),
        dict(extra=None),
    ],
    "cmd": [dict(robot=-1), dict(velocity=[1e7, 0.0]), dict(velocity=KeyError), dict(seq="3")],
}
BAD_SKIPPED = {  # damage in a field no tool reads: only the full decoder refuses it (the lean one asks for JSON)
    "state": [dict(a_hat="not base64"), dict(a_hat="AAAA"), dict(a_hat=[1, 2])],
    "obs": [dict(samples=[]), dict(samples=[[0.5, 0.5]]), dict(samples="x")],
}


@pytest.mark.parametrize("name", list(KINDS))
def test_damage_in_a_kept_field_is_refused_by_both(payloads, name):
    kind, good = KINDS[name], payloads[name][-1]
    for changes in BAD_KEPT[name]:
        bad = _mutated(good, **changes)
        with pytest.raises(WireError):
            decode(kind, bad, LIMITS)
        with pytest.raises(WireError):
            decode_lean(kind, bad, LIMITS)


@pytest.mark.parametrize("name", ["state", "obs"])
def test_damage_in_a_skipped_field_is_refused_by_the_full_decoder_only(payloads, name):
    kind, good = KINDS[name], payloads[name][-1]
    for changes in BAD_SKIPPED[name]:
        bad = _mutated(good, **changes)
        with pytest.raises(WireError):
            decode(kind, bad, LIMITS)
        decode_lean(kind, bad, LIMITS)
    skipped = LEAN[kind].skipped[0]
    for bad in (
        _mutated(good, **{skipped: KeyError}),
        good.replace(f'"{skipped}":'.encode(), b'"x":', 1),
        good[:-1] + b', "x": }',
    ):
        with pytest.raises(WireError):  # a skipped field must still be there, and be JSON
            decode_lean(kind, bad, LIMITS)


@pytest.mark.parametrize(
    "payload", [b"5", b"null", b"[1, 2]", b'"x"', b"true", b"{}", b"[" * 10000, b"\xff\xfe", b'{"t": NaN}', b""]
)
def test_non_objects_are_refused_leanly_too(payload):
    for kind in KINDS.values():
        with pytest.raises(WireError):
            decode_lean(kind, payload, LIMITS)


def test_a_lean_read_equals_a_strict_read(lockstep_log):
    lean, strict = read_run(lockstep_log), read_run(lockstep_log, strict=True)
    assert lean.damage.ok and strict.damage.ok and lean.records == strict.records
    for name in ("state_table", "truth_series", "trajectories", "flood_table", "fault_table", "command_table"):
        a, b = getattr(lean, name), getattr(strict, name)
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            for key in x if isinstance(x, dict) else [None]:
                u, v = (x[key], y[key]) if key is not None else (x, y)
                assert np.array_equal(u, v, equal_nan=u.dtype.kind == "f"), (name, f.name, key)
    assert [encode(s) for s in lean.final_states] == [encode(s) for s in strict.final_states]
    assert [encode(s) for s in lean.first_states] == [encode(s) for s in strict.first_states]
    assert lean.neighbour_check.checked == strict.neighbour_check.checked > 0


def _state(robot: int, seq: int, m: int) -> RobotStateMsg:
    return RobotStateMsg(
        robot=robot,
        seq=seq,
        stamp=0.05 * seq,
        tick=seq,
        position=(0.5, 0.5),
        a_hat=np.full(m, 0.5),
        mode=0,
        phase="partition",
        used=(),
        centroid=(0.5, 0.5),
        lam_max=1.0,
        lam_min=1e-6,
        beta_norm=0.0,
        mass=1.0,
    )


def test_a_damaged_a_hat_counts_in_a_strict_read_and_in_a_lean_one_only_where_it_is_read(tmp_path):
    """Robot 0's middle state and robot 1's last carry an a_hat that is not base64. A strict read counts
    both and keeps robot 1's previous state as its last; a lean read reads the middle one's other
    fields, and counts robot 1's last when it decodes it whole for ``final_states``."""
    b = LogBuilder(tmp_path / "a_hat.mcap")
    m = b.scenario.basis.per_side**2
    for seq in range(3):
        for robot in (0, 1):
            payload = encode(_state(robot, seq, m))
            if (robot, seq) in ((0, 1), (1, 2)):
                payload = _mutated(payload, a_hat="not base64!")
            b.writer._add(
                f"/robot/{robot}/state",
                RobotStateMsg,
                payload,
                log_time=10**18 + seq,
                publish_time=10**18 + seq,
                sequence=seq,
            )
    path = b.close()
    strict, lean = read_run(path, strict=True), read_run(path)
    assert strict.damage.undecodable == {"/robot/0/state": 1, "/robot/1/state": 1}
    assert strict.final_states[1].seq == 1 and strict.state_table.robot.size == 4
    assert lean.damage.undecodable == {"/robot/1/state": 1}
    assert lean.final_states[1] is None and lean.final_states[0].seq == 2 and lean.state_table.robot.size == 6
