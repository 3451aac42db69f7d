"""Every checker passes on a clean run and fails on one with a planted violation."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import pytest
from conftest import small_scenario

from world.analysis.checkers import CHECKS, FALSE, TRUE, UNKNOWN, check_trace, exit_status
from world.sim.lockstep import run_lockstep
from world.analysis.legacy_trace import trace_from_lockstep, trace_from_log
from world.sim.truth import compute_truth


@pytest.fixture(scope="module")
def clean():
    s = small_scenario("run.stop_on_convergence=false", "run.duration=30")
    truth = compute_truth(s)
    return trace_from_lockstep(run_lockstep(s, truth), truth)


def verdict(trace, name):
    return CHECKS[name](trace)


def test_every_checker_holds_on_a_clean_run(clean):
    results = {v.name: v for v in check_trace(clean)}
    assert set(results) == set(CHECKS)
    assert {n: v.status for n, v in results.items()} == {n: TRUE for n in CHECKS}, \
        {n: v.detail for n, v in results.items() if v.status != TRUE}
    assert exit_status(list(results.values())) == 0


def planted(clean, **changes):
    t = copy.deepcopy(clean)
    for key, value in changes.items():
        setattr(t, key, value)
    return t


def test_reach_cover_fails_when_a_robot_never_covers(clean):
    modes = clean.modes.copy()
    modes[-1][1] = 1
    events = [e for e in clean.events if not (e["robot"] == 1 and e["event"] == "mode" and e["data"]["mode"] == "cover")]
    v = verdict(planted(clean, modes=modes, events=events), "reach-cover")
    assert v.status == FALSE and v.counterexamples == [{"robot": 1}]


def test_reach_cover_is_unknown_without_a_fault_free_tail(clean):
    from protocol.config import replace_in
    modes = clean.modes.copy()
    modes[-1][1] = 1
    events = [e for e in clean.events if not (e["robot"] == 1 and e["event"] == "mode" and e["data"]["mode"] == "cover")]
    faulty = replace_in(clean.scenario, **{"faults.loss": "bernoulli", "faults.loss_rate": 0.2})
    v = verdict(planted(clean, modes=modes, events=events, scenario=faulty), "reach-cover")
    assert v.status == UNKNOWN


def test_stopped_at_tour_fails_when_another_robot_moves(clean):
    tour = next(e for e in clean.events if e["event"] == "tour")
    positions = {k: p.copy() for k, p in clean.positions.items()}
    other = (tour["robot"] + 1) % clean.n
    positions[tour["tick"] + 1][other] += 0.01
    v = verdict(planted(clean, positions=positions), "stopped-at-tour")
    assert v.status == FALSE and v.counterexamples[0]["moving"] == other


def test_tours_cover_centres_fails_when_a_centre_is_left_out(clean):
    events = copy.deepcopy(clean.events)
    for e in events:
        if e["event"] == "tour":
            e["data"]["centres"] = [c for c in e["data"]["centres"] if c != 7]
    v = verdict(planted(clean, events=events), "tours-cover-centres")
    assert v.status == FALSE and v.counterexamples == [{"centre": 7}]


def test_modes_forward_fails_on_a_mode_or_tuple_going_back(clean):
    states = copy.deepcopy(clean.states)
    last = max(i for i, s in enumerate(states) if s["robot"] == 0)
    states[last]["mode"] = 0  # robot 0's final state says partition
    assert verdict(planted(clean, states=states), "modes-forward").status == FALSE
    floods = copy.deepcopy(clean.floods)
    mine = [f for f in floods if f["robot"] == 2]
    mine[-1]["modes"] = (0,) * clean.n
    assert verdict(planted(clean, floods=floods), "modes-forward").status == FALSE


def test_own_slot_fails_on_a_broadcast_outside_its_slot(clean):
    floods = copy.deepcopy(clean.floods)
    floods[5]["t"] += clean.period / clean.n  # into the next robot's slot
    v = verdict(planted(clean, floods=floods), "own-slot")
    assert v.status == FALSE and len(v.counterexamples) == 1


def test_flood_latency_fails_when_a_robot_learns_too_late(clean):
    events = copy.deepcopy(clean.events)
    tour = next(e for e in events if e["event"] == "tour")
    tour["t"] += 2 * clean.n * clean.period
    v = verdict(planted(clean, events=events), "flood-latency")
    assert v.status == FALSE and v.counterexamples[0]["robot"] == tour["robot"]


def test_convergence_checkers_fail_on_planted_final_values(clean):
    consensus = clean.consensus.copy()
    consensus[-1] = 0.1
    assert verdict(planted(clean, consensus=consensus), "consensus").status == FALSE
    centroid = clean.centroid_error.copy()
    centroid[-1][0] = 0.2
    assert verdict(planted(clean, centroid_error=centroid), "centroids").status == FALSE
    bound = clean.bound.copy()
    bound[-1] = 1e-3
    assert verdict(planted(clean, bound=bound), "bound-17").status == FALSE


def test_cost_and_lyapunov_checkers_fail_on_a_rise(clean):
    covering = [k for k in range(len(clean.truth_t)) if (clean.modes[k] == 2).all()]
    k = covering[len(covering) // 2]
    cost = clean.cost.copy()
    cost[k] *= 1.01
    assert verdict(planted(clean, cost=cost), "cost-monotone").status == FALSE
    lyap = clean.lyapunov.copy()
    lyap[k] *= 1.001
    assert verdict(planted(clean, lyapunov=lyap), "lyapunov").status == FALSE


def test_neighbours_only_fails_when_a_non_neighbour_is_used(clean):
    states = copy.deepcopy(clean.states)
    s = next(s for s in states if len(clean.neighbours[(s["robot"], s["tick"])]) < clean.n - 1)
    outsider = next(j for j in range(clean.n) if j != s["robot"] and j not in clean.neighbours[(s["robot"], s["tick"])])
    s["used"] = (*s["used"], outsider)
    v = verdict(planted(clean, states=states), "neighbours-only")
    assert v.status == FALSE and v.counterexamples[0]["used"] == [outsider]


def test_exit_status():
    from world.analysis.checkers import Verdict
    ok, no, maybe = (Verdict("a", "", TRUE, ""), Verdict("b", "", FALSE, ""), Verdict("c", "", UNKNOWN, ""))
    assert exit_status([ok]) == 0 and exit_status([ok, maybe]) == 2 and exit_status([maybe, no]) == 1


def test_rac_check_on_a_real_log(real_run):
    code, _, _, path, _ = real_run
    assert code == 0
    from world.analysis.runlog import read_run
    results = {v.name: v.status for v in check_trace(trace_from_log(read_run(path)))}
    # the true cost may rise by a few 1e-3 as the robots settle on centroids of phi_hat, not of phi
    assert {n: s for n, s in results.items() if n != "cost-monotone"} == {n: TRUE for n in CHECKS if n != "cost-monotone"}
    proc = subprocess.run([sys.executable, "-m", "world.cli", "check", str(path), "--json"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode in (0, 1), proc.stderr
    data = json.loads(proc.stdout)
    assert {v["name"] for v in data["verdicts"]} == set(CHECKS)
    proc = subprocess.run([sys.executable, "-m", "world.cli", "check", str(path) + ".missing"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and "rac: error:" in proc.stderr and "Traceback" not in proc.stderr


def rewrite_log(src, dst, change) -> None:
    """Copy an MCAP log message by message, letting ``change(topic, obj)`` edit decoded JSON payloads."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out)
        writer.start(profile="rac", library="test")
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, dict(m.metadata))
        for a in reader.iter_attachments():
            writer.add_attachment(create_time=a.create_time, log_time=a.log_time, name=a.name,
                                  media_type=a.media_type, data=a.data)
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id])
            obj = json.loads(msg.data)
            obj = change(channel.topic, obj)
            writer.add_message(channels[channel.id], msg.log_time, json.dumps(obj).encode(), msg.publish_time,
                               msg.sequence)
        writer.finish()


