"""Integration: real processes (router, world, recorder, robots) on loopback, the MCAP log they leave, and
what the launcher does when a process it depends on dies or the disk is full.

Every process is reaped by pid, also when a test fails. Waiting is on messages (in order) or on a
process's exit, with timeouts.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import REAL_RUN
from mcap.reader import make_reader
from procs import Spawned, Watcher, alive, pids_of, router

from protocol.config import load_scenario, scenario_from_dict
from protocol.wire import Limits
from world.analysis.checkers import NOT_APPLICABLE, TRUE, run_checks
from world.analysis.runlog import read_run
from world.nodes.launcher import ROBOT_NICENESS
from world.sim.lockstep import run_lockstep, summary
from world.sim.truth import compute_truth

pytestmark = pytest.mark.realtime

RUN = REAL_RUN
LIMITS = Limits(n=4, m=36)


def rac_run(
    spawned: Spawned, tmp: Path, run_id: str, *extra: str, endpoint: str | None = None, logs: Path | None = None
) -> subprocess.Popen:
    args = ["-m", "world.cli", "run", "--logs", str(logs or tmp), "--run-id", run_id]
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


# ----------------------------------------------------------------------------- a clean run


def test_the_run_converges_and_no_process_outlives_it(clean_run):
    code, tmp, pids, _, out = clean_run
    assert code == 0, out
    assert set(pids) == {"launcher", "router", "world", "recorder", "robot0", "robot1", "robot2", "robot3"}
    assert not [name for name, pid in pids.items() if alive(pid)]
    assert "converged after" in out and "0 sequence gaps" in out and "INCOMPLETE" not in out


def test_the_log_has_a_channel_per_key_with_counts_that_add_up(clean_run):
    _, _, _, (s, meta, attachments, messages), _ = clean_run
    topics = {c.topic for c in s.channels.values()}
    for i in range(4):
        assert {
            f"/robot/{i}/state",
            f"/robot/{i}/cmd",
            f"/robot/{i}/flood",
            f"/robot/{i}/event",
            f"/world/obs/{i}",
        } <= topics
    assert {
        "/world/truth",
        "/world/status",
        "/viz/scene",
        "/viz/phi",
        "/viz/phi_hat",
        "/control/start",
        "/control/stop",
    } <= topics
    schemas = {c.topic: s.schemas[c.schema_id].name for c in s.channels.values()}
    assert schemas["/viz/scene"] == "foxglove.SceneUpdate" and schemas["/viz/phi"] == "foxglove.Grid"
    assert schemas["/robot/0/state"] == "rac.RobotState"
    counts = {c.topic: s.statistics.channel_message_counts[c.id] for c in s.channels.values()}
    assert sum(counts.values()) == len(messages) == s.statistics.message_count
    ticks = counts["/world/obs/0"]
    for i in range(4):  # one observation per tick, one state and one command per observation
        assert counts[f"/world/obs/{i}"] == counts[f"/robot/{i}/state"] == counts[f"/robot/{i}/cmd"] == ticks
    recorder = json.loads(meta["recorder"]["summary"])
    assert recorder["status"] == "finished" and recorder["sequences"]["total_gaps"] == 0 and recorder["rejected"] == 0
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
    _, _, _, (_, meta, attachments, _), _ = clean_run
    scenario = scenario_from_dict(tomllib.loads(meta["scenario"]["toml"]))
    assert scenario.robots.count == 4 and isinstance(scenario.estimator.phi_eps_max, float)
    assert meta["run"]["run_id"] == "clean"
    phi = np.load(io.BytesIO(attachments["phi.npy"]))
    assert phi.shape == (60, 60) and phi.max() == pytest.approx(1.0, abs=0.02)
    basis = json.loads(attachments["basis.json"])
    assert basis["cx"] and basis["phi_eps_max"] == scenario.estimator.phi_eps_max


def test_no_robot_used_a_non_neighbour_and_strays_were_dropped(clean_run):
    _, tmp, _, (_, _, _, messages), _ = clean_run
    neighbours = {
        (obj["robot"], obj["tick"]): set(obj["neighbours"])
        for topic, _, obj in messages
        if topic.startswith("/world/obs/")
    }
    checked = 0
    for topic, _, obj in messages:
        if topic.endswith("/state"):
            assert set(obj["used"]) <= neighbours[(obj["robot"], obj["tick"])], obj
            checked += 1
    assert checked > 100
    for log in (tmp / "clean.d").glob("robot*.log"):  # each robot said what it dropped, and stopped cleanly
        assert any("stopped:" in line for line in log.read_text().splitlines()), log


def test_fidelity_with_the_lockstep_runner(clean_run):
    """Same seed, no faults: the final true cost within 2% of the lockstep run's, and the reconstruction's
    L2 error at most 5% above lockstep's.

    L2 is bounded from above only. Real floods take time, so the robots can enter their tours a TDMA period
    or more apart from lockstep's, and the tours then sample the field elsewhere: on one overloaded core
    (``taskset -c 0``), 2 runs of 5 ended at L2 0.063-0.064 against lockstep's 0.0707, with costs within
    1.3%. That is a different path, not a worse runtime; a worse reconstruction would be."""
    _, _, _, (_, _, _, messages), _ = clean_run
    final = [obj for topic, _, obj in messages if topic == "/world/truth"][-1]
    scenario = load_scenario(None, RUN)
    truth = compute_truth(scenario)
    lock = summary(run_lockstep(scenario, truth), truth)
    l2 = float(np.mean([r["l2"] for r in final["robots"] if "l2" in r]))
    assert final["cost"] == pytest.approx(lock["cost"], rel=0.02)
    assert l2 <= 1.05 * lock["l2"]


# ----------------------------------------------------------------------------- faults of the run itself


def test_loss_skew_a_pause_and_a_crash_restart_are_survived_and_checked(tmp_path):
    """Bursty loss and skewed clocks through exploration, robot 2 paused past its lease, robot 1 crashed and
    restarted: the run converges, the log shows every fault, the checkers say what held."""
    spawned = Spawned()
    try:
        proc = rac_run(
            spawned,
            tmp_path,
            "faulty",
            "faults.loss=gilbert",
            "faults.loss_rate=0.3",
            "faults.burst_length=3",
            "faults.active_until=12",
            "clocks.offset_max=0.02",
            "clocks.drift_ppm_max=100",
            "run.duration=40",
            "faults.processes=[{kind='crash',robot=1,at=5.0,duration=2.0},{kind='pause',robot=2,at=3.0,duration=5.0}]",
        )
        code = proc.wait(timeout=300)
        pids = pids_of(tmp_path / "faulty.d")
    finally:
        spawned.reap()
    assert code == 0, (tmp_path / "faulty.launcher.log").read_text()[-3000:]
    assert not [name for name, pid in pids.items() if alive(pid)]
    run = read_run(tmp_path / "faulty.mcap")
    f = run.fault_table
    floods = (f.kind == "flood") & (f.t < 12.0)
    lost = floods & (f.reason == "burst-loss")
    assert floods.sum() > 100 and 0.15 < lost.sum() / floods.sum() < 0.45
    assert ((f.t < 12.0) | (f.reason == "deliver")).all()
    assert [(p.kind, p.robot) for p in run.process_faults] == [
        ("pause", 2),
        ("crash", 1),
        ("restart", 1),
        ("resume", 2),
    ]
    paused, resumed = (p.t for p in run.process_faults if p.robot == 2)
    messages = [line.message for line in run.world_log]
    assert any("robot 1's process is gone" in m for m in messages)
    assert any("robot 1's process is back" in m for m in messages)
    gone = next(m for m in messages if "robot 2's process is gone" in m)
    # SIGSTOP for 5 s (2.5 wall s, past the 1 s lease and Zenoh's keep-alive round): noticed while it was
    # stopped, at the times the launcher logged (not the scenario's: a loaded host signals late)
    assert paused < float(gone.split("t = ")[1].split(" s")[0]) < resumed
    assert any("robot 2's process is back" in m for m in messages)
    assert run.truth_series.alive[-1].all()
    verdicts = {v.name: v for v in run_checks(run)}
    for name in ("reach-cover", "modes-forward", "neighbours-only", "own-slot", "centroids", "consensus"):
        assert verdicts[name].status == "true", (name, verdicts[name].detail)
    # the restarted robot planned a second tour while the others covered: the paper's guarantee is gone
    assert verdicts["stopped-at-tour"].status == "false"


def test_a_killed_robot_leaves_a_run_that_finishes_and_the_others_re_cover(tmp_path):
    spawned = Spawned()
    try:
        with router(spawned, tmp_path) as endpoint:
            launcher = rac_run(spawned, tmp_path, "kill", "run.stop_on_convergence=false", endpoint=endpoint)
            watch = Watcher(endpoint, "kill", LIMITS)
            try:
                watch.wait_for(watch.keys.world("truth"), lambda t: t.t >= 6.0, timeout=120)
                victim = pids_of(tmp_path / "kill.d")["robot2"]
                killed_unix_ns = time.time_ns()
                os.kill(victim, signal.SIGKILL)
                dropped = watch.wait_for(watch.keys.world("truth"), lambda t: not t.alive[2], timeout=30)
            finally:
                watch.close()
            code = launcher.wait(timeout=240)
    finally:
        spawned.reap()
    assert code == 3  # the time limit: stop_on_convergence is off
    run = read_run(tmp_path / "kill.mcap")
    # liveliness noticed it within the 1 s lease and Zenoh's keep-alive round (1.5 wall s), counted from the
    # run's own clock at the kill (the test's watcher saw t = 6 s, later on a loaded host)
    speedup = float(next(o for o in RUN if o.startswith("network.speedup=")).split("=")[1])
    killed_t = (killed_unix_ns - run.start_unix_ns) * speedup / 1e9
    assert killed_t < dropped.t < killed_t + 1.5 * speedup + 0.5, (killed_t, dropped.t)
    assert run.last_truth.alive.tolist() == [True, True, False, True]
    errors = [e for i, e in enumerate(run.last_truth.centroid_error) if i != 2]
    assert max(errors) < 0.01  # the three survivors sit at their centroids of the re-partitioned Q
    assert any("robot 2's process is gone" in line.message for line in run.world_log)


@pytest.mark.realtime("lifecycle")  # its assertions hold whether or not the run keeps time
def test_losing_every_robot_is_an_outcome_with_its_own_status(tmp_path):
    spawned = Spawned()
    try:
        with router(spawned, tmp_path) as endpoint:
            launcher = rac_run(spawned, tmp_path, "all", endpoint=endpoint)
            watch = Watcher(endpoint, "all", LIMITS)
            try:
                watch.wait_for(watch.keys.world("truth"), lambda t: t.t >= 3.0, timeout=120)
                pids = pids_of(tmp_path / "all.d")
                nice = {name: os.getpriority(os.PRIO_PROCESS, pid) for name, pid in pids.items()}
                for i in range(4):
                    os.kill(pids[f"robot{i}"], signal.SIGKILL)
                final = watch.wait_for(watch.keys.world("status"), lambda s: s.status == "failed", timeout=30)
            finally:
                watch.close()
            code = launcher.wait(timeout=120)
    finally:
        spawned.reap()
    assert code == 1
    # the robots yield to the world, the router and the recorder, relative to however nice the launch was
    assert nice["world"] == nice["recorder"] == nice["launcher"]
    assert all(nice[f"robot{i}"] == min(19, nice["launcher"] + ROBOT_NICENESS) for i in range(4))
    assert final.reason.startswith("every robot is gone at t = ") and final.summary.alive == 0
    out = (tmp_path / "all.launcher.log").read_text()
    assert "every robot is gone at t = " in out and "Traceback" not in out
    assert "Traceback" not in (tmp_path / "all.d" / "world.log").read_text()
    assert read_run(tmp_path / "all.mcap").final_status.status == "failed"  # the log holds the outcome


# ----------------------------------------------------------------------------- the processes the run depends on


def _endpoint_from(log: Path, timeout: float) -> str:
    """The router endpoint the launcher names in its first line ("run ID: N robots on ENDPOINT; ...")."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in log.read_text(errors="replace").splitlines():
            if " robots on " in line:
                return line.split(" robots on ")[1].split(";")[0]
        time.sleep(0.05)  # a poll of the launcher's output for its first line, with a deadline
    raise TimeoutError(f"the launcher never named its router:\n{log.read_text()[-2000:]}")


