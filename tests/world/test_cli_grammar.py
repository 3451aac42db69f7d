"""The command line's grammar (docs/cli.md), driven from the parser itself: every command and option is
given missing, empty, wrong-typed, negative, huge, NaN, non-ASCII and folder values, and must answer with
one line and exit 2, or accept them (``--dry-run``: checked, not run). Never a traceback. A new option is
covered without editing this test."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import pytest
from conftest import SMALL, rac_in_process
from log_edits import rewrite_log

from world.cli import NODES, build_parser
from world.cli.common import DryRun

HOSTILE = ["", "x", "-1", "0", "1e308", "99999999999999999999", "nan", "inf", "\u00e9\u00b2", "0-4,3-1", "a\nb"]
LOG_COMMANDS = {("inspect",), ("check",), ("plot",), ("bench", "inspect")}


def runnable(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> list[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """Every command that runs (``("bench", "core")``, ``("study",)``, ...) with its parser."""
    found = []
    if parser.get_default("func") is not None:
        found.append((path, parser))
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                if path == () and name in NODES:
                    continue  # these become another process (tested below)
                found += runnable(child, (*path, name))
    return found


COMMANDS = runnable(build_parser())


def options(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [
        a
        for a in parser._actions
        if a.option_strings
        and not isinstance(a, argparse._HelpAction | argparse._VersionAction | argparse._SubParsersAction)
        and "--dry-run" not in a.option_strings
    ]


def cases(path: tuple[str, ...], parser: argparse.ArgumentParser, folder: str) -> list[list[str]]:
    """(arguments) for every option and value, and for the positionals."""
    out: list[list[str]] = [[]]
    if any(a.dest == "scenario" for a in parser._actions):  # the scenario file
        out += [[value] for value in ["", folder, f"{folder}/absent.toml", "\u00e9\u00b2", "-"]]
    for action in options(parser):
        flag = action.option_strings[-1]
        if action.nargs == 0:
            out.append([flag])
            continue
        out.append([flag])  # the value missing
        out += [[flag, value] for value in [*HOSTILE, folder]]
    return out


def one_line(text: str) -> bool:
    return text.count("\n") == 1 and text.endswith("\n")


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return str(tmp_path_factory.mktemp("a-folder"))


def _call(path, args, log):
    positional = [str(log)] if path in LOG_COMMANDS else []
    scenario = (
        []
        if path in LOG_COMMANDS or not any(a.dest == "overrides" for a in COMMANDS_BY[path]._actions)
        else [x for o in SMALL for x in ("-s", o)]
    )
    return rac_in_process(*path, *positional, *args, *scenario, "--dry-run")


COMMANDS_BY = dict(COMMANDS)


@pytest.mark.parametrize("path", [p for p, _ in COMMANDS], ids=" ".join)
def test_every_option_of_every_command_answers_hostile_values_in_one_line(path, folder, lockstep_log):
    counted = 0
    for args in cases(path, COMMANDS_BY[path], folder):
        done = _call(path, args, lockstep_log)
        counted += 1
        where = f"rac {' '.join(path)} {args!r}"
        assert "Traceback" not in done.stderr + done.stdout, where + "\n" + done.stderr
        assert done.returncode in (0, 2), f"{where}: exit {done.returncode}\n{done.stderr}"
        if done.returncode == 2:
            assert one_line(done.stderr) and "error: " in done.stderr, f"{where}: {done.stderr!r}"
        else:
            assert "rac: would " in done.stderr, f"{where}: {done.stderr!r}"
    assert counted >= 1


@pytest.mark.parametrize("path", sorted(LOG_COMMANDS), ids=" ".join)
def test_a_log_argument_that_is_no_log_is_refused_in_one_line(path, folder, tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n not really")
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    for log in ("", folder, str(tmp_path / "absent.mcap"), str(garbage), str(fifo), "\u00e9\u00b2"):
        done = rac_in_process(*path, log, "--dry-run")
        assert done.returncode == 2 and one_line(done.stderr) and "Traceback" not in done.stderr, (log, done.stderr)


def test_the_cases_number_in_the_thousands():
    total = sum(len(cases(p, parser, "/tmp")) for p, parser in COMMANDS)
    assert len(COMMANDS) >= 18 and total >= 900, (len(COMMANDS), total)


def test_every_command_says_its_figures_as_json_and_can_be_checked_without_running():
    for path, parser in COMMANDS:
        flags = {f for a in parser._actions for f in a.option_strings}
        assert {"--json", "--dry-run", "-v", "-q"} <= flags, path


@pytest.mark.parametrize("line", [["-v", "lockstep"], ["lockstep", "-v"], ["-q", "lockstep", "-s", "run.seed=3"]])
def test_global_options_go_anywhere_on_the_line(line):
    done = rac_in_process(*line, *[x for o in SMALL for x in ("-s", o)], "--dry-run")
    assert done.returncode == 0 and done.stderr.startswith("rac: would run 4 robots in lockstep"), done.stderr


def test_a_node_command_after_a_global_option_becomes_that_process():
    """``rac -v robot`` ended in AttributeError: 'Namespace' object has no attribute 'func'."""
    done = subprocess.run(
        [sys.executable, "-m", "world.cli", "-v", "robot", "--help"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0 and "--connect" in done.stdout and "Traceback" not in done.stderr


def test_the_dry_run_checks_and_runs_nothing(tmp_path):
    done = rac_in_process("lockstep", "--log", str(tmp_path / "x.mcap"), "--dry-run")
    assert done.returncode == 0 and not (tmp_path / "x.mcap").exists()
    done = rac_in_process("compare", "--out", str(tmp_path / "cmp"), "--dry-run")
    assert done.returncode == 0 and not (tmp_path / "cmp").exists()
    with pytest.raises(DryRun):
        from world.cli.common import begin

        begin(argparse.Namespace(dry_run=True), "nothing")


def test_json_is_one_document_on_stdout_and_progress_is_on_stderr():
    done = rac_in_process("lockstep", "--json", *[x for o in [*SMALL, "run.duration=3"] for x in ("-s", o)])
    assert done.returncode in (0, 3), done.stderr
    figures = json.loads(done.stdout)  # the whole of stdout: one document
    assert isinstance(figures["cost_ratio"], float) and "t=" in done.stderr and "t=" not in done.stdout


# ----------------------------------------------------------------------------- the exit statuses, one each


def _small(*extra: str) -> list[str]:
    return [x for o in [*SMALL, *extra] for x in ("-s", o)]


def test_exit_0_done_and_3_time_limit():
    assert rac_in_process("lockstep", *_small()).returncode == 0
    assert rac_in_process("lockstep", *_small("run.duration=2")).returncode == 3


def test_exit_2_bad_input_and_only_that(tmp_path):
    for args in (
        ["lockstep", "-s", "robots.count=0"],
        ["lockstep", "--log", str(tmp_path)],
        ["inspect", str(tmp_path)],
    ):
        done = rac_in_process(*args)
        assert done.returncode == 2 and one_line(done.stderr), (args, done.stderr)


def test_exit_1_an_error_met_after_the_work_started(monkeypatch):
    """A scenario error found by the work itself (here, planted where the LP would be) is a failure: the
    input passed every check before the work began."""
    from protocol.errors import ConfigError
    from world.sim import truth

    def failing(*_args, **_kwargs):
        raise ConfigError("truth.lp_resolution", "a grid the LP can solve", 30)

    monkeypatch.setattr(truth, "compute_truth", failing)
    done = rac_in_process("lockstep", *_small())
    assert done.returncode == 1 and done.stderr.startswith("rac: error: truth.lp_resolution"), done.stderr


def test_exit_1_a_property_false_and_4_a_property_undecided(tmp_path, lockstep_log):
    late = tmp_path / "late.mcap"  # a tour planned 2 n T after it was: the flood took too long
    rewrite_log(
        lockstep_log, late, lambda topic, obj: {**obj, "tick": obj["tick"] + 80} if obj.get("kind") == "tour" else obj
    )
    done = rac_in_process("check", str(late), "--only", "flood-latency")
    assert done.returncode == 1 and "false" in done.stdout, done.stdout
    early = tmp_path / "early.mcap"  # ended before any tour was planned
    assert rac_in_process("lockstep", *_small("run.duration=1"), "--log", str(early)).returncode in (0, 3)
    done = rac_in_process("check", str(early), "--only", "tours-cover-centres")
    assert done.returncode == 4 and "unknown" in done.stdout, done.stdout
    standard = tmp_path / "standard.mcap"  # a property its algorithm does not claim decides nothing
    assert rac_in_process(
        "lockstep", *_small("run.algorithm=standard", "run.duration=5"), "--log", str(standard)
    ).returncode in (0, 3)
    done = rac_in_process("check", str(standard), "--only", "tours-cover-centres")
    assert done.returncode == 0 and "not applicable" in done.stdout, done.stdout


@pytest.mark.processes
def test_exit_130_interrupted(tmp_path):
    import signal

    from procs import Spawned

    spawned = Spawned()
    try:
        proc = spawned.start(
            ["-m", "world.cli", "lockstep", *_small("run.duration=600", "run.stop_on_convergence=false")],
            log=tmp_path / "out.log",
        )
        from world.experiments.multihost import wait_for_output

        wait_for_output(proc, tmp_path / "out.log", "t=  5.00s", timeout=120)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130
    finally:
        spawned.reap()
    assert "rac: interrupted" in (tmp_path / "out.log").read_text()


def test_an_interrupt_while_rac_loads_its_commands_is_exit_130_in_one_line(monkeypatch, capsys):
    import world.cli
    from protocol.lifecycle import ExitStatus

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(world.cli, "build_parser", interrupted)  # Ctrl-C while the commands' modules load
    assert world.cli.main(["lockstep"]) == world.cli.INTERRUPTED == ExitStatus.INTERRUPTED
    assert capsys.readouterr().err == "rac: interrupted\n"


def test_an_interrupt_that_went_through_a_nested_pyrun_call_still_exits_130(tmp_path):
    """CPython remembers a KeyboardInterrupt that left a nested ``PyRun_*`` call (scipy's import makes one)
    and, unless the flag is reset, a ``python -m`` process ends by SIGINT (-2) though ``rac`` caught it."""
    import subprocess
    import sys

    (tmp_path / "interrupted_rac.py").write_text(
        "import ctypes, sys\n"
        "import world.cli\n"
        "def interrupted():\n"
        "    ctypes.pythonapi.PyRun_SimpleString(b'raise KeyboardInterrupt')  # the flag is set\n"
        "    raise KeyboardInterrupt\n"
        "world.cli.build_parser = interrupted\n"
        "sys.exit(world.cli.main(['lockstep']))\n"
    )
    done = subprocess.run(
        [sys.executable, "-m", "interrupted_rac"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 130 and done.stderr.splitlines()[-1] == "rac: interrupted", done


@pytest.mark.processes
def test_lockstep_json_is_one_document_through_a_pipe():
    """``rac lockstep --json | python -c 'import json, sys; json.load(sys.stdin)'`` exits 0."""
    command = (
        f"{sys.executable} -m world.cli lockstep --json {' '.join(_small('run.duration=3'))} 2>/dev/null"
        f" | {sys.executable} -c 'import json, sys; print(json.load(sys.stdin)[\"cost_ratio\"])'"
    )
    done = subprocess.run(["bash", "-o", "pipefail", "-c", command], capture_output=True, text=True, timeout=300)
    assert done.returncode == 3 and float(done.stdout) > 0  # 3: the time limit, passed through the pipe


@pytest.mark.slow
def test_every_json_command_prints_one_document_parsed_the_same_way(tmp_path, lockstep_log):
    """Each command that computes figures, for real at the smallest size, through ``--json``: the whole of
    stdout is one JSON document (JSON Lines for the streaming bench)."""
    small = _small("run.duration=3")
    runs = {
        "config": ["config", *small],
        "lockstep": ["lockstep", *small],
        "inspect": ["inspect", str(lockstep_log)],
        "check": ["check", str(lockstep_log)],
        "plot": ["plot", str(lockstep_log), "--out", str(tmp_path / "plots")],
        "compare": ["compare", *small, "--seeds", "0", "--workers", "1", "--out", str(tmp_path / "compare")],
        "basis": ["basis", *small, "--sizes", "3,4", "--out", str(tmp_path / "basis")],
        "sweep": [
            "sweep", *small, "--param", "run.seed=0", "--seeds", "0", "--workers", "1",
            "--out", str(tmp_path / "sweep"),
        ],
        "study scale": [
            "study", "scale", *small, "--robots", "4", "--seeds", "0", "--variants", "default", "--cap-base", "3",
            "--cap-per-robot", "0", "--workers", "1", "--out", str(tmp_path / "scale"),
        ],
        "bench inspect": ["bench", "inspect", str(lockstep_log)],
    }  # fmt: skip
    for name, args in runs.items():
        done = rac_in_process(*args, "--json")
        assert done.returncode in (0, 1, 3, 4), (name, done.stderr[-2000:])
        document = json.loads(done.stdout)
        assert isinstance(document, dict) and document, name
    assert {"verdicts", "log"} <= set(json.loads(rac_in_process("check", str(lockstep_log), "--json").stdout))
