"""A plugin that raises or breaks the interface's rules mid-run: one line naming it, status 1, and the log
of what ran before still readable (lockstep); the run failed, naming the robot (processes)."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL, rac_in_process

from agents import plugins
from agents.guard import AlgorithmFailure, guard
from agents.paper import STANDARD
from protocol.records import CommandMsg, Observation, Point2
from world.analysis.runlog import read_run

HOSTILE = """
import math
from msgspec.structs import replace
from agents.paper import PaperAlgorithm, STANDARD
from protocol.records import CommandMsg, Point2


class Hostile(PaperAlgorithm):
    def configure(self, setup, params):
        return STANDARD.configure(setup, params)

    def on_observation(self, config, state, obs, now):
        state, out = super().on_observation(config, state, obs, now)
        if obs.tick == 5 and obs.robot == 1:
            {act}
        return state, out


ALGORITHM = Hostile("hostile", "breaks a rule at tick 5", STANDARD.properties)
"""

ACTS = {
    "raises": ('raise ValueError("boom")', "on_observation of robot 1 raised ValueError: boom"),
    "exits": ("raise SystemExit(0)", "on_observation of robot 1 raised SystemExit"),
    "returns-none": ("return None", "on_observation of robot 1 returned NoneType None, expected (state, [records])"),
    "spoofs": (
        "out = [replace(m, robot=0) if isinstance(m, CommandMsg) else m for m in out]",
        "on_observation of robot 1 sent a record as robot 0",
    ),
    "no-command": (
        "out = [m for m in out if not isinstance(m, CommandMsg)]",
        "on_observation of robot 1 sent 0 commands and 1 RobotStateMsg records, expected one of each",
    ),
    "huge-velocity": (  # finite, but what every process's receiver refuses: lockstep refuses it too
        "out = [replace(m, velocity=Point2(1e300, 0.0)) if isinstance(m, CommandMsg) else m for m in out]",
        "robot 1 sent command.velocity: expected components of at most 1e6",
    ),
    "hangs": ("__import__('time').sleep(60)", "on_observation of robot 1 has not returned in 10 s"),
    "nan-velocity": (
        "out = [replace(m, velocity=Point2(math.nan, 0.0)) if isinstance(m, CommandMsg) else m for m in out]",
        "on_observation of robot 1 raised WireError: CommandMsg.velocity: expected finite numbers",
    ),
}


@pytest.fixture
def hostile(tmp_path, monkeypatch, request):
    act, _ = ACTS[request.param]
    site = tmp_path / "site"
    site.mkdir()
    module = f"hostile_{request.param.replace('-', '_')}"  # a module of its own: one import per case
    (site / f"{module}.py").write_text(textwrap.dedent(HOSTILE).replace("{act}", act))
    info = site / "hostile-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hostile\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[rac.algorithms]\nhostile = {module}:ALGORITHM\n")
    monkeypatch.syspath_prepend(str(site))
    plugins.forget()
    yield request.param
    plugins.forget()


@pytest.mark.parametrize("hostile", [a for a in ACTS if a != "hangs"], indirect=True)  # lockstep has no watch
def test_a_plugin_breaking_a_rule_mid_run_is_one_line_and_the_log_before_it_is_kept(hostile, tmp_path):
    log = tmp_path / "hostile.mcap"
    overrides = [x for o in [*SMALL, "algorithm.kind=hostile", "run.duration=5"] for x in ("-s", o)]
    done = rac_in_process("lockstep", *overrides, "--log", str(log))
    said = ACTS[hostile][1]
    assert done.returncode == 1, (done.returncode, done.stderr)
    *progress, last = done.stderr.splitlines()
    assert last.startswith(f"rac: error: algorithm hostile: {said}"), done.stderr
    assert all(line.startswith("t=") for line in progress) and "Traceback" not in done.stderr
    run = read_run(log)  # finished with what it holds: ticks 0-4 of every robot, readable
    assert run.damage.ok, run.damage.describe()
    assert len(run.state_table.robot) >= 4 * 5
    inspected = rac_in_process("inspect", str(log))
    assert inspected.returncode == 0, inspected.stderr


class _Raises:
    """A stand-in algorithm whose every method raises (the guard reads its name)."""

    name = "raiser"
    state = STANDARD.state

    def __getattr__(self, method):
        def raises(*_args):
            raise RuntimeError("line one\nline two")

        return raises


def test_what_a_method_raises_is_said_in_one_line_naming_it():
    g = guard(_Raises())
    with pytest.raises(AlgorithmFailure) as caught:
        g.next_deadline(None, None, 0.0, 3)
    assert str(caught.value) == "algorithm raiser: next_deadline of robot 3 raised RuntimeError: line one\\nline two"
    with pytest.raises(AlgorithmFailure, match="^algorithm raiser: estimate raised RuntimeError"):
        g.estimate(None, None, None, None)
    assert guard(g) is g


def test_a_control_step_is_held_to_one_command_and_one_state_and_the_timer_to_none():
    class Two:
        name, state = "two", STANDARD.state

        def on_observation(self, config, state, obs, now):
            cmd = CommandMsg(robot=obs.robot, seq=0, stamp=now, tick=0, velocity=Point2(0.0, 0.0))
            return state, [cmd, cmd]

        def on_timer(self, config, state, now):
            return state, [CommandMsg(robot=2, seq=0, stamp=now, tick=0, velocity=Point2(0.0, 1.0))]

    g = guard(Two())
    obs = Observation(
        robot=2, seq=0, stamp=0.0, tick=0, position=Point2(0.5, 0.5), samples=np.zeros((0, 3)), neighbours=()
    )
    with pytest.raises(AlgorithmFailure, match="sent 2 commands and 0 RobotStateMsg records, expected one of each"):
        g.on_observation(None, None, obs, 0.0)
    with pytest.raises(AlgorithmFailure, match="on_timer of robot 2 sent a command outside a control step"):
        g.on_timer(None, None, 0.0, 2)


@pytest.mark.processes
@pytest.mark.parametrize("hostile", ["raises", "hangs"], indirect=True)
def test_a_robot_process_whose_plugin_raises_or_hangs_fails_the_run_naming_it(hostile, tmp_path):
    """Its process says the one line and exits 1 (a hung step: once the watch's 10 s have passed); the run,
    however far the others got, exits 1 and names it."""
    import os

    from conftest import REAL_RUN
    from procs import Spawned, alive, pids_of

    site = next(p for p in map(Path, sys.path) if (p / "hostile-0.1.dist-info").is_dir())
    args = ["-m", "world.cli", "run", "--logs", str(tmp_path), "--run-id", "hostile"]
    for override in [*REAL_RUN, "algorithm.kind=hostile", "run.duration=40", "run.stop_on_convergence=false"]:
        args += ["-s", override]
    spawned = Spawned()
    env = {"PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    try:
        code = spawned.start(args, log=tmp_path / "launcher.log", env=env).wait(timeout=300)
        pids = pids_of(tmp_path / "hostile.d")
    finally:
        spawned.reap()
    out = (tmp_path / "launcher.log").read_text()
    assert code == 1, out[-3000:]
    said = f"robot 1: error: algorithm hostile: {ACTS[hostile][1]}"
    assert "robot1 FAILED" in out and said in out, out[-3000:]
    assert said in (tmp_path / "hostile.d" / "robot1.log").read_text()
    assert not [name for name, pid in pids.items() if alive(pid)]
    assert read_run(tmp_path / "hostile.mcap").damage.ok


def test_an_estimate_or_parameters_of_the_wrong_shape_are_refused_naming_what_was_expected():
    class Shapes:
        name, state = "shapes", STANDARD.state

        def estimate(self, config, record, xs, ys):
            return np.zeros((3, 3))

        def basis_parameters(self, record):
            return np.zeros(2)

    g = guard(Shapes())
    with pytest.raises(
        AlgorithmFailure, match=r"^algorithm shapes: estimate gave an array of shape \(3, 3\), expected"
    ):
        g.estimate(None, None, np.zeros(5), np.zeros(4))
    assert g.basis_parameters(None).shape == (2,)  # until a world says what m is
    g.basis_size = 36
    with pytest.raises(
        AlgorithmFailure, match=r"basis_parameters gave an array of shape \(2,\), expected \(m,\) = \(36,\)"
    ):
        g.basis_parameters(None)
