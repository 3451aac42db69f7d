"""The launcher's own words: what its startup line says about resolving the scenario, and its summary
about the host's CPU steal."""

from __future__ import annotations

import io

import numpy as np
import pytest
from conftest import small_scenario

from world.nodes import launcher
from world.nodes.launcher import Launcher, preparation_note
from world.nodes.run_report import RunReport, print_report
from world.nodes.speedup import Costs, choose_speedup
from world.nodes.steal import CpuTimes
from world.sim.truth import KMeans


def kmeans(done: int, asked: int = 50, *, seconds: float = 0.0, resumed_from: int = 0) -> KMeans:
    return KMeans(np.zeros((3, 2)), 1.0, done, asked, "", seconds, resumed_from)


def test_a_quick_preparation_from_the_cache_goes_unmentioned():
    assert preparation_note(0.4, kmeans(50)) == ""


def test_a_slow_preparation_from_the_cache_says_only_how_long():
    assert preparation_note(3.2, kmeans(50)) == " (3.2 s of it resolving the scenario)"


def test_k_means_run_here_says_how_many_restarts_and_how_long():
    note = preparation_note(31.0, kmeans(50, seconds=28.4))
    assert note == " (31.0 s of it resolving the scenario; weighted k-means: 50 restarts in 28.4 s)"
    resumed = preparation_note(12.0, kmeans(50, seconds=10.4, resumed_from=42))
    assert "weighted k-means: 8 restarts in 10.4 s, after the 42 cached" in resumed


def test_a_budget_cut_reference_is_said_on_first_use_and_from_the_cache_however_quick():
    first = preparation_note(63.5, kmeans(42, seconds=61.2))
    assert "weighted k-means: 42 restarts in 61.2 s" in first
    assert "the k-means reference is the best of 42 of 50 restarts" in first
    cached = preparation_note(0.2, kmeans(42))
    expected = (
        "the k-means reference is the best of 42 of 50 restarts: truth.kmeans_budget_s cut them, and 0 finishes them"
    )
    assert cached == f" ({expected})"


@pytest.mark.parametrize(("share", "said"), [(None, False), (0.0, False), (0.009, False), (0.01, True), (0.32, True)])
def test_the_summary_says_the_hosts_cpu_steal_when_there_is_some(share, said):
    out = io.StringIO()
    print_report(RunReport(run_id="r", outcome="converged", steal_share=share, wall_s=1.0), out)
    assert ("host CPU steal" in out.getvalue()) is said
    if said:
        assert f"{share:.0%} of the CPU time wanted here went to other guests of the hypervisor" in out.getvalue()


def test_auto_plans_with_the_steal_seen_while_preparing(tmp_path, monkeypatch):
    """The launcher hands the steal of its preparation to the choice, and says it in the auto line."""
    costs = Costs(robots=100, cores=2, dt=0.05, step_ms=1.0, world_ms=30.0, probe_ms=10.0)
    monkeypatch.setattr(launcher, "measure_costs", lambda path, cache: (costs, True))
    monkeypatch.setattr(launcher, "host_probe_ms", lambda rounds=7: 10.0)
    readings = iter([CpuTimes(busy=1000, steal=0), CpuTimes(busy=1700, steal=300)])
    monkeypatch.setattr(launcher, "read_cpu_times", lambda: next(readings))
    lines: list[str] = []
    run = Launcher(small_scenario("network.speedup='auto'"), logs_dir=tmp_path, run_id="steal", progress=lines.append)
    run.prepare()
    speedup, why = choose_speedup(costs, 10.0, steal=0.3)
    assert speedup < choose_speedup(costs, 10.0)[0] and run.report.speedup == speedup
    assert f"network.speedup auto: {speedup:g} ({why}; cached)" in lines
    assert "stealing 30% of the CPU, so 1.40 cores" in why
