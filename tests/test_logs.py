"""The log reader (world/logs.py): its one pass over an MCAP file, damaged files, and the array API.

Real logs come from the session's ``real_run``; logs with content a clean run does not have (fault
batches, process faults, old formats) are written here with the recorder's own writer.
"""

from __future__ import annotations

import base64
import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from protocol.config import load_scenario, scenario_to_json, scenario_to_toml
from protocol.errors import LogReadError
from protocol.keys import Keys
from protocol.recording import RunLogWriter
from protocol.transport import Envelope
from world.analysis.runlog import MAGIC, read_run

START_NS = 1_800_000_000_000_000_000


# ----------------------------------------------------------------------------- helpers shared with other tests


class LogBuilder:
    """A run's log written with the recorder's writer, message by message (for tests)."""

    def __init__(self, path: Path, *, overrides: tuple[str, ...] = ("robots.count=3", "basis.per_side=3")) -> None:
        self.path = path
        self.keys = Keys("synthetic")
        self.stream = path.open("wb")
        self.writer = RunLogWriter(self.stream, self.keys, chunk_size=4096)
        self.scenario = load_scenario(None, list(overrides))
        self.writer.metadata("run", {"run_id": "synthetic", "recorder_start_unix_ns": str(START_NS)})
        self.writer.metadata("scenario", {"toml": scenario_to_toml(self.scenario, with_docs=False),
                                          "json": scenario_to_json(self.scenario)})
        self.seq: Counter = Counter()
        self.publish("control/start", {"start_unix_ns": START_NS, "speedup": 1.0, "run_id": "synthetic"}, t=0.0)

    def publish(self, key: str, obj: dict, *, t: float, latency: float = 0.001, seq: int | None = None) -> None:
        """``obj`` on ``rac/synthetic/<key>``, sent at run time t (s) and received ``latency`` s later."""
        full = f"{self.keys.prefix}/{key}"
        number = self.seq[full] if seq is None else seq
        self.seq[full] = number + 1
        stamp = START_NS + int(round(t * 1e9))
        self.writer.write(Envelope(full, json.dumps(obj).encode(), number, stamp, stamp + int(latency * 1e9)))

    def attach_basis(self, *, cx: list[float], cy: list[float], sigma: float, grid: int = 11) -> None:
        xs = np.linspace(0, 1, grid).tolist()
        basis = {"cx": cx, "cy": cy, "sigma": sigma, "scale": 1 / (2 * np.pi * sigma), "grid_x": xs, "grid_y": xs,
                 "region": [[0, 0], [1, 0], [1, 1], [0, 1]], "a_optimal": [0.5] * (len(cx) * len(cy)),
                 "phi_eps_max": 0.05, "optimal_l2": 0.02, "kmeans_cost": 0.01}
        self.writer.attachment("basis.json", "application/json", json.dumps(basis).encode(), unix_ns=START_NS)

    def close(self, *, finish: bool = True) -> Path:
        if finish:
            self.writer.finish()
        else:
            self.writer.flush()
        self.stream.close()
        return self.path


def library_counts(path: Path) -> tuple[Counter, Counter]:
    """(messages, payload bytes) per topic, read by the mcap library's indexed reader."""
    counts: Counter = Counter()
    sizes: Counter = Counter()
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            counts[channel.topic] += 1
            sizes[channel.topic] += len(message.data)
    return counts, sizes


def stream_count(path: Path) -> int:
    """Messages the mcap library's non-seeking reader recovers from a (possibly cut) file."""
    count = 0
    with path.open("rb") as f:
        try:
            for record in StreamReader(f).records:
                count += isinstance(record, Message)
        except Exception:  # noqa: BLE001 - a cut file ends the library's pass with some error; we count what came
            pass
    return count


def chunk_messages(path: Path, offset: int) -> list[Message]:
    """The messages of the chunk record at ``offset``, by the mcap library."""
    with path.open("rb") as f:
        f.seek(offset)
        record = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
    assert isinstance(record, Chunk)
    return [r for r in breakup_chunk(record) if isinstance(r, Message)]


