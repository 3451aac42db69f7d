"""Integration: real processes (router, world, recorder, robots) on loopback, and the MCAP log they leave.

Every process is reaped by pid, also when a test fails. Waiting is on messages with timeouts.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REAL_RUN
from mcap.reader import make_reader
from procs import Spawned, Watcher, alive, pids_of, router

from protocol.config import load_scenario
from world.sim.lockstep import run_lockstep, summary
from world.sim.truth import compute_truth

RUN = REAL_RUN


def rac_run(spawned: Spawned, tmp: Path, run_id: str, *extra: str, endpoint: str | None = None) -> subprocess.Popen:
    args = ["-m", "world.cli", "run", "--logs", str(tmp), "--run-id", run_id]
    for override in [*RUN, *extra]:
        args += ["-s", override]
    if endpoint:
        args += ["-s", f"network.connect='{endpoint}'"]
    return spawned.start(args, log=tmp / f"{run_id}.launcher.log")


def read(path: Path):
    with path.open("rb") as f:
        reader = make_reader(f)
        summary_ = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
        messages = [(ch.topic, msg, json.loads(msg.data)) for _, ch, msg in reader.iter_messages(log_time_order=False)]
    return summary_, meta, attachments, messages


@pytest.fixture(scope="module")
def clean_run(real_run):
    """The session's small real run of 4 robot processes, read back."""
    code, tmp, pids, path, out = real_run
    return code, tmp, pids, read(path), out


def test_the_run_converges_and_no_process_outlives_it(clean_run):
    code, tmp, pids, _, out = clean_run
    assert code == 0, out
    assert set(pids) == {"launcher", "router", "world", "recorder", "robot0", "robot1", "robot2", "robot3"}
    assert not [name for name, pid in pids.items() if alive(pid)]
    assert "converged after" in out and "0 sequence gaps" in out


def test_the_log_has_a_channel_per_key_with_counts_that_add_up(clean_run):
    _, _, _, (s, meta, attachments, messages), _ = clean_run
    topics = {c.topic for c in s.channels.values()}
    for i in range(4):
        assert {f"/robot/{i}/state", f"/robot/{i}/cmd", f"/robot/{i}/flood", f"/robot/{i}/event",
                f"/world/obs/{i}"} <= topics
    assert {"/world/truth", "/world/status", "/viz/scene", "/viz/phi", "/viz/phi_hat", "/control/start",
            "/control/stop"} <= topics
    schemas = {c.topic: s.schemas[c.schema_id].name for c in s.channels.values()}
    assert schemas["/viz/scene"] == "foxglove.SceneUpdate" and schemas["/viz/phi"] == "foxglove.Grid"
    assert schemas["/robot/0/state"] == "rac.RobotState"
    counts = {c.topic: s.statistics.channel_message_counts[c.id] for c in s.channels.values()}
    assert sum(counts.values()) == len(messages) == s.statistics.message_count
    ticks = counts["/world/obs/0"]
    for i in range(4):  # one observation per tick, one state and one command per observation
        assert counts[f"/world/obs/{i}"] == counts[f"/robot/{i}/state"] == counts[f"/robot/{i}/cmd"] == ticks
    recorder = json.loads(meta["recorder"]["summary"])
    assert recorder["total_gaps"] == 0 and recorder["rejected"] == 0
    assert recorder["messages"] == len(messages)


def test_times_and_sequences_follow_the_format(clean_run):
    _, _, _, (s, meta, _, messages), _ = clean_run
    start_ns = next(obj["start_unix_ns"] for topic, _, obj in messages if topic == "/control/start")
    now = time.time_ns()
    last: dict[str, int] = {}
    for topic, msg, obj in messages:
        assert now - 3600e9 < msg.log_time < now  # receive time, Unix ns
        if topic.startswith("/robot/") and topic.endswith("/state"):
            # publish_time is the robot's own clock: run start + its reading in seconds
            assert msg.publish_time == start_ns + round(obj["stamp"] * 1e9)
            assert msg.sequence == obj["seq"]
            assert msg.sequence == last.get(topic, -1) + 1
            last[topic] = msg.sequence
    assert set(last) == {f"/robot/{i}/state" for i in range(4)}


