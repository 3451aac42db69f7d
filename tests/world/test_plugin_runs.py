"""A plugin's run through the tools that are the paper's: the log carries the plugin's own schema and every
message validates under it, rac check names the properties that do not apply and can still fail the ones
that do, rac inspect and rac plot read it, and a log of an algorithm not installed here is refused in one
line."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest
from conftest import Capture, rac_in_process, small_scenario
from mcap.reader import make_reader
from msgspec.structs import replace

from agents import plugins
from protocol.errors import LogReadError
from world.analysis.checkers import CHECKS, FALSE, NOT_APPLICABLE, TRUE, exit_status, run_checks
from world.analysis.runlog import RunLogBuilder, read_run
from world.experiments.runs import lockstep_to_mcap
from world.sim.lockstep import run_lockstep
from world.sim.resolve import resolve_scenario
from world.sim.truth import compute_truth, run_context

GP_RUN = ("algorithm.kind=gp", "run.duration=40", "algorithm.params.explore_s=8")


@pytest.fixture(scope="module")
def gp_log(tmp_path_factory):
    s = small_scenario(*GP_RUN)
    path = tmp_path_factory.mktemp("gp-log") / "gp.mcap"
    lockstep_to_mcap(s, compute_truth(s), path)
    return path


def test_the_log_has_the_plugins_schema_and_every_message_validates_under_it(gp_log):
    with gp_log.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert schemas["/robot/0/state"].name == "rac.gp.State" and "/robot/0/flood" not in schemas
        validators = {
            name: [draft(json.loads(s.data)) for draft in (jsonschema.Draft7Validator, jsonschema.Draft202012Validator)]
            for name, s in {s.name: s for s in schemas.values()}.items()
            if not name.startswith("foxglove.")
        }
        states = 0
        for schema, channel, message in reader.iter_messages():
            if schema.name in validators:
                for v in validators[schema.name]:
                    v.validate(json.loads(message.data))
                states += channel.topic.endswith("/state")
    assert states > 400


def test_rac_check_names_what_does_not_apply_and_judges_the_rest(gp_log):
    done = rac_in_process("check", str(gp_log))
    assert done.returncode == 0, done.stdout
    lines = [" ".join(line.split()) for line in done.stdout.splitlines()[1:]]  # status, name, detail
    na = [name for name in CHECKS if f"not applicable {name} not a property of gp" in lines]
    assert na == [n for n in CHECKS if n not in plugins.find("gp").properties]
    for name in ("reach-cover", "modes-forward", "centroids", "neighbours-only"):
        assert any(line.startswith(f"true {name} ") for line in lines), done.stdout
    verdicts = json.loads(rac_in_process("check", str(gp_log), "--json").stdout)["verdicts"]
    assert {v["name"]: v["status"] for v in verdicts}["bound-17"] == NOT_APPLICABLE


def test_rac_inspect_and_rac_plot_read_it(gp_log, tmp_path):
    text = rac_in_process("inspect", str(gp_log)).stdout
    assert "n/a  bound-17: not a property of gp" in text and "L2(phi_hat - phi) mean" in text
    done = rac_in_process("plot", str(gp_log), "--out", str(tmp_path))
    assert done.returncode == 0 and "fig3_weighting_functions.png" in done.stdout
    run = read_run(gp_log)
    assert run.algorithm.name == "gp" and run.phi_hat(0).shape == run.grid("phi").shape
    assert np.isnan(run.final_a_hat()).all()  # it has no parameters in the paper's basis


@pytest.fixture(scope="module")
def gp_clean():
    s = small_scenario(*GP_RUN, "run.stop_on_convergence=false")
    truth = compute_truth(s)
    capture = Capture()
    run_lockstep(s, truth, sink=capture)
    return resolve_scenario(s, truth), truth, capture


def replay(clean, change=lambda topic, record: record):
    s, truth, capture = clean
    builder = RunLogBuilder(scenario=s, context=run_context(truth))
    for topic, record, stamps in capture.records:
        record = change(topic, record)
        if record is not None:
            builder.add(topic, record, **stamps)
    return builder.finish()


def test_the_checkers_that_apply_can_fail_on_a_plugins_run(gp_clean):
    clean = {v.name: v.status for v in run_checks(replay(gp_clean))}
    assert {n for n, s in clean.items() if s == TRUE} == set(plugins.find("gp").properties)
    assert exit_status(run_checks(replay(gp_clean))) == 0

    def backward(topic, record):  # robot 1 drops back to explore for one state, once it covers
        if topic == "/robot/1/state" and record.mode == 2 and record.tick == 500:
            return replace(record, mode=1, phase="tour")
        return record

    told = {r.tick: r.neighbours for t, r, _ in gp_clean[2].records if t == "/world/obs/2"}
    tick, other = next((k, j) for k, near in sorted(told.items()) for j in (0, 1, 3) if k > 100 and j not in near)

    def stray(topic, record):  # robot 2 says it used a state of a robot that was not its neighbour
        if topic == "/robot/2/state" and record.tick == tick:
            return replace(record, used=tuple(sorted({*record.used, other})))
        return record

    def off_centroid(topic, record):
        if topic == "/world/truth" and record.t > 35:
            return record.with_robot(0, centroid_error=0.2)
        return record

    assert {v.name: v.status for v in run_checks(replay(gp_clean, backward))}["modes-forward"] == FALSE
    verdicts = {v.name: v for v in run_checks(replay(gp_clean, off_centroid))}
    assert verdicts["centroids"].status == FALSE and exit_status(list(verdicts.values())) == 1
    strayed = {v.name: v for v in run_checks(replay(gp_clean, stray))}["neighbours-only"]
    assert strayed.status == FALSE and strayed.counterexamples == [{"robot": 2, "tick": tick, "used": [other]}]


def test_a_log_of_an_algorithm_not_installed_here_is_refused_in_one_line(gp_log, tmp_path, monkeypatch):
    monkeypatch.setattr(plugins, "BUILTIN_NAMES", ("robust", "standard", "clairvoyant"))
    said = r"^the log's algorithm cannot be read here: algorithm.kind: expected one of robust, standard, clairvoyant "
    with pytest.raises(LogReadError, match=said):
        read_run(gp_log)
    done = rac_in_process("check", str(gp_log))
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1


def test_the_gp_learns_a_measured_field_that_is_not_in_this_repository(shared_data):
    """The chamber's PAR map (../shared/data, skipped where it is absent): the GP ends near the k-means
    optimum with an estimate better than the L-infinity-optimal reconstruction in the paper's basis."""
    from protocol.config import load_scenario
    from world.sim.lockstep import summary

    csv = shared_data / "chamber_par_palmstudio" / "par_empty_chamber_long.csv"
    s = small_scenario(
        "algorithm.kind=gp",
        "run.duration=40",
        "field.kind=samples",
        f"field.path='{csv}'",
        "field.columns=['x_cm','y_cm','par_umol_m2_s']",
        "field.select=['condition=noFelt','dist_from_lamp_cm=21']",
    )
    truth = compute_truth(s)
    result = summary(run_lockstep(s, truth), truth)
    assert result["converged"] == 1.0 and result["cost_ratio"] < 1.02 and result["l2_over_optimal"] < 0.6, result
    assert load_scenario(None).field.kind == "lamps"  # the project's own default does not read it
