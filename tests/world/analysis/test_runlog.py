"""Reading a log back: the streaming pass over an MCAP file (``protocol.reading``), damaged and foreign
files, and the RunLog built from it.

Logs come from the session's lockstep run written in the recorder's format (``lockstep_log``); one test
reads the real multi-process run's log; logs with content a clean run does not have are written here.
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from protocol.config import load_scenario, scenario_to_json, scenario_to_toml
from protocol.errors import LogReadError
from protocol.log_end import finished_summary, last_log_time
from protocol.reading import MAGIC
from protocol.recording import RunLogWriter
from protocol.records import ErrorSet, FaultBatch, FaultDecision, ProcessFaultMsg, StartMsg, TruthMsg
from protocol.wire import Limits, encode
from world.analysis.runlog import read_run
from world.sim.truth import compute_truth, run_context

START_NS = 1_800_000_000_000_000_000
SYNTHETIC = (
    "robots.count=3",
    "basis.per_side=3",
    "integration.resolution=20",
    "truth.lp_resolution=10",
    "truth.verify_resolution=20",
    "truth.kmeans_restarts=1",
)


# ----------------------------------------------------------------------------- helpers shared with other tests


class LogBuilder:
    """A run's log written with the recorder's writer, record by record (for tests)."""

    def __init__(self, path: Path, *, overrides: tuple[str, ...] = SYNTHETIC, with_context: bool = True) -> None:
        self.path = path
        self.stream = path.open("wb")
        self.scenario = load_scenario(None, list(overrides))
        self.writer = RunLogWriter(self.stream, limits=Limits.of(self.scenario), chunk_size=4096)
        self.writer.metadata("run", {"run_id": "synthetic", "recorder_start_unix_ns": str(START_NS)})
        toml, text = scenario_to_toml(self.scenario, with_docs=False), scenario_to_json(self.scenario)
        if with_context:  # the true field and the basis, as the recorder attaches them
            self.writer.context(toml, text, run_context(compute_truth(self.scenario)), unix_ns=START_NS)
        else:
            self.writer.metadata("scenario", {"toml": toml, "json": text})
        self.seq: Counter = Counter()
        self.add("/control/start", StartMsg(start_unix_ns=START_NS, speedup=1.0, run_id="synthetic"), t=0.0)

    def add(self, topic: str, record, *, t: float, latency: float = 0.001) -> None:
        """``record`` on ``topic``, sent at run time t (s) and received ``latency`` s later."""
        number = self.seq[topic]
        self.seq[topic] = number + 1
        stamp = START_NS + int(round(t * 1e9))
        self.writer.add(topic, record, log_time=stamp + int(latency * 1e9), publish_time=stamp, sequence=number)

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


def copy_log(src: Path, tmp_path: Path, name: str = "copy.mcap") -> Path:
    dst = tmp_path / name
    shutil.copyfile(src, dst)
    return dst


def flip(path: Path, offset: int, count: int = 8) -> None:
    with path.open("r+b") as f:
        f.seek(offset)
        data = bytearray(f.read(count))
        f.seek(offset)
        f.write(bytes(b ^ 0x5A for b in data))


# ----------------------------------------------------------------------------- intact logs


def test_every_message_is_read_once_as_the_library_reads_it(lockstep_log):
    run = read_run(lockstep_log)
    counts, sizes = library_counts(lockstep_log)
    assert run.damage.ok, run.damage.describe()
    assert {t: c.count for t, c in run.channels.items()} == dict(counts)
    assert {t: c.bytes for t, c in run.channels.items()} == dict(sizes)
    assert run.records == sum(counts.values())


@pytest.mark.processes
def test_the_real_runs_log_reads_intact(real_run):
    code, _logs, _pids, mcap, output = real_run
    assert mcap.is_file(), f"the real run wrote no log (exit {code}):\n{output[-2000:]}"
    run = read_run(mcap)
    counts, _ = library_counts(mcap)
    assert run.damage.ok, run.damage.describe()
    assert {t: c.count for t, c in run.channels.items()} == dict(counts)
    assert run.rejected == 0 and not run.damage.undecodable
    recorded = run.recorder_summary
    assert recorded is not None and recorded.status == "finished"
    for key in ("gaps", "total_gaps", "duplicates", "reordered"):
        assert getattr(run.sequences, key) == getattr(recorded.sequences, key), key
    assert finished_summary(mcap)[1] is None


def test_recounted_sequences_equal_the_writers(lockstep_log):
    run = read_run(lockstep_log)
    recorded = run.recorder_summary
    assert recorded is not None and recorded.status == "finished"
    assert run.sequences == recorded.sequences


def test_trajectories_are_the_truths_positions(lockstep_log):
    run = read_run(lockstep_log)
    tr = run.trajectories
    where = {int(k): j for j, k in enumerate(tr.tick)}
    compared = 0
    for k, t in enumerate(run.truth_series.t):
        tick = round(t / run.dt)
        j = where.get(tick)
        if j is None:  # the last sample may come from a tick without observations (the run ended)
            continue
        np.testing.assert_allclose(tr.positions[j], run.truth_series.positions[k], atol=1e-12)
        compared += 1
    assert compared >= len(run.truth_series.t) - 1 > 10
    assert tr.positions.shape == (tr.tick.size, run.n, 2)
    np.testing.assert_allclose(tr.t, tr.tick * run.dt, atol=1e-9)


def test_the_basis_rebuilds_the_attached_optimal_reconstruction(lockstep_log):
    run = read_run(lockstep_log)
    phi_optimal = run.grid("phi_optimal")
    rebuilt = run.evaluate_basis(np.asarray(run.basis.a_optimal))
    assert rebuilt.shape == phi_optimal.shape == (run.basis.grid_y.size, run.basis.grid_x.size)
    np.testing.assert_allclose(rebuilt, phi_optimal, rtol=1e-9, atol=1e-12)


def test_final_parameters_are_each_robots_last_state(lockstep_log):
    run = read_run(lockstep_log)
    a = run.final_a_hat()
    assert a.shape == (run.n, run.m)
    last = {}
    with lockstep_log.open("rb") as f:
        for _s, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic.endswith("/state"):
                last[channel.topic] = json.loads(message.data)["a_hat"]
    for i in range(run.n):
        assert encode(run.final_states[i]).decode().count(last[f"/robot/{i}/state"]) == 1
    phi_hat = run.phi_hat(0)
    assert phi_hat.shape == run.grid("phi").shape
    # the estimate is the robot's: its L2 error against phi is what the world measured (to grid accuracy)
    err = np.sqrt(np.mean((phi_hat - run.grid("phi")) ** 2))
    assert err == pytest.approx(run.truth_series.errors["l2"][-1, 0], rel=0.02)


def test_phases_run_from_partition_to_cover_without_gaps(lockstep_log):
    run = read_run(lockstep_log)
    for i in range(run.n):
        intervals = run.phase_intervals(i)
        assert [p for _s, _e, p in intervals] == ["partition", "stopped", "wait", "tour", "cover"]
        for (_s0, e0, _p0), (s1, _e1, _p1) in zip(intervals, intervals[1:]):
            assert s1 == e0
        assert all(e >= s for s, e, _p in intervals)
        changes = run.mode_changes(i)
        assert [c.value for c in changes if c.kind == "mode"] == ["explore", "cover"]
        assert all(abs(c.received - c.t) < 1e-6 for c in changes)  # lockstep: received when sent


def test_a_clean_run_has_no_fault_records_and_misses_nothing(lockstep_log):
    run = read_run(lockstep_log)
    assert len(run.fault_table) == 0 and run.process_faults == []
    assert run.missing() == []


# ----------------------------------------------------------------------------- damaged files


def test_a_truncated_log_reads_back_its_complete_chunks_and_says_so(lockstep_log, tmp_path):
    chunks = chunk_indexes(lockstep_log)
    cut_chunk = chunks[len(chunks) * 3 // 5]
    cut = cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2  # in the middle of a chunk
    path = copy_log(lockstep_log, tmp_path)
    with path.open("r+b") as f:
        f.truncate(cut)
    run = read_run(path)
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    assert run.damage.truncated and not run.damage.ok
    assert run.damage.chunks_read == len(complete)
    assert run.records == stream_count(path) > 0
    assert f"truncated: no footer, {len(complete)} complete chunks read" in run.damage.describe()
    assert "the file ends inside a chunk record" in run.damage.error
    assert run.recorder_summary is None
    missing = run.missing()
    assert any("recorder's summary" in m for m in missing) and any(
        "after the last complete chunk" in m for m in missing
    )
    assert finished_summary(path)[1].endswith("has no footer: the recorder never finished it")
    assert last_log_time(path) == max(c.last_ns for c in run.channels.values())


def test_a_corrupted_chunk_is_reported_and_its_messages_are_not_read(lockstep_log, tmp_path):
    chunks = chunk_indexes(lockstep_log)
    bad = chunks[len(chunks) // 2]
    lost = chunk_messages(lockstep_log, bad.chunk_start_offset)
    path = copy_log(lockstep_log, tmp_path)
    flip(path, bad.chunk_start_offset + bad.chunk_length - 40)  # inside the compressed records (the chunk's tail)
    run = read_run(path)
    intact = read_run(lockstep_log)
    assert not run.damage.ok and not run.damage.truncated
    assert len(run.damage.corrupt_chunks) == 1
    assert f"chunk {chunks.index(bad)} with messages from {bad.message_start_time}" in run.damage.corrupt_chunks[0]
    assert "corrupt chunk skipped" in run.damage.describe()
    assert run.records == intact.records - len(lost)
    # the lost messages show up as gaps when the sequences are recounted
    assert run.sequences.total_gaps > intact.sequences.total_gaps
    assert any("data section CRC mismatch" in c for c in run.damage.section_crcs)


def test_the_crc_is_what_catches_a_corruption_the_decompressor_cannot(tmp_path):
    """An uncompressed chunk with one digit altered parses fine: only its CRC shows the damage."""
    path = tmp_path / "plain.mcap"
    scenario = load_scenario(None, ["robots.count=3", "basis.per_side=3"])
    with path.open("wb") as f:
        w = RunLogWriter(f, limits=Limits.of(scenario), compression=CompressionType.NONE)
        w.metadata("scenario", {"toml": scenario_to_toml(scenario, with_docs=False), "json": ""})
        for k in range(3):
            w.add(
                "/world/truth", _truth(3, float(k), 0.125), log_time=START_NS + k, publish_time=START_NS + k, sequence=k
            )
        w.finish()
    raw = bytearray(path.read_bytes())
    at = raw.index(b"0.125")
    raw[at + 4] = ord("9")  # 0.125 -> 0.129
    path.write_bytes(bytes(raw))
    unchecked = read_run(path, check_crcs=False)
    assert unchecked.damage.ok and unchecked.truth_series.cost[0] == 0.129
    checked = read_run(path)
    assert len(checked.damage.corrupt_chunks) == 1 and "CRC mismatch" in checked.damage.corrupt_chunks[0]
    assert checked.records == 0


def test_the_first_chunk_lost_in_a_finished_log_keeps_later_channels(lockstep_log, tmp_path):
    """Channels are declared in the chunk that first uses them; the summary section repeats them, so a
    lost first chunk loses only its own messages in a finished file."""
    chunks = chunk_indexes(lockstep_log)
    first = chunks[0]
    lost = chunk_messages(lockstep_log, first.chunk_start_offset)
    path = copy_log(lockstep_log, tmp_path)
    with path.open("r+b") as f:
        f.seek(first.chunk_start_offset + first.chunk_length - 20)
        f.write(b"\x00" * 8)
    run = read_run(path)
    assert len(run.damage.corrupt_chunks) == 1
    assert run.damage.unknown_channel_messages == 0
    assert run.records == read_run(lockstep_log).records - len(lost)


def test_a_corrupted_attachment_is_reported_and_dropped(lockstep_log, tmp_path):
    with lockstep_log.open("rb") as f:
        index = next(a for a in make_reader(f).get_summary().attachment_indexes if a.name == "basis.json")
    path = copy_log(lockstep_log, tmp_path)
    flip(path, index.offset + index.length - 30, 1)  # inside the JSON, before the CRC
    run = read_run(path)
    assert run.damage.corrupt_attachments == ["basis.json: CRC mismatch"]
    assert run.basis is None and "phi" in run.grids
    assert "attachment basis.json" in run.missing()


def test_a_damaged_summary_or_footer_is_seen(lockstep_log, tmp_path):
    """A byte flipped near the end of a finished file is in its index or footer: the summary CRC says so."""
    path = copy_log(lockstep_log, tmp_path)
    size = path.stat().st_size
    flip(path, size - 60, 1)
    run = read_run(path)
    assert not run.damage.ok
    assert "summary section" in run.damage.describe(), run.damage.describe()
    assert "CRC does not match" in (finished_summary(path)[1] or "")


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


def test_an_mcap_file_that_is_not_a_run_log_is_refused(tmp_path):
    foreign = tmp_path / "chatter.mcap"
    with foreign.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="rclpy")
        sid = w.register_schema(name="std_msgs/msg/String", encoding="ros2msg", data=b"string data")
        cid = w.register_channel(topic="/chatter", message_encoding="cdr", schema_id=sid)
        w.add_message(channel_id=cid, log_time=1, publish_time=1, data=b"\x00\x01hello")
        w.finish()
    with pytest.raises(LogReadError, match="expected a rac run log, got an MCAP file of profile 'ros2'"):
        read_run(foreign)
    plain = tmp_path / "no-scenario.mcap"
    with plain.open("wb") as f:
        w = Writer(f)
        w.start(profile="rac", library="someone")
        w.finish()
    with pytest.raises(LogReadError, match="without a readable scenario"):
        read_run(plain)


def test_records_that_do_not_decode_are_counted_per_topic_and_said(tmp_path):
    """A foreign writer's non-objects on our topics: each counted, none read, the reason kept."""
    b = LogBuilder(tmp_path / "foreign.mcap")
    path = b.close()
    with (tmp_path / "mixed.mcap").open("wb") as f:
        w = Writer(f)
        w.start(profile="rac", library="someone")
        with path.open("rb") as src:
            reader = make_reader(src)
            for m in reader.iter_metadata():
                w.add_metadata(m.name, dict(m.metadata))
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        for topic in ("/world/truth", "/robot/1/state", "/world/status", "/control/start"):
            cid = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            for k, payload in enumerate((b"5", b"[1, 2]", b"null", b"[" * 5000, b'{"t": "x"}')):
                w.add_message(
                    channel_id=cid, log_time=START_NS + k, publish_time=START_NS + k, sequence=k, data=payload
                )
        w.finish()
    run = read_run(tmp_path / "mixed.mcap")
    assert run.damage.undecodable == {
        t: 5 for t in ("/world/truth", "/robot/1/state", "/world/status", "/control/start")
    }
    assert "20 records could not be read (topics /control/start (5)" in run.damage.describe()
    assert run.last_truth is None and run.start is None