def test_scenario_metadata_and_truth_attachments(clean_run):
    import tomllib

    from protocol.config import scenario_from_dict
    _, _, _, (_, meta, attachments, _), _ = clean_run
    scenario = scenario_from_dict(tomllib.loads(meta["scenario"]["toml"]))
    assert scenario.robots.count == 4 and isinstance(scenario.estimator.phi_eps_max, float)
    assert meta["run"]["run_id"] == "clean"
    import io
    phi = np.load(io.BytesIO(attachments["phi.npy"]))
    assert phi.shape == (60, 60) and phi.max() == pytest.approx(1.0, abs=0.02)
    basis = json.loads(attachments["basis.json"])
    assert len(basis["cx"]) == 6 and basis["phi_eps_max"] == scenario.estimator.phi_eps_max


def test_no_robot_used_or_heard_a_non_neighbour(clean_run):
    _, tmp, _, (_, _, _, messages), _ = clean_run
    neighbours = {(obj["robot"], obj["tick"]): set(obj["neighbours"]) for topic, _, obj in messages
                  if topic.startswith("/world/obs/")}
    checked = 0
    for topic, _, obj in messages:
        if topic.endswith("/state"):
            assert set(obj["used"]) <= neighbours[(obj["robot"], obj["tick"])], obj
            checked += 1
    assert checked > 100
    # what reached a robot from a non-neighbour (a sample just after unsubscribing) was dropped, not used
    for log in (tmp / "clean.d").glob("robot*.log"):
        stopped = [line for line in log.read_text().splitlines() if "stopped:" in line]
        assert stopped, log


def test_fidelity_with_the_lockstep_runner(clean_run):
    """Same seed, no faults: final true cost within 2% and reconstruction L2 within 5% of lockstep."""
    _, _, _, (_, _, _, messages), _ = clean_run
    final = [obj for topic, _, obj in messages if topic == "/world/truth"][-1]
    scenario = load_scenario(None, RUN)
    truth = compute_truth(scenario)
    lock = summary(run_lockstep(scenario, truth), truth)
    l2 = float(np.mean([e for e in final["errors"]["l2"] if e is not None]))
    assert final["cost"] == pytest.approx(lock["cost"], rel=0.02)
    assert l2 == pytest.approx(lock["l2"], rel=0.05)


def test_a_killed_robot_leaves_a_run_that_finishes_and_the_others_re_cover(tmp_path):
    spawned = Spawned()
    try:
        with router(spawned, tmp_path) as endpoint:
            launcher = rac_run(spawned, tmp_path, "kill", "run.stop_on_convergence=false", endpoint=endpoint)
            watch = Watcher(endpoint, "kill")
            try:
                watch.wait_for(watch.keys.world("truth"), lambda o: o["t"] >= 6.0, timeout=120)
                victim = pids_of(tmp_path / "kill.d")["robot2"]
                os.kill(victim, signal.SIGKILL)
                dropped = watch.wait_for(watch.keys.world("truth"), lambda o: not o["alive"][2], timeout=30)
                assert dropped["t"] < 9.0  # liveliness noticed it within the lease
            finally:
                watch.close()
            code = launcher.wait(timeout=240)
    finally:
        spawned.reap()
    assert code in (0, 3)  # finished: converged, or at the time limit
    _, _, _, messages = read(tmp_path / "kill.mcap")
    final = [obj for topic, _, obj in messages if topic == "/world/truth"][-1]
    assert final["alive"] == [True, True, False, True]
    errors = [e for i, e in enumerate(final["centroid_error"]) if i != 2]
    assert max(errors) < 0.01  # the three survivors sit at their centroids of the re-partitioned Q
    logs = [obj["message"] for topic, _, obj in messages if topic == "/world/log"]
    assert any("robot 2's process is gone" in m for m in logs)