def _kill_during_run(tmp_path: Path, run_id: str, victim: str) -> tuple[int, float, str, int]:
    """Start a run with its own router, SIGKILL ``victim`` at t = 3 s; (launcher status, seconds from the kill
    to the launcher's exit, its output, the Unix time of the kill in ns)."""
    spawned = Spawned()
    try:
        launcher = rac_run(spawned, tmp_path, run_id, "run.duration=120", "run.stop_on_convergence=false")
        watch = Watcher(_endpoint_from(tmp_path / f"{run_id}.launcher.log", 120), run_id, LIMITS)
        try:
            watch.wait_for(watch.keys.world("truth"), lambda t: t.t >= 3.0, timeout=120)
            victim_pid = pids_of(tmp_path / f"{run_id}.d")[victim]
            killed_unix_ns = time.time_ns()
            os.kill(victim_pid, signal.SIGKILL)
            killed = time.monotonic()
        finally:
            watch.close()
        code = launcher.wait(timeout=120)
        took = time.monotonic() - killed
        pids = pids_of(tmp_path / f"{run_id}.d")
    finally:
        spawned.reap()
    assert not [name for name, pid in pids.items() if alive(pid)]
    return code, took, (tmp_path / f"{run_id}.launcher.log").read_text(), killed_unix_ns


