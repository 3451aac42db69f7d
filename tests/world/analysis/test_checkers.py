"""Every checker passes on a clean run and fails on one with a planted violation.

Violations are planted in the run's records, on their way into a RunLog: the same path a recorded log
takes, so a checker that passes here reads what the runtimes write."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import pytest
from conftest import Capture, rac_in_process, small_scenario
from log_edits import rewrite_log
from msgspec.structs import replace

from protocol.config import replace_in
from protocol.records import ModeEvent, TourEvent, TruthMsg
from world.analysis.checkers import CHECKS, FALSE, TRUE, UNKNOWN, Verdict, exit_status, run_checks
from world.analysis.runlog import RunLog, RunLogBuilder, read_run
from world.sim.lockstep import run_lockstep
from world.sim.resolve import resolve_scenario
from world.sim.truth import compute_truth, run_context


@pytest.fixture(scope="module")
def clean():
    s = small_scenario("run.stop_on_convergence=false", "run.duration=30")
    truth = compute_truth(s)
    capture = Capture()
    run_lockstep(s, truth, sink=capture)
    return resolve_scenario(s, truth), truth, capture


def replay(clean, change: Callable[[str, Any], Any] = lambda topic, record: record, *, scenario=None) -> RunLog:
    """The clean run's records through ``change`` (None drops one) into a RunLog."""
    s, truth, capture = clean
    builder = RunLogBuilder(scenario=scenario or s, context=run_context(truth))
    for topic, record, stamps in capture.records:
        record = change(topic, record)
        if record is not None:
            builder.add(topic, record, **stamps)
    return builder.finish()


def verdict(run: RunLog, name: str) -> Verdict:
    return CHECKS[name](run)


def test_every_checker_holds_on_a_clean_run(clean):
    results = {v.name: v for v in run_checks(replay(clean))}
    assert set(results) == set(CHECKS)
    assert {n: v.status for n, v in results.items()} == {n: TRUE for n in CHECKS}, {
        n: v.detail for n, v in results.items() if v.status != TRUE
    }
    assert exit_status(list(results.values())) == 0


def _last_truth_changed(clean, edit: Callable[[TruthMsg], TruthMsg], extra: Callable | None = None, **kw) -> RunLog:
    last = max(k for k, (topic, _, _) in enumerate(clean[2].records) if topic == "/world/truth")
    seen = {"k": -1}

    def change(topic, record):
        seen["k"] += 1
        if seen["k"] == last:
            return edit(record)
        return extra(topic, record) if extra else record

    return replay(clean, change, **kw)


def _modes_with(truth: TruthMsg, robot: int, mode: int) -> TruthMsg:
    return truth.with_robot(robot, mode=mode)


def _no_cover_event(robot: int):
    return lambda topic, r: None if isinstance(r, ModeEvent) and r.robot == robot and r.mode == "cover" else r


def test_reach_cover_fails_when_a_robot_never_covers(clean):
    run = _last_truth_changed(clean, lambda t: _modes_with(t, 1, 1), _no_cover_event(1))
    v = verdict(run, "reach-cover")
    assert v.status == FALSE and v.counterexamples == [{"robot": 1}]


def test_reach_cover_is_unknown_without_a_fault_free_tail(clean):
    faulty = replace_in(clean[0], **{"faults.loss": "bernoulli", "faults.loss_rate": 0.2})
    run = _last_truth_changed(clean, lambda t: _modes_with(t, 1, 1), _no_cover_event(1), scenario=faulty)
    assert verdict(run, "reach-cover").status == UNKNOWN


def test_stopped_at_tour_fails_when_another_robot_moves(clean):
    tour = next(r for _, r, _ in clean[2].records if isinstance(r, TourEvent))
    other = (tour.robot + 1) % clean[0].robots.count

    def change(topic, r):
        if topic == f"/world/obs/{other}" and r.tick == tour.tick + 1:
            return replace(r, position=r.position + 0.01)
        return r

    v = verdict(replay(clean, change), "stopped-at-tour")
    assert v.status == FALSE and v.counterexamples[0]["moving"] == other


def test_tours_cover_centres_fails_when_a_centre_is_left_out(clean):
    def change(topic, r):
        if isinstance(r, TourEvent) and 7 in r.centres:
            keep = [k for k, c in enumerate(r.centres) if c != 7]
            return replace(r, centres=tuple(r.centres[k] for k in keep), waypoints=r.waypoints[keep])
        return r

    v = verdict(replay(clean, change), "tours-cover-centres")
    assert v.status == FALSE and v.counterexamples == [{"centre": 7}]