def test_hostile_payloads_are_counted_and_change_nothing(tmp_path):
    from protocol.keys import Keys
    from protocol.zenoh_transport import ZenohTransport

    keys = Keys("hostile")
    spawned = Spawned()
    try:
        with router(spawned, tmp_path) as endpoint:
            launcher = rac_run(spawned, tmp_path, "hostile", endpoint=endpoint)
            watch = Watcher(endpoint, "hostile")
            attacker = ZenohTransport(endpoint)
            try:
                watch.wait_for(watch.keys.world("truth"), lambda o: o["t"] >= 3.0, timeout=120)
                bad = [
                    (keys.robot(1, "state"), b"\x00\xffgarbage"),
                    (keys.robot(1, "state"), b'{"robot": "one"}'),
                    (keys.robot(0, "cmd"), b'{"robot": 0, "seq": 999, "stamp": 1, "tick": 1, "velocity": [NaN, 0]}'),
                    (keys.robot(0, "cmd"), json.dumps({"robot": 3, "seq": 999, "stamp": 1, "tick": 1,
                                                       "velocity": [5.0, 5.0]}).encode()),
                    (keys.robot(99, "cmd"), json.dumps({"robot": 99, "seq": 0, "stamp": 1, "tick": 1,
                                                        "velocity": [1.0, 1.0]}).encode()),
                    (keys.robot(2, "flood"), b"[" * 300_000),
                    (keys.robot(3, "state"), b'{"robot": 3, "seq": 1, "stamp": 1, "tick": 1}'),
                ]
                for k, (key, payload) in enumerate(bad):
                    attacker.publish(key, payload, seq=10_000 + k, stamp_ns=1)
                attacker.session.put(keys.robot(1, "event"), b'{"hostile": true}')  # no header at all
                watch.wait_for(keys.robot(1, "event"), lambda o: o.get("hostile") is True, timeout=30)
            finally:
                attacker.close()
                watch.close()
            code = launcher.wait(timeout=240)
    finally:
        spawned.reap()
    assert code == 0
    _, meta, _, messages = read(tmp_path / "hostile.mcap")
    rejected = [obj for topic, _, obj in messages if topic == "/_recorder/rejected"]
    assert {r["reason"] for r in rejected} >= {"payload is not JSON", "no valid header (sequence number and stamp)"}
    world_log = " ".join(obj["message"] for topic, _, obj in messages if topic == "/world/log")
    assert "expected a finite number" in world_log and "claims to be robot 3" in world_log
    assert "unknown robot id" in world_log
    events = [obj for topic, _, obj in messages if topic.endswith("/event") and obj["event"] == "rejected"]
    assert any("not valid JSON" in e["data"]["reason"] for e in events)
    final = [obj for topic, _, obj in messages if topic == "/world/truth"][-1]
    scenario = load_scenario(None, RUN)
    truth = compute_truth(scenario)
    lock = summary(run_lockstep(scenario, truth), truth)
    assert final["cost"] == pytest.approx(lock["cost"], rel=0.02)  # the result did not change


def complete_messages(path: Path) -> list:
    """Messages of the complete chunks of a possibly truncated file (a non-seeking read to the cut)."""
    from mcap.exceptions import McapError
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    out = []
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Message):
                    out.append(record)
        except (McapError, EOFError):
            pass
    return out


def test_a_sigkilled_recorder_leaves_readable_complete_chunks(tmp_path):
    from protocol.keys import Keys
    from protocol.zenoh_transport import ZenohTransport

    keys = Keys("rec")
    spawned = Spawned()
    path = tmp_path / "rec.mcap"
    try:
        with router(spawned, tmp_path) as endpoint:
            source = ZenohTransport(endpoint)
            world_token = source.declare_token(keys.alive("world"))
            served = source.serve(keys.scenario, lambda: (b'[robots]\ncount = 4\n[basis]\nper_side = 6\n'
                                                           b'[integration]\nresolution = 60\n'
                                                           b'[estimator]\nphi_eps_max = 0.05\n', 0, 1))
            rec = spawned.start(["-m", "world.nodes.recorder", "--connect", endpoint, "--run-id", "rec",
                                 "--out", str(path), "--flush", "0.2"], log=tmp_path / "rec.log")
            watch = Watcher(endpoint, "rec")
            ready = __import__("threading").Event()
            token_watch = source.watch_tokens(keys.alive("recorder"), lambda k, up: ready.set() if up else None)
            assert ready.wait(60), (tmp_path / "rec.log").read_text()
            for k in range(300):
                source.publish(keys.robot(0, "cmd"), json.dumps({"k": k}).encode(), seq=k, stamp_ns=time.time_ns())
            # wait (polling the file, with a deadline) until a flush has written all 300
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and len(complete_messages(path)) < 300:
                time.sleep(0.05)
            os.kill(rec.pid, signal.SIGKILL)
            rec.wait(timeout=10)
            token_watch.close()
            served.close()
            world_token.close()
            watch.close()
            source.close()
    finally:
        spawned.reap()
    from mcap.exceptions import McapError
    with path.open("rb") as f, pytest.raises(McapError):  # no footer: the file was never finished
        make_reader(f).get_summary()
    assert len(complete_messages(path)) >= 300


