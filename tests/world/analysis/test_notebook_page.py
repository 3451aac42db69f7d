"""docs/notebook.md, run as it is written: its Python blocks in order, on a log the test records; and the
DataFrames' columns against the page's table, and against the typed arrays they are made from."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from world.analysis import frames
from world.analysis.runlog import RunLog, read_run

PAGE = Path(__file__).resolve().parents[3] / "docs" / "notebook.md"


def blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", PAGE.read_text(), flags=re.S)


def test_the_page_runs_as_written(lockstep_log, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "run.mcap").symlink_to(lockstep_log)
    namespace: dict = {}
    for code in blocks():
        exec(compile(code, str(PAGE), "exec"), namespace)
    assert (tmp_path / "cost.png").stat().st_size > 10_000
    assert isinstance(namespace["states"], pd.DataFrame) and len(namespace["states"]) > 100
    assert namespace["per_phase"].columns.tolist()[0] == "partition"


def test_the_frames_have_the_columns_the_page_lists(lockstep_log):
    run = read_run(lockstep_log)
    rows = re.findall(r"^\| `(\w+)\(\)` \| [^|]+ \| ([^|]+) \|$", PAGE.read_text(), flags=re.M)
    assert {name for name, _ in rows} == {"states", "commands", "truth", "robot_truth", "events", "floods", "faults"}
    for name, listed in rows:
        named = set(re.findall(r"\w+", listed))
        for column in getattr(run, name)().columns:
            if name == "events" and column not in named:  # "the runtime figures", named as a group
                assert column.endswith(("cpu_s", "_ms", "_mb")) or column in ("steps", "received", "sent"), column
                continue
            assert column in named, f"{name}(): {column} is not on the page"


def test_the_frames_hold_what_the_arrays_hold(lockstep_log):
    run = RunLog(lockstep_log)
    s = run.states()
    np.testing.assert_array_equal(s[["x", "y"]].to_numpy(), run.state_table.position)
    assert (s["t_s"] == s["tick"] * run.dt).all()
    assert s.groupby("robot")["tick"].is_monotonic_increasing.all()
    assert list(s["mode"].cat.categories) == ["partition", "explore", "cover"]
    truth = run.truth()
    np.testing.assert_array_equal(truth["cost"].to_numpy(), run.truth_series.cost)
    per_robot = run.robot_truth()
    assert len(per_robot) == len(truth) * run.n
    last = per_robot[per_robot["t_s"] == truth["t_s"].iloc[-1]]
    np.testing.assert_array_equal(last["l2"].to_numpy(), run.truth_series.errors["l2"][-1])
    c = run.commands()
    assert len(c) == run.channels["/robot/0/cmd"].count * run.n  # every command, no fault injection here
    e = run.events()
    assert set(e["kind"]) >= {"mode", "tour"} and e.loc[e["kind"] == "tour", "waypoints"].gt(0).all()
    f = run.floods()
    assert f["least"].isin(["partition", "explore", "cover"]).all() and (f["explore"] <= run.n).all()
    assert len(run.faults()) == 0 and list(run.faults().columns)[-1] == "lost"


def test_a_comparison_and_a_sweep_read_as_frames():
    document = {
        "runs": [
            {"algorithm": "robust", "seed": 0, "metrics": {"cost_ratio": 1.02, "l2": 0.03}},
            {"algorithm": "robust", "variant": "l2", "seed": 0, "metrics": {"cost_ratio": 1.01, "l2": 0.01}},
        ]
    }
    table = frames.comparison(document)
    assert table.groupby("variant")["cost_ratio"].mean().to_dict() == {"": 1.02, "l2": 1.01}
    assert frames.sweep({"runs": [{"seed": 0, "faults.loss_rate": 0.1, "valid": True}]})["faults.loss_rate"][0] == 0.1


def test_a_frame_of_a_file_that_is_no_comparison_is_refused(tmp_path):
    from protocol.errors import WireError

    bad = tmp_path / "metrics.json"
    bad.write_text("[" * 100_000)
    with pytest.raises(WireError):
        frames.comparison(bad)