def test_planted_violations_in_a_real_log_are_found(real_run, tmp_path):
    _, _, _, path, _ = real_run
    planted_at = {}

    def change(topic, obj):
        if topic == "/robot/1/state" and obj.get("tick") == 200:
            obj["used"] = [0, 1, 2, 3]  # itself and everyone: at least one is not a neighbour
            planted_at["state"] = True
        if topic == "/robot/2/flood" and obj.get("seq") == 30:
            obj["modes"] = [0] * len(obj["modes"])  # entries go back to partition
            obj["stamp"] += 0.5 / 4  # and it broadcast in robot 3's slot
            planted_at["flood"] = True
        return obj

    bad = tmp_path / "planted.mcap"
    rewrite_log(path, bad, change)
    assert planted_at == {"state": True, "flood": True}
    proc = subprocess.run([sys.executable, "-m", "world.cli", "check", str(bad), "--json"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    verdicts = {v["name"]: v for v in json.loads(proc.stdout)["verdicts"]}
    assert verdicts["neighbours-only"]["status"] == "false"
    assert verdicts["neighbours-only"]["counterexamples"][0]["robot"] == 1
    assert verdicts["modes-forward"]["status"] == "false"
    assert verdicts["own-slot"]["status"] == "false"
    assert verdicts["own-slot"]["counterexamples"][0]["robot"] == 2