def test_sigterm_to_the_launcher_stops_everything_and_finishes_the_log(tmp_path):
    spawned = Spawned()
    try:
        with router(spawned, tmp_path) as endpoint:
            launcher = rac_run(spawned, tmp_path, "term", "run.duration=200", "run.stop_on_convergence=false",
                               endpoint=endpoint)
            watch = Watcher(endpoint, "term")
            try:
                watch.wait_for(watch.keys.world("truth"), lambda o: o["t"] >= 2.0, timeout=120)
            finally:
                watch.close()
            os.kill(launcher.pid, signal.SIGTERM)
            code = launcher.wait(timeout=120)
        pids = pids_of(tmp_path / "term.d")
    finally:
        spawned.reap()
    assert code == 130
    assert not [name for name, pid in pids.items() if alive(pid)]
    s, meta, _, messages = read(tmp_path / "term.mcap")  # indexed: the recorder finished the file
    assert s.statistics.message_count == len(messages) > 100
    assert "recorder" in meta


def test_a_run_with_loss_skew_and_a_crash_restart_is_checked_end_to_end(tmp_path):
    from world.analysis.checkers import check_trace
    from world.analysis.runlog import read_run
    from world.analysis.legacy_trace import fault_decisions, trace_from_log

    spawned = Spawned()
    try:
        proc = rac_run(spawned, tmp_path, "faulty", "faults.loss=gilbert", "faults.loss_rate=0.3",
                       "faults.burst_length=3", "faults.active_until=12", "clocks.offset_max=0.02",
                       "clocks.drift_ppm_max=100", "faults.processes=[{kind='crash',robot=1,at=5.0,duration=2.0}]",
                       "run.duration=40")
        code = proc.wait(timeout=300)
        pids = pids_of(tmp_path / "faulty.d")
    finally:
        spawned.reap()
    assert code == 0, (tmp_path / "faulty.launcher.log").read_text()
    assert not [name for name, pid in pids.items() if alive(pid)]
    run = read_run(tmp_path / "faulty.mcap")
    decisions = fault_decisions(run)
    floods = [d for d in decisions if d["kind"] == "flood" and d["t"] < 12.0]
    lost = [d for d in floods if d["decision"] == "burst-loss"]
    assert len(floods) > 100 and 0.15 < len(lost) / len(floods) < 0.45
    assert all(d["t"] < 12.0 or d["decision"] == "deliver" for d in decisions)
    kinds = [p["kind"] for p in run.json("/faults/processes")]
    assert kinds == ["crash", "restart"]
    messages = " ".join(m["message"] for m in run.world_log())
    assert "robot 1's process is gone" in messages and "robot 1's process is back" in messages
    verdicts = {v.name: v for v in check_trace(trace_from_log(run))}
    for name in ("reach-cover", "modes-forward", "neighbours-only", "own-slot", "centroids", "consensus"):
        assert verdicts[name].status == "true", (name, verdicts[name].detail)
    # the restarted robot planned a second tour while the others covered: the paper's guarantee is gone
    assert verdicts["stopped-at-tour"].status == "false"


def test_a_paused_robot_lapses_and_rejoins(tmp_path):
    from world.analysis.runlog import read_run

    spawned = Spawned()
    try:
        proc = rac_run(spawned, tmp_path, "pause", "faults.processes=[{kind='pause',robot=2,at=3.0,duration=3.0}]")
        code = proc.wait(timeout=300)
        pids = pids_of(tmp_path / "pause.d")
    finally:
        spawned.reap()
    assert code == 0, (tmp_path / "pause.launcher.log").read_text()
    assert not [name for name, pid in pids.items() if alive(pid)]
    run = read_run(tmp_path / "pause.mcap")
    assert [p["kind"] for p in run.json("/faults/processes")] == ["pause", "resume"]
    messages = [m["message"] for m in run.world_log()]
    gone = next(m for m in messages if "robot 2's process is gone" in m)
    assert any("robot 2's process is back" in m for m in messages)
    t_gone = float(gone.split("t = ")[1].split(" s")[0])
    assert 3.0 < t_gone < 5.0  # SIGSTOP at 3 s: the lease (1 s) runs out
    assert run.truth.alive[-1].all()