@pytest.mark.realtime("lifecycle")  # its assertions hold whether or not the run keeps time
def test_a_sigkilled_recorder_stops_the_run_and_says_how_far_the_log_goes(tmp_path):
    code, took, out, killed_unix_ns = _kill_during_run(tmp_path, "rec", "recorder")
    assert code == 1 and took < 10, out[-3000:]
    assert "the recorder (pid" in out and "exited with status -9" in out
    assert "INCOMPLETE" in out and "never finished it; it covers the run up to t = " in out
    covered = float(out.split("covers the run up to t = ")[1].split(" s")[0])
    speedup = float(next(o for o in RUN if o.startswith("network.speedup=")).split("=")[1])
    run = read_run(tmp_path / "rec.mcap")  # what it wrote reads back
    assert run.damage.truncated and run.last_truth is not None
    # the run's own clock at the kill (the test's watcher saw t = 3 s, later on a loaded host); flushed every
    # wall second: at most that much (speedup x 1 s simulated) is lost, and nothing from after the kill is there
    killed_t = (killed_unix_ns - run.start_unix_ns) * speedup / 1e9
    assert killed_t - speedup * 1.0 - 0.3 <= covered <= killed_t + 0.3, (covered, killed_t)


@pytest.mark.realtime("lifecycle")  # its assertions hold whether or not the run keeps time
def test_a_router_death_is_noticed_and_the_teardown_is_quick(tmp_path):
    code, took, out, _ = _kill_during_run(tmp_path, "rtr", "router")
    assert code == 1, out[-3000:]
    assert "the router (pid" in out
    assert took < 5.0, f"teardown took {took:.1f} s"