def chunk_indexes(path: Path) -> list:
    with path.open("rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


@pytest.fixture(scope="session")
def clean_log(real_run) -> Path:
    code, _logs, _pids, mcap, output = real_run
    assert mcap.is_file(), f"the real run wrote no log (exit {code}):\n{output[-2000:]}"
    return mcap


def copy_log(src: Path, tmp_path: Path, name: str = "copy.mcap") -> Path:
    dst = tmp_path / name
    shutil.copyfile(src, dst)
    return dst


# ----------------------------------------------------------------------------- intact real logs


def test_every_record_is_read_once(clean_log):
    run = read_run(clean_log)
    counts, sizes = library_counts(clean_log)
    assert run.damage.ok, run.damage.describe()
    assert Counter(r.topic for r in run.records) == counts
    assert {t: c.bytes for t, c in run.channel_stats().items()} == dict(sizes)
    table = run.messages
    assert table.log_time.shape == (sum(counts.values()),)
    assert int(table.of("/world/truth").sum()) == counts["/world/truth"]
    assert not table.of("/no/such/topic").any()


def test_recounted_sequences_equal_the_recorders(clean_log):
    run = read_run(clean_log)
    recorded = run.recorder_summary
    assert recorded is not None
    mine = run.recount_sequences()
    for key in ("gaps", "total_gaps", "before_join", "duplicates", "reordered"):
        assert mine[key] == recorded[key], key


def test_trajectories_are_the_truths_positions(clean_log):
    run = read_run(clean_log)
    tr = run.trajectories()
    rows = run.json("/world/truth")
    where = {int(k): j for j, k in enumerate(tr.tick)}
    compared = 0
    for row in rows:
        j = where.get(row["tick"])
        if j is None:  # the last sample may come from a tick without observations (the run ended)
            continue
        np.testing.assert_allclose(tr.positions[j], np.array(row["positions"]), atol=1e-12)
        compared += 1
    assert compared >= len(rows) - 1 > 10
    assert tr.positions.shape == (tr.tick.size, run.n, 2)
    np.testing.assert_allclose(tr.t, tr.tick * run.scenario.run.dt, atol=1e-9)


def test_the_basis_rebuilds_the_attached_optimal_reconstruction(clean_log):
    run = read_run(clean_log)
    phi_optimal = run.grid("phi_optimal")
    rebuilt = run.evaluate_basis(np.array(run.basis["a_optimal"]))
    assert rebuilt.shape == phi_optimal.shape == (len(run.basis["grid_y"]), len(run.basis["grid_x"]))
    np.testing.assert_allclose(rebuilt, phi_optimal, rtol=1e-9, atol=1e-12)


def test_final_parameters_are_each_robots_last_state(clean_log):
    run = read_run(clean_log)
    a = run.final_a_hat()
    assert a.shape == (run.n, run.m)
    for i in range(run.n):
        last = json.loads(run.topic(f"/robot/{i}/state")[-1].data)
        np.testing.assert_array_equal(a[i], np.frombuffer(base64.b64decode(last["a_hat"]), "<f8"))
        np.testing.assert_array_equal(run.states(i).a_hat[-1], a[i])
    phi_hat = run.phi_hat(0)
    assert phi_hat.shape == run.grid("phi").shape
    # the estimate is the robot's: its L2 error against phi is what the world measured (to grid accuracy)
    err = np.sqrt(np.mean((phi_hat - run.grid("phi")) ** 2))
    assert err == pytest.approx(run.truth.errors["l2"][-1, 0], rel=0.02)


def test_phases_run_from_partition_to_cover_without_gaps(clean_log):
    run = read_run(clean_log)
    for i in range(run.n):
        intervals = run.phase_intervals(i)
        assert intervals[0][2] == "partition" and intervals[-1][2] == "cover", intervals
        assert [p for _s, _e, p in intervals] == ["partition", "stopped", "wait", "tour", "cover"]
        for (_s0, e0, _p0), (s1, _e1, _p1) in zip(intervals, intervals[1:]):
            assert s1 == e0
        assert all(e >= s for s, e, _p in intervals)
        changes = run.mode_changes(i)
        assert [c.value for c in changes if c.kind == "mode"] == ["explore", "cover"]
        assert all(abs(c.received - c.t) < 1.0 for c in changes)  # recorder clock and ticks agree roughly


def test_a_clean_run_has_no_fault_records(clean_log):
    run = read_run(clean_log)
    assert len(run.fault_table()) == 0
    assert run.process_faults() == []
    assert run.missing() == []


# ----------------------------------------------------------------------------- damaged files


def test_a_truncated_log_reads_back_its_complete_chunks_and_says_so(clean_log, tmp_path):
    chunks = chunk_indexes(clean_log)
    cut_chunk = chunks[len(chunks) * 3 // 5]
    cut = cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2  # in the middle of a chunk
    path = copy_log(clean_log, tmp_path)
    with path.open("r+b") as f:
        f.truncate(cut)
    run = read_run(path)
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    assert run.damage.truncated and not run.damage.ok
    assert run.damage.chunks_read == len(complete)
    assert len(run.records) == stream_count(path) > 0
    assert f"truncated: no footer, {len(complete)} complete chunks read" in run.damage.describe()
    assert "the file ends inside a chunk record" in run.damage.error
    assert run.recorder_summary is None
    missing = run.missing()
    assert any("recorder's summary" in m for m in missing) and any("after the last complete chunk" in m
                                                                   for m in missing)
    # everything read is what the intact file holds, in the same order
    intact = read_run(clean_log).records
    assert intact[:len(run.records)] == run.records


def test_a_corrupted_chunk_is_reported_and_its_messages_are_not_read(clean_log, tmp_path):
    chunks = chunk_indexes(clean_log)
    bad = chunks[len(chunks) // 2]
    lost = chunk_messages(clean_log, bad.chunk_start_offset)
    path = copy_log(clean_log, tmp_path)
    with path.open("r+b") as f:  # flip bytes inside the compressed records (the chunk's tail)
        f.seek(bad.chunk_start_offset + bad.chunk_length - 40)
        data = bytearray(f.read(8))
        f.seek(bad.chunk_start_offset + bad.chunk_length - 40)
        f.write(bytes(b ^ 0x5A for b in data))
    run = read_run(path)
    intact = read_run(clean_log)
    assert not run.damage.ok and not run.damage.truncated
    assert len(run.damage.corrupt_chunks) == 1
    assert f"chunk {chunks.index(bad)} with messages from {bad.message_start_time}" in run.damage.corrupt_chunks[0]
    assert "corrupt chunk skipped" in run.damage.describe()
    assert len(run.records) == len(intact.records) - len(lost)
    with clean_log.open("rb") as f:
        topics = {c.id: c.topic for c in make_reader(f).get_summary().channels.values()}
    lost_keys = {(topics[m.channel_id], m.sequence, m.log_time) for m in lost}
    kept = {(r.topic, r.sequence, r.log_time) for r in run.records}
    assert not lost_keys & kept
    assert kept | lost_keys == {(r.topic, r.sequence, r.log_time) for r in intact.records}
    # the lost messages show up as gaps when the sequences are recounted
    assert run.recount_sequences()["total_gaps"] > intact.recount_sequences()["total_gaps"]


def test_the_crc_is_what_catches_a_corruption_the_decompressor_cannot(tmp_path):
    """An uncompressed chunk with one digit altered parses fine: only its CRC shows the damage."""
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "plain.mcap"
    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.NONE, enable_crcs=True)
        w.start(profile="rac", library="test")
        sid = w.register_schema(name="rac.Truth", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/world/truth", message_encoding="json", schema_id=sid)
        for k in range(3):
            w.add_message(channel_id=cid, log_time=START_NS + k, publish_time=START_NS + k, sequence=k,
                          data=json.dumps({"t": k, "tick": k, "cost": 0.125}).encode())
        w.finish()
    raw = bytearray(path.read_bytes())
    at = raw.index(b"0.125")
    raw[at + 4] = ord("9")  # 0.125 -> 0.129
    path.write_bytes(bytes(raw))
    unchecked = read_run(path, check_crcs=False)
    assert unchecked.damage.ok and unchecked.json("/world/truth")[0]["cost"] == 0.129
    checked = read_run(path)
    assert len(checked.damage.corrupt_chunks) == 1 and "CRC mismatch" in checked.damage.corrupt_chunks[0]
    assert checked.records == []


def test_the_first_chunk_lost_in_a_finished_log_keeps_later_channels(clean_log, tmp_path):
    """Channels are declared in the chunk that first uses them; the summary section repeats them, so a
    lost first chunk loses only its own messages in a finished file."""
    chunks = chunk_indexes(clean_log)
    first = chunks[0]
    lost = chunk_messages(clean_log, first.chunk_start_offset)
    path = copy_log(clean_log, tmp_path)
    with path.open("r+b") as f:
        f.seek(first.chunk_start_offset + first.chunk_length - 20)
        f.write(b"\x00" * 8)
    run = read_run(path)
    assert len(run.damage.corrupt_chunks) == 1
    assert run.damage.unknown_channel_messages == 0
    assert len(run.records) == len(read_run(clean_log).records) - len(lost)


def test_a_corrupted_attachment_is_reported_and_dropped(clean_log, tmp_path):
    with clean_log.open("rb") as f:
        index = next(a for a in make_reader(f).get_summary().attachment_indexes if a.name == "basis.json")
    path = copy_log(clean_log, tmp_path)
    with path.open("r+b") as f:
        f.seek(index.offset + index.length - 30)  # inside the JSON, before the CRC
        byte = f.read(1)
        f.seek(index.offset + index.length - 30)
        f.write(bytes([byte[0] ^ 0x01]))
    run = read_run(path)
    assert run.damage.corrupt_attachments == ["basis.json: CRC mismatch"]
    assert run.basis is None and "phi.npy" in run.attachments
    assert "attachment basis.json" in run.missing()


def test_bad_files_raise_log_read_errors(tmp_path):
    missing = tmp_path / "none.mcap"
    with pytest.raises(LogReadError, match="expected a readable MCAP file, got No such file or directory"):
        read_run(missing)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogReadError, match="got an empty file"):
        read_run(empty)
    text = tmp_path / "text.mcap"
    text.write_text("x, y, value\n")
    with pytest.raises(LogReadError, match="does not start with MCAP's magic bytes"):
        read_run(text)
    magic = tmp_path / "magic.mcap"
    magic.write_bytes(MAGIC[:5])
    with pytest.raises(LogReadError, match="got only 5 bytes of its magic"):
        read_run(magic)
    header_only = tmp_path / "header.mcap"
    header_only.write_bytes(MAGIC + b"\x01" + (200).to_bytes(8, "little") + b"\x00" * 10)
    with pytest.raises(LogReadError, match="no complete record: the file ends inside a header record"):
        read_run(header_only)


# ----------------------------------------------------------------------------- synthetic logs


def test_fault_batches_and_process_faults_become_arrays(tmp_path):
    b = LogBuilder(tmp_path / "faults.mcap")
    b.publish("faults/1", {"receiver": 1, "decisions": [[0.5, "flood", 0, 3, "loss", []],
                                                        [0.6, "state", 2, 4, "deliver", [0.0]],
                                                        [0.7, "flood", 2, 5, "duplicate", [0.0, 0.01]]]}, t=0.5)
    b.publish("faults/0", {"receiver": 0, "decisions": [[1.5, "flood", 1, 7, "partition", []]]}, t=1.5)
    b.publish("faults/2", {"time": 2.0, "kind": "flood", "sender": 0, "receiver": 2, "seq": 9,
                           "decision": "collision"}, t=2.0)
    b.publish("faults/processes", {"kind": "pause", "robot": 2, "t": 3.0, "pid": 1}, t=3.0)
    b.publish("faults/processes", {"kind": "resume", "robot": 2, "t": 4.5, "pid": 1}, t=4.5)
    run = read_run(b.close())
    table = run.fault_table()
    order = np.argsort(table.t)
    assert table.t[order].tolist() == [0.5, 0.6, 0.7, 1.5, 2.0]
    assert table.receiver[order].tolist() == [1, 1, 1, 0, 2]
    assert table.sender[order].tolist() == [0, 2, 2, 1, 0]
    assert table.reason[order].tolist() == ["loss", "deliver", "duplicate", "partition", "collision"]
    assert table.lost[order].tolist() == [True, False, False, True, True]
    assert table.copies[order].tolist() == [0, 1, 2, 0, 0]
    assert [(p.kind, p.robot, p.t) for p in run.process_faults()] == [("pause", 2, 3.0), ("resume", 2, 4.5)]


def test_old_logs_with_parameter_lists_still_decode(tmp_path):
    b = LogBuilder(tmp_path / "old.mcap")
    b.attach_basis(cx=[0.0, 0.5, 1.0], cy=[0.0, 0.5, 1.0], sigma=0.25)
    a = np.linspace(0.1, 0.9, 9)
    b.publish("robot/0/state", {"robot": 0, "seq": 0, "stamp": 0.0, "tick": 0, "position": [0.2, 0.3],
                                "a_hat": a.tolist(), "mode": 0, "phase": "partition", "used": [], "centroid": [0, 0],
                                "lam_max": 1.0, "lam_min": 0.1, "beta_norm": 0.0, "mass": 1.0}, t=0.0)
    run = read_run(b.close())
    np.testing.assert_array_equal(run.states(0).a_hat[0], a)
    np.testing.assert_array_equal(run.final_a_hat()[0], a)
    assert np.isnan(run.final_a_hat()[1]).all()
    basis = run.basis_functions
    xs = np.linspace(0, 1, 11)
    expected = sum(a[j] * np.exp(-((xs[None, :] - basis.centres[j, 0]) ** 2 + (xs[:, None] - basis.centres[j, 1]) ** 2)
                                 / (2 * 0.25 ** 2)) / (2 * np.pi * 0.25) for j in range(9))
    np.testing.assert_allclose(run.phi_hat(0), expected, rtol=1e-12)


def test_a_log_cut_after_a_flush_is_truncated_but_complete(tmp_path):
    b = LogBuilder(tmp_path / "flushed.mcap")
    for k in range(50):
        b.publish("world/truth", {"t": k * 0.5, "tick": 10 * k, "cost": 1.0 / (k + 1)}, t=k * 0.5)
    run = read_run(b.close(finish=False))
    assert run.damage.truncated
    assert run.damage.error.startswith("the file ends at byte")
    assert len(run.topic("/world/truth")) == 50
    np.testing.assert_allclose(run.truth.cost, 1.0 / np.arange(1, 51))
    assert run.run_time(run.topic("/world/truth")[2].log_time) == pytest.approx(1.001)


def test_truth_samples_that_name_fewer_robots_are_padded(tmp_path):
    b = LogBuilder(tmp_path / "short.mcap")  # three robots
    b.publish("world/truth", {"t": 0.0, "tick": 0, "cost": 1.0, "alive": [True, False], "modes": [1],
                              "positions": [[0.1, 0.2]], "centroid_error": [0.5, None]}, t=0.0)
    b.publish("world/truth", {"t": 0.5, "tick": 10, "cost": 0.5}, t=0.5)
    tr = read_run(b.close()).truth
    assert tr.alive.tolist() == [[True, False, True], [True, True, True]]
    assert tr.modes.tolist() == [[1, -1, -1], [-1, -1, -1]]
    np.testing.assert_array_equal(tr.positions[0, 0], [0.1, 0.2])
    assert np.isnan(tr.positions[0, 1:]).all() and np.isnan(tr.centroid_error[0, 1:]).all()
    assert tr.centroid_error[0, 0] == 0.5
