"""``rac inspect``: the summary's numbers against the file itself, damaged logs, bad input, checkers."""

from __future__ import annotations

import json
import re
from collections import Counter

import numpy as np
import pytest
from conftest import rac_in_process as rac
from test_runlog import SYNTHETIC, LogBuilder, _truth, chunk_indexes, copy_log, library_counts, stream_count

from protocol.records import FaultBatch, FaultDecision, FloodMsg, ProcessFaultMsg
from protocol.version import LOG_FORMAT, VERSION
from world.analysis import summary as summary_module
from world.analysis.checkers import Verdict
from world.analysis.runlog import read_run
from world.analysis.summary import Summary, summarize
from world.analysis.summary_text import render
from world.experiments.bench import bench_inspect


@pytest.fixture(scope="module")
def clean(lockstep_log):
    return lockstep_log


@pytest.fixture(scope="module")
def truncated(clean, tmp_path_factory):
    chunks = chunk_indexes(clean)
    middle = chunks[len(chunks) // 2]
    path = copy_log(clean, tmp_path_factory.mktemp("cut"), "cut.mcap")
    with path.open("r+b") as f:
        f.truncate(middle.chunk_start_offset + 100)
    return path


# ----------------------------------------------------------------------------- counts


def test_channel_counts_and_bytes_equal_a_direct_count_of_the_file(clean):
    counts, sizes = library_counts(clean)
    s = summarize(read_run(clean))
    assert {c["topic"]: c["count"] for c in s.channels} == dict(counts)
    assert {c["topic"]: c["bytes"] for c in s.channels} == dict(sizes)
    assert s.run["messages"] == sum(counts.values())
    assert s.run["file_bytes"] == clean.stat().st_size
    span = s.run["log_span_s"]
    assert 10 < span < 120
    for c in s.channels:
        assert c["rate_hz"] == pytest.approx(c["count"] / span)
    # the writer's own counts agree as well
    assert read_run(clean).recorder_summary.per_topic == dict(counts)


def test_the_json_form_is_the_summary(clean):
    done = rac("inspect", str(clean), "--json")
    assert done.returncode == 0, done.stderr
    data = json.loads(done.stdout)
    expected = summarize(read_run(clean)).as_json()
    assert data == expected
    assert (data["run"]["writer"], data["run"]["log_format"]) == (f"rac {VERSION}", LOG_FORMAT)
    assert set(data) == {
        "run",
        "robots",
        "channels",
        "sequences",
        "faults",
        "timelines",
        "metrics",
        "checkers",
        "damage",
        "warnings",
    }


def test_the_text_fits_a_terminal_and_says_what_happened(clean):
    done = rac("inspect", str(clean))
    assert done.returncode == 0, done.stderr
    text = done.stdout
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 100
    assert len(lines) <= 80
    run = read_run(clean)
    n = run.scenario.robots.count
    assert f"scenario 'default', seed 0: {n} robots" in text
    assert f"outcome: {run.final_status.reason}" in text
    assert "damage: intact" in text
    assert f"written by rac {VERSION}, log format {LOG_FORMAT}" in lines
    assert f"robots ({n}), final modes: " + "  ".join(f"{i} cover" for i in range(n)) in text
    for i in range(n):
        assert any(line.startswith(f"  robot {i:>2}    0.00 partition") and line.endswith("cover") for line in lines)
    total = next(line for line in lines if line.strip().startswith("total"))
    assert total.split()[1:3] == [str(len(run.topics)), str(run.records)]
    assert "sequence gaps (recorder summary; the records agree)" in text
    assert "faults: no fault injection (configured: none)" in text
    assert "final metrics (last truth sample" in text


def test_robot_timelines_are_the_phase_changes(clean):
    run = read_run(clean)
    s = summarize(run)
    for tl in s.timelines:
        assert tl["changes"] == [[start, phase] for start, _end, phase in run.phase_intervals(tl["robot"])]
        assert [p for _t, p in tl["changes"]] == ["partition", "stopped", "wait", "tour", "cover"]
    assert [r["mode"] for r in s.robots] == ["cover"] * run.n


def test_final_metrics_are_the_last_truth_sample(clean):
    run = read_run(clean)
    m = summarize(run).metrics
    last = run.last_truth
    assert m["t"] == last.t and m["cost"] == last.cost and m["consensus"] == last.consensus
    assert m["max_centroid_error"] == float(np.max(last.centroid_error))
    assert m["bound"] == last.bound
    assert m["kmeans_cost"] is not None
    assert m["cost_over_kmeans"] == pytest.approx(last.cost / run.kmeans_cost)
    assert m["kmeans_restarts"] == m["kmeans_restarts_asked"] == 5  # the small scenario's, none cut
    assert re.search(r"x the k-means reference [0-9.e-]+ \(best of 5 restarts\)", render(summarize(run)))


@pytest.mark.parametrize(
    "done, asked, shown",
    [
        (None, None, ""),  # a log from before the restarts were recorded
        (50, 50, " (best of 50 restarts)"),
        (42, 50, " (best of 42 of 50 restarts: truth.kmeans_budget_s cut them)"),
    ],
)
def test_the_k_means_reference_says_how_many_restarts_it_is_the_best_of(done, asked, shown):
    from world.analysis.summary_text import _kmeans_restarts

    assert _kmeans_restarts(done, asked) == shown


def test_bound_17_is_shown_beside_the_true_error_and_called_vacuous_when_it_is(clean):
    run = read_run(clean)
    m = summarize(run).metrics
    a = run.basis.a_optimal  # the largest |a_hat - a| over the box: each coordinate to its farther end
    assert m["largest_param_error"] == pytest.approx(float(np.linalg.norm(np.maximum(a - 1e-3, 1.0 - a))))
    text = render(summarize(run))
    ratio = m["bound"] / m["max_param_error"]
    assert f"bound (17) {m['bound']:.4g} against the true max |a_hat - a| {m['max_param_error']:.4g}" in text
    assert f"({ratio:.0f}x the true error)" in text
    assert ("not small" in text) == (m["bound"] >= m["largest_param_error"])
    from world.sim.bound import describe_bound

    assert "informative" in describe_bound(0.1, 0.01, 6.0) and "certifies nothing" in describe_bound(7, 0.1, 6.0)
    assert "says little" in describe_bound(3.0, 0.1, 6.0)


# ----------------------------------------------------------------------------- damaged logs


def test_a_truncated_log_inspects_from_its_complete_chunks(truncated):
    done = rac("inspect", str(truncated), "--json")
    assert done.returncode == 0, done.stderr
    data = json.loads(done.stdout)
    assert data["damage"]["truncated"] is True and data["damage"]["ok"] is False
    assert sum(c["count"] for c in data["channels"]) == data["run"]["messages"] == stream_count(truncated)
    assert data["sequences"]["source"] == "recomputed from the records (no recorder summary)"
    missing = " ".join(data["damage"]["missing"])
    assert "recorder's summary" in missing and "stop record" in missing and "last complete chunk" in missing
    text = rac("inspect", str(truncated)).stdout
    assert "damage: truncated: no footer" in text
    assert "missing: everything recorded after the last complete chunk" in text


def test_a_corrupted_chunk_is_reported_and_shows_as_gaps(clean, tmp_path):
    chunks = chunk_indexes(clean)
    bad = chunks[len(chunks) // 3]
    path = copy_log(clean, tmp_path)
    with path.open("r+b") as f:
        f.seek(bad.chunk_start_offset + bad.chunk_length - 64)
        f.write(b"\xff" * 16)
    s = summarize(read_run(path))
    assert len(s.damage["corrupt_chunks"]) == 1
    assert s.sequences["source"] == "recorder summary" and s.sequences["records_agree"] is False
    assert s.sequences["recomputed"]["total_gaps"] > 0
    text = render(s)
    assert "corrupt chunk skipped: chunk" in text
    assert "the records DIFFER" in text
    counts, _ = library_counts(clean)
    assert s.run["messages"] < sum(counts.values())


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("kind", ["missing", "not mcap", "empty"])
def test_bad_input_is_one_error_line_and_status_2(tmp_path, kind):
    path = tmp_path / "run.mcap"
    expected = {
        "missing": f"rac: error: {path}: expected a readable MCAP file, got No such file or directory\n",
        "not mcap": f"rac: error: {path}: expected an MCAP log of a run, got a file that does not start with "
        "MCAP's magic bytes (it starts with b'x,y,valu')\n",
        "empty": f"rac: error: {path}: expected an MCAP log of a run, got an empty file\n",
    }[kind]
    if kind == "not mcap":
        path.write_text("x,y,value\n0,0,1\n")
    elif kind == "empty":
        path.write_bytes(b"")
    for command in ("inspect", "plot"):
        done = rac(command, str(path), *(["--out", str(tmp_path / "plots")] if command == "plot" else []))
        assert done.returncode == 2
        assert done.stderr == expected
        assert done.stdout == ""


# ----------------------------------------------------------------------------- faults


def test_drops_are_counted_per_link_and_fault_kind(tmp_path):
    b = LogBuilder(tmp_path / "faults.mcap", overrides=(*SYNTHETIC, "faults.loss=bernoulli", "faults.loss_rate=0.25"))
    decisions = [
        FaultDecision(0.1 * k, "flood", 0, 1, k, "loss" if k % 4 == 0 else "deliver", () if k % 4 == 0 else (0.0,))
        for k in range(40)
    ]
    decisions += [
        FaultDecision(5.0, "flood", 2, 1, 0, "partition", ()),
        FaultDecision(5.1, "flood", 2, 1, 1, "collision", ()),
    ]
    b.add("/faults/1", FaultBatch(receiver=1, decisions=tuple(decisions)), t=5.0)
    b.add("/faults/processes", ProcessFaultMsg(kind="crash", robot=2, t=6.0, pid=1), t=6.0)
    s = summarize(read_run(b.close()))
    f = s.faults
    assert f["injected"] and f["configured"] == "network (flood traffic): bernoulli loss 0.25"
    assert f["decisions"] == 42 and f["lost"] == 12
    assert f["by_reason"] == {"loss": 10, "partition": 1, "collision": 1}
    links = {(link["sender"], link["receiver"]): link for link in f["links"]}
    assert links[(0, 1)]["lost"] == 10 and links[(0, 1)]["decisions"] == 40
    assert links[(2, 1)]["by_reason"] == {"partition": 1, "collision": 1}
    assert f["processes"] == [{"kind": "crash", "robot": 2, "t": 6.0}]
    text = render(s)
    assert "network: 42 decisions, 12 lost (collision 1, loss 10, partition 1)" in text
    assert "  0 -> 1      10 of 40     (25.0%: loss 10)" in text
    assert "process: crash robot 2 at t = 6.00 s" in text


def test_gaps_are_recomputed_per_sender_when_the_recorder_never_finished(tmp_path):
    b = LogBuilder(tmp_path / "gaps.mcap")
    for seq in (0, 1, 2, 5, 6, 9):  # 3, 4, 7 and 8 never arrived
        b.seq["/world/truth"] = seq
        b.add("/world/truth", _truth(3, 0.1 * seq, 1.0), t=0.1 * seq)
    b.add("/robot/1/flood", FloodMsg(robot=1, seq=0, stamp=0.0, modes=(0, 0, 0)), t=0.0)
    b.seq["/robot/1/flood"] = 2
    b.add("/robot/1/flood", FloodMsg(robot=1, seq=2, stamp=0.4, modes=(0, 0, 0)), t=0.4)
    s = summarize(read_run(b.close(finish=False)))
    seq = s.sequences
    assert seq["source"] == "recomputed from the records (no recorder summary)"
    assert seq["per_sender"] == {
        "robot 1": {"missing": 1, "topics": {"/robot/1/flood": 1}},
        "world": {"missing": 4, "topics": {"/world/truth": 4}},
    }
    assert "  robot 1: 1 missing (flood 1)" in render(s)


# ----------------------------------------------------------------------------- checkers


def test_checker_verdicts_are_shown(clean, monkeypatch):
    seen = []

    def run_checks(run):
        seen.append(run.run_id)
        return [
            Verdict("reach-cover", "every robot reaches cover", "true", "all 4 covered"),
            Verdict("own-slot", "broadcasts in slots", "false", "2 outside", [{"robot": 1}, {"robot": 2}]),
            Verdict("liveness", "liveness in the tail", "unknown", "tail too short"),
        ]

    monkeypatch.setattr(summary_module, "run_checks", run_checks)
    run = read_run(clean)
    s = summarize(run)
    assert seen == [run.run_id]
    assert s.checkers["available"] and [v["status"] for v in s.checkers["verdicts"]] == ["true", "false", "unknown"]
    text = render(s)
    assert "    ok  reach-cover: all 4 covered" in text
    assert "  FAIL  own-slot: 2 outside [2 counterexamples]" in text
    assert "     ?  liveness: tail too short" in text
    assert s.as_json()["checkers"]["verdicts"][1]["counterexamples"] == [{"robot": 1}, {"robot": 2}]


def test_a_failing_checker_does_not_hide_the_summary(clean, monkeypatch):
    def run_checks(run):
        raise KeyError("tick")

    monkeypatch.setattr(summary_module, "run_checks", run_checks)
    s = summarize(read_run(clean))
    assert s.checkers["error"] == "run_checks: KeyError: 'tick'"
    assert "checkers: failed (run_checks: KeyError: 'tick')" in render(s)
    assert s.channels  # everything else is still there


# ----------------------------------------------------------------------------- many robots, benchmark


def test_many_robots_are_condensed_in_the_terminal():
    timelines = [
        {"robot": i, "changes": [[0.0, "partition"], [1.0 + i / 10, "stopped"], [5.0 + i / 10, "cover"]]}
        for i in range(30)
    ]
    robots = [
        {"robot": i, "mode": "cover" if i < 28 else "explore", "phase": None, "alive": i != 29, "states": 1}
        for i in range(30)
    ]
    s = Summary(
        run={
            "run_id": "x",
            "path": "x.mcap",
            "writer": "rac 0.2.0",
            "log_format": 2,
            "file_bytes": 10,
            "messages": 0,
            "scenario": None,
            "log_span_s": 1.0,
            "run_time_s": None,
            "outcome": None,
            "status": None,
        },
        robots=robots,
        channels=[],
        sequences={"source": "recorder summary", "gaps": {}, "per_sender": {}, "records_agree": True, "rejected": 0},
        faults={"injected": False, "configured": "none"},
        timelines=timelines,
        metrics={"t": None},
        checkers={"available": False, "verdicts": [], "error": None},
        damage={"description": "intact (1 chunks, CRCs checked)", "missing": []},
    )
    text = render(s)
    assert "robots (30), final modes: 28 cover, 1 explore, 1 explore (dead)" in text
    assert "  stopped    30 robots entered, from 1.00 to 3.90 s (median 2.45)" in text
    assert "robot 17" not in text
    assert "robot 17" in render(s, everything=True)


def test_bench_inspect_reports_time_size_and_messages(clean):
    figures = bench_inspect(clean)
    run = read_run(clean)
    assert figures["messages"] == run.records
    assert figures["file_bytes"] == clean.stat().st_size
    assert figures["robots"] == run.n
    assert figures["inspect_s"] >= figures["read_s"] + figures["summary_s"] > 0
    assert Counter(type(v) for v in figures.values())[float] >= 6