def test_modes_forward_fails_on_a_mode_or_tuple_going_back(clean):
    last0 = max(r.seq for topic, r, _ in clean[2].records if topic == "/robot/0/state")
    back = lambda topic, r: replace(r, mode=0) if topic == "/robot/0/state" and r.seq == last0 else r  # noqa: E731
    assert verdict(replay(clean, back), "modes-forward").status == FALSE
    last2 = max(r.seq for topic, r, _ in clean[2].records if topic == "/robot/2/flood")
    tuple_back = lambda topic, r: (
        replace(r, modes=(0,) * len(r.modes)) if topic == "/robot/2/flood" and r.seq == last2 else r
    )
    assert verdict(replay(clean, tuple_back), "modes-forward").status == FALSE


def test_own_slot_fails_on_a_broadcast_outside_its_slot(clean):
    s = clean[0]
    shift = s.control.tdma_period / s.robots.count  # into the next robot's slot
    v = verdict(
        replay(
            clean, lambda topic, r: replace(r, stamp=r.stamp + shift) if topic == "/robot/1/flood" and r.seq == 5 else r
        ),
        "own-slot",
    )
    assert v.status == FALSE and len(v.counterexamples) == 1 and v.counterexamples[0]["robot"] == 1


def test_flood_latency_fails_when_a_robot_learns_too_late(clean):
    s = clean[0]
    tour = next(r for _, r, _ in clean[2].records if isinstance(r, TourEvent))
    late = round(2 * s.robots.count * s.control.tdma_period / s.run.dt)
    v = verdict(replay(clean, lambda topic, r: replace(r, tick=r.tick + late) if r is tour else r), "flood-latency")
    assert v.status == FALSE and v.counterexamples[0]["robot"] == tour.robot


def test_convergence_checkers_fail_on_planted_final_values(clean):
    assert verdict(_last_truth_changed(clean, lambda t: replace(t, consensus=0.1)), "consensus").status == FALSE
    errors = lambda t: t.with_robot(0, centroid_error=0.2)  # noqa: E731
    assert verdict(_last_truth_changed(clean, errors), "centroids").status == FALSE
    assert verdict(_last_truth_changed(clean, lambda t: replace(t, bound=1e-3)), "bound-17").status == FALSE
    informative = verdict(_last_truth_changed(clean, lambda t: replace(t, bound=1.0)), "bound-17")
    vacuous = verdict(_last_truth_changed(clean, lambda t: replace(t, bound=100.0)), "bound-17")
    assert informative.status == vacuous.status == TRUE
    assert not informative.stats["vacuous"] and "vacuous" not in informative.detail
    largest = vacuous.stats["largest_possible"]  # max |a_hat - a| over the box, given the log's optimal a
    assert 1.0 < largest < 6 * (1.0 - 1e-3)  # below sqrt(m) (a_max - a_min): a sits inside the box
    assert vacuous.stats["vacuous"] and f"vacuous: the bound is above {largest:.3f}" in vacuous.detail