# ----------------------------------------------------------------------------- synthetic logs


def test_fault_batches_and_process_faults_become_arrays(tmp_path):
    b = LogBuilder(tmp_path / "faults.mcap")
    b.add(
        "/faults/1",
        FaultBatch(
            receiver=1,
            decisions=(
                FaultDecision(0.5, "flood", 0, 1, 3, "loss", ()),
                FaultDecision(0.6, "state", 2, 1, 4, "deliver", (0.0,)),
                FaultDecision(0.7, "flood", 2, 1, 5, "duplicate", (0.0, 0.01)),
            ),
        ),
        t=0.5,
    )
    b.add(
        "/faults/0", FaultBatch(receiver=0, decisions=(FaultDecision(1.5, "flood", 1, 0, 7, "partition", ()),)), t=1.5
    )
    b.add(
        "/faults/2", FaultBatch(receiver=2, decisions=(FaultDecision(2.0, "flood", 0, 2, 9, "collision", ()),)), t=2.0
    )
    b.add("/faults/processes", ProcessFaultMsg(kind="pause", robot=2, t=3.0, pid=1), t=3.0)
    b.add("/faults/processes", ProcessFaultMsg(kind="resume", robot=2, t=4.5, pid=1), t=4.5)
    run = read_run(b.close())
    table = run.fault_table
    order = np.argsort(table.t)
    assert table.t[order].tolist() == [0.5, 0.6, 0.7, 1.5, 2.0]
    assert table.receiver[order].tolist() == [1, 1, 1, 0, 2]
    assert table.sender[order].tolist() == [0, 2, 2, 1, 0]
    assert table.reason[order].tolist() == ["loss", "deliver", "duplicate", "partition", "collision"]
    assert table.lost[order].tolist() == [True, False, False, True, True]
    assert table.copies[order].tolist() == [0, 1, 2, 0, 0]
    assert [(p.kind, p.robot, p.t) for p in run.process_faults] == [("pause", 2, 3.0), ("resume", 2, 4.5)]