@pytest.mark.realtime("lifecycle")  # its assertions hold whether or not the run keeps time
@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("mount") is None, reason="needs root to mount a small tmpfs")
def test_a_full_disk_stops_the_run_and_names_the_cause(tmp_path):
    full = tmp_path / "full"
    full.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(full)], check=True)
    spawned = Spawned()
    try:
        launcher = rac_run(spawned, tmp_path, "disk", "run.duration=120", "run.stop_on_convergence=false", logs=full)
        code = launcher.wait(timeout=240)
    finally:
        spawned.reap()
        subprocess.run(["umount", str(full)], check=True)
    out = (tmp_path / "disk.launcher.log").read_text()
    assert code == 1, out[-3000:]
    assert "the recorder failed: cannot write" in out and "ENOSPC" in out
    assert "it covers the run up to t = " in out


@pytest.mark.realtime("lifecycle")  # its assertions hold whether or not the run keeps time
def test_sigterm_to_the_launcher_stops_everything_and_finishes_the_log(tmp_path):
    spawned = Spawned()
    try:
        with router(spawned, tmp_path) as endpoint:
            launcher = rac_run(
                spawned, tmp_path, "term", "run.duration=200", "run.stop_on_convergence=false", endpoint=endpoint
            )
            watch = Watcher(endpoint, "term", LIMITS)
            try:
                watch.wait_for(watch.keys.world("truth"), lambda t: t.t >= 2.0, timeout=120)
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