def test_cost_and_lyapunov_checkers_fail_on_a_rise(clean):
    covering = [
        k for k, (topic, r, _) in enumerate(clean[2].records) if topic == "/world/truth" and (r.modes == 2).all()
    ]
    k = covering[len(covering) // 2]

    def at(edit):
        seen = {"k": -1}

        def change(topic, r):
            seen["k"] += 1
            return edit(r) if seen["k"] == k else r

        return replay(clean, change)

    assert verdict(at(lambda t: replace(t, cost=t.cost * 1.01)), "cost-monotone").status == FALSE
    assert verdict(at(lambda t: replace(t, lyapunov=t.lyapunov * 1.001)), "lyapunov").status == FALSE


def test_neighbours_only_fails_when_a_non_neighbour_is_used(clean):
    n = clean[0].robots.count
    told = {(r.robot, r.tick): r.neighbours for topic, r, _ in clean[2].records if topic.startswith("/world/obs/")}
    target = next(
        (r.robot, r.tick)
        for topic, r, _ in clean[2].records
        if topic.endswith("/state") and len(told[(r.robot, r.tick)]) < n - 1
    )
    outsider = next(j for j in range(n) if j != target[0] and j not in told[target])
    v = verdict(
        replay(
            clean,
            lambda topic, r: (
                replace(r, used=(*r.used, outsider)) if topic.endswith("/state") and (r.robot, r.tick) == target else r
            ),
        ),
        "neighbours-only",
    )
    assert v.status == FALSE and v.counterexamples[0]["used"] == [outsider]


def test_exit_status():
    ok, no, maybe = (Verdict("a", "", TRUE, ""), Verdict("b", "", FALSE, ""), Verdict("c", "", UNKNOWN, ""))
    assert exit_status([ok]) == 0 and exit_status([ok, maybe]) == 4 and exit_status([maybe, no]) == 1


@pytest.mark.processes
def test_rac_check_on_a_real_log(real_run):
    code, _, _, path, _ = real_run
    assert code == 0
    results = {v.name: v.status for v in run_checks(read_run(path))}
    # the true cost may rise by a few 1e-3 as the robots settle on centroids of phi_hat, not of phi
    others = [n for n in CHECKS if n != "cost-monotone"]
    assert {n: results[n] for n in others} == {n: TRUE for n in others}
    proc = rac_in_process("check", str(path), "--json")
    assert proc.returncode in (0, 1, 4), proc.stderr
    data = json.loads(proc.stdout)
    assert {v["name"] for v in data["verdicts"]} == set(CHECKS)
    proc = rac_in_process("check", str(path) + ".missing")
    assert proc.returncode == 2 and "rac: error:" in proc.stderr and "Traceback" not in proc.stderr
    proc = rac_in_process("check", str(path), "--only", "nothing")
    assert proc.returncode == 2 and "--only: expected checker names among" in proc.stderr


@pytest.mark.processes
def test_planted_violations_in_a_real_log_are_found(real_run, tmp_path):
    _, _, _, path, _ = real_run
    planted_at = {}

    def change(topic, obj):
        if topic == "/robot/1/state" and obj.get("tick") == 200:
            obj["used"] = [0, 1, 2, 3]  # itself and everyone: itself at least is not a neighbour
            planted_at["state"] = True
        if topic == "/robot/2/flood" and obj.get("seq") == 30:
            obj["modes"] = [0] * len(obj["modes"])  # entries go back to partition
            obj["stamp"] += 0.4 / 4  # and it broadcast in robot 3's slot
            planted_at["flood"] = True
        return obj

    bad = tmp_path / "planted.mcap"
    rewrite_log(path, bad, change)
    assert planted_at == {"state": True, "flood": True}
    proc = rac_in_process("check", str(bad), "--json")
    assert proc.returncode == 1, proc.stderr
    verdicts = {v["name"]: v for v in json.loads(proc.stdout)["verdicts"]}
    assert verdicts["neighbours-only"]["status"] == "false"
    assert verdicts["neighbours-only"]["counterexamples"][0]["robot"] == 1
    assert verdicts["modes-forward"]["status"] == "false"
    assert verdicts["own-slot"]["status"] == "false"
    assert verdicts["own-slot"]["counterexamples"][0]["robot"] == 2


def test_a_rise_of_the_true_cost_is_observed_and_decides_nothing(clean):
    """The paper promises V (eq 18) non-increasing, not the true cost: a planted rise of the true cost at
    the end is said (false), as an observation, and rac check's exit status stays what the properties say."""
    risen = _last_truth_changed(clean, lambda t: replace(t, cost=t.cost * 1.5))
    verdicts = run_checks(risen)
    cost = next(v for v in verdicts if v.name == "cost-monotone")
    assert cost.status == FALSE and cost.kind == "observation" and cost.as_dict()["kind"] == "observation"
    properties = [v for v in verdicts if v.kind == "property"]
    assert exit_status(verdicts) == exit_status(properties)
    assert {v.kind for v in verdicts} == {"property", "observation"}


def test_a_liveness_failure_is_unknown_when_the_log_does_not_show_the_run_end(clean):
    def never_covers(topic, record):
        return _no_cover_event(1)(topic, record)

    planted = _last_truth_changed(clean, lambda t: _modes_with(t, 1, 1), never_covers)
    assert {v.name: v.status for v in run_checks(planted)}["reach-cover"] == FALSE  # the run's end is in the log

    def and_no_final_status(topic, record):
        return None if topic == "/world/status" and record.status == "done" else never_covers(topic, record)

    stopped = _last_truth_changed(clean, lambda t: _modes_with(t, 1, 1), and_no_final_status)
    v = {v.name: v for v in run_checks(stopped)}["reach-cover"]
    assert v.status == UNKNOWN and "no final status" in v.detail, v.detail
    assert exit_status(list({v.name: v for v in run_checks(stopped)}.values())) == 4


def test_rac_check_on_a_cut_log_says_unknown_not_false(lockstep_log, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(lockstep_log.read_bytes()[: lockstep_log.stat().st_size // 2])
    done = rac_in_process("check", str(cut), "--json")
    verdicts = {v["name"]: v for v in json.loads(done.stdout)["verdicts"]}
    assert done.returncode == 4, done.stdout
    assert not [v for v in verdicts.values() if v["status"] == FALSE], verdicts
    said = [v["detail"] for v in verdicts.values() if v["status"] == UNKNOWN]
    assert any("the log is cut at t = " in d for d in said), said
    whole = rac_in_process("check", str(lockstep_log), "--json")
    assert whole.returncode == 0, whole.stdout