def _truth(n: int, t: float, cost: float, *, consensus: float | None = None, alive=None) -> TruthMsg:
    """A ground-truth sample that knows only the cost (and what is given)."""
    nan = np.full(n, np.nan)
    return TruthMsg.of(
        t=t,
        tick=round(t * 20),
        positions=np.full((n, 2), 0.5),
        cost=cost,
        cost_model=None,
        lyapunov=None,
        centroid_error=nan,
        consensus=consensus,
        param_error=nan,
        bound=None,
        min_eig_sum=None,
        errors=ErrorSet(nan, nan, nan, nan),
        modes=np.full(n, -1),
        alive=np.ones(n, bool) if alive is None else np.array(alive),
        converged=False,
        missed_ticks=0,
    )


def test_a_log_cut_after_a_flush_is_truncated_but_complete(tmp_path):
    b = LogBuilder(tmp_path / "flushed.mcap")
    for k in range(50):
        b.add("/world/truth", _truth(3, k * 0.5, 1.0 / (k + 1)), t=k * 0.5)
    run = read_run(b.close(finish=False))
    assert run.damage.truncated
    assert run.damage.error.startswith("the file ends at byte")
    assert run.channels["/world/truth"].count == 50
    np.testing.assert_allclose(run.truth_series.cost, 1.0 / np.arange(1, 51))
    assert run.run_time(run.channels["/world/truth"].first_ns) == pytest.approx(0.001)
