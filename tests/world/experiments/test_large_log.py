"""The log tools' large log (``world.experiments.large_log``): a real lockstep run continued in its steady
state reads as one long valid run, strict decoding and checkers included; scenarios it cannot continue
faithfully are refused; and the benchmark measures each tool in a process of its own."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from conftest import rac_in_process, small_scenario

from protocol.config import replace_in
from protocol.errors import ConfigError, RuntimeFailure
from world.analysis.checkers import run_checks
from world.analysis.runlog import read_run
from world.experiments import bench
from world.experiments.bench import bench_log_tools, measure
from world.experiments.large_log import check_continuable, write_large_log

CONTINUED = (
    "run.duration=30.0",
    "clocks.drift_ppm_max=200",
    "clocks.offset_max=0.01",
    "faults.loss=bernoulli",
    "faults.loss_rate=0.2",
    "faults.active_until=10",
    "faults.scope=robots",
)


@pytest.fixture(scope="module")
def continued(tmp_path_factory):
    path = tmp_path_factory.mktemp("large") / "continued.mcap"
    figures = write_large_log(small_scenario(*CONTINUED), path, target_bytes=2_500_000, window_s=4.0)
    return path, figures


def test_a_continued_log_reaches_its_size_and_reads_as_one_long_run(continued):
    path, figures = continued
    assert figures["file_bytes"] >= 2_500_000 and figures["copies"] >= 5
    assert figures["simulated_s"] == pytest.approx(30.0 + 4.0 * figures["copies"])
    run = read_run(path, strict=True)
    assert run.damage.ok, run.damage.describe()
    assert run.records == figures["messages"]
    assert run.sequences.total_gaps == 0 and not run.sequences.duplicates and not run.sequences.reordered
    assert run.recorder_summary.sequences == run.sequences
    assert run.end_time == pytest.approx(figures["simulated_s"]) == pytest.approx(float(run.truth_series.t[-1]))
    ticks = run.trajectories.tick
    assert np.array_equal(ticks, np.arange(ticks[0], ticks[-1] + 1))  # every tick, none twice
    for i in range(run.n):  # each robot states once a tick, its numbers counting up by one
        on = run.state_table.of(i)
        assert np.all(np.diff(run.state_table.seq[on]) == 1) and np.all(np.diff(run.state_table.tick[on]) == 1)


def test_the_copies_fault_decisions_name_messages_that_were_sent(continued):
    run = read_run(continued[0])
    f, s = run.fault_table, run.state_table
    late = (f.kind == "state") & (f.t > 30.0)
    assert late.sum() > 100
    sent = set(zip(s.robot.tolist(), s.seq.tolist()))
    assert set(zip(f.sender[late].tolist(), f.seq[late].tolist())) <= sent


def test_every_checker_holds_on_the_continued_log(continued):
    verdicts = run_checks(read_run(continued[0]))
    assert {v.name: v.status for v in verdicts} == {v.name: "true" for v in verdicts}


@pytest.mark.parametrize(
    "overrides, window, message",
    [
        ((), 3.0, "a whole number of control.tdma_period"),
        ((), 0.42, "a whole number of run.dt"),
        ((), 20.0, "at most half the real run"),
        (("faults.loss=bernoulli", "faults.loss_rate=0.1"), 4.0, "after the last fault"),
        (('faults.processes=[{kind="pause", robot=1, at=25.0, duration=2.0}]',), 4.0, "after the last fault"),
        (("clocks.steps=[{robot=0, at=28.0, jump=0.1}]",), 4.0, "after every clock jump"),
    ],
)
def test_a_window_that_cannot_be_repeated_faithfully_is_refused(overrides, window, message, tmp_path):
    scenario = small_scenario("run.duration=30.0", *overrides)
    with pytest.raises(ConfigError, match=message):
        check_continuable(scenario, 30.0, window)
    with pytest.raises(ConfigError, match=message):  # before any run
        write_large_log(scenario, tmp_path / "never.mcap", target_bytes=10**9, window_s=window)
    assert not (tmp_path / "never.mcap").exists()


def test_a_real_run_long_enough_is_not_continued(tmp_path):
    scenario = replace_in(small_scenario(), **{"run.duration": 4.0})
    figures = write_large_log(scenario, tmp_path / "short.mcap", target_bytes=1000, window_s=2.0)
    assert figures["copies"] == 0 and read_run(tmp_path / "short.mcap").damage.ok


def test_a_child_reports_its_own_peak_memory_not_its_parents():
    held = np.ones(40_000_000 // 8)  # this process: 40 MB more than it needs
    big = measure([sys.executable, "-c", "x = bytearray(150_000_000); x[::4096] = b'1' * len(x[::4096])"])
    small = measure([sys.executable, "-c", "pass"])
    assert big["exit"] == small["exit"] == 0 and held.size
    assert 150 < big["peak_rss_mb"] < 250
    assert small["peak_rss_mb"] < 40
    assert measure([sys.executable, "-c", "raise SystemExit(3)"])["exit"] == 3


@pytest.mark.parametrize("printed", ["5", "[" * 100_000, "not json"])
def test_a_measurement_that_prints_no_usage_is_a_clear_failure(monkeypatch, printed):
    monkeypatch.setattr(bench, "_MEASURE", f"import sys; sys.stdout.write({printed!r})")
    with pytest.raises(RuntimeFailure, match="its usage could not be read"):
        measure([sys.executable, "-c", "pass"])


@pytest.mark.processes
def test_the_benchmark_measures_inspect_and_check_on_a_log(continued, tmp_path):
    figures = bench_log_tools(continued[0], tools=("inspect", "check"))
    assert figures["messages"] == continued[1]["messages"]
    for name in ("bare_read", "inspect", "check"):
        row = figures[name]
        assert row["exit"] == 0 and row["wall_s"] > 0 and row["cpu_s"] > 0 and row["peak_rss_mb"] > 5, (name, row)
    assert figures["meets_goal"] == {"inspect": False, "check": False}  # a 2.5 MB log is not a 1 GB one
    out = rac_in_process("bench", "large-log", "--log", str(continued[0]), "--tools", "inspect", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["inspect"]["exit"] == 0


def test_the_benchmarks_options_are_checked(tmp_path):
    for args, message in (
        (["--gb", "0"], "--gb: expected a number in (0, 1000], got '0'"),
        (["--tools", "inspect,fly"], "--tools: expected tools among inspect, check, plot, got fly"),
    ):
        out = rac_in_process("bench", "large-log", "--log", str(tmp_path / "x.mcap"), *args)
        assert out.returncode == 2 and message in out.stderr