# ----------------------------------------------------------------------------- a plugin as processes
# The Gaussian-process baseline's small run: it converges, its log holds nothing rejected, its checkers hold
# where they apply, and it lands where the lockstep runner's run of the same seed does.

GP = [*REAL_RUN, "algorithm.kind=gp", "algorithm.params.explore_s=8", "network.speedup=1"]
# Real time, not twice it: at 2 the suite's load made the world miss 68 of 290 ticks, and the robots learned
# from other paths (cost 1.035 of lockstep's, the same in two suite runs); run alone, 1.00 +- 0.01.


@pytest.fixture(scope="module")
def gp_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gp-run")
    spawned = Spawned()
    args = ["-m", "world.cli", "run", "--logs", str(tmp), "--run-id", "gp"]
    for override in GP:
        args += ["-s", override]
    try:
        code = spawned.start(args, log=tmp / "launcher.log").wait(timeout=300)
        pids = pids_of(tmp / "gp.d")
    finally:
        spawned.reap()
    return code, pids, read_run(tmp / "gp.mcap"), (tmp / "launcher.log").read_text()


def test_the_gp_runs_as_processes_converges_and_leaves_a_clean_log(gp_run):
    code, pids, run, out = gp_run
    assert code == 0 and "converged after" in out, out[-3000:]
    assert not [name for name, pid in pids.items() if alive(pid)]
    assert run.rejected == 0 and run.sequences.total_gaps == 0 and run.damage.ok
    assert run.channels["/robot/0/state"].schema == "rac.gp.State" and "/robot/0/flood" not in run.channels
    verdicts = {v.name: v.status for v in run_checks(run)}
    assert {n for n, s in verdicts.items() if s == TRUE} == set(run.algorithm.properties)
    assert {n for n, s in verdicts.items() if s == NOT_APPLICABLE} == set(verdicts) - set(run.algorithm.properties)


def test_fidelity_of_the_gp_with_the_lockstep_runner(gp_run):
    """Same seed, no faults: the final true cost within 3% of the lockstep run's and L2 at most 30% above.
    The relays reach a robot in another order and at other ticks than in lockstep, so its posterior takes
    the samples in another order (the novelty test then keeps slightly different ones)."""
    _, _, run, _ = gp_run
    scenario = load_scenario(None, GP)
    truth = compute_truth(scenario)
    lock = summary(run_lockstep(scenario, truth), truth)
    final = run.final_status.summary
    assert final.cost == pytest.approx(lock["cost"], rel=0.03)
    assert final.l2 <= 1.3 * lock["l2"]
