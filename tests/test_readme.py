"""Every command line in the code blocks of the README and of docs/ is run here, as a user would type
it: with its placeholders filled (a log, a scenario file, a free port) and, for the commands that run
experiments, a small scenario appended (a later ``-s`` wins), so that each finishes in seconds. The
commands no runner here runs whole (benchmarks, long studies) are run with ``--dry-run``: their arguments,
scenario and paths are checked as the command checks them. A command line that is neither fails the first
test."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import SHARED_DATA, SMALL
from procs import Spawned

from protocol.zenoh_transport import free_loopback_endpoint
from world.nodes.launcher import wait_for_port

pytestmark = pytest.mark.processes

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TUTORIAL = ROOT / "docs" / "tutorial-plugin.md"  # its commands need its package installed: tests/test_tutorial.py
PAGES = [README, *sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "scenarios.md" and p != TUTORIAL)]
DEPLOYMENT = ROOT / "docs" / "deployment.md"
PROMPT = re.compile(r"^(?:[\w-]+)?\$ ")  # "$ rac ..." and "host-a$ rac ..."
ENV_PREFIX = re.compile(r"^(?:[A-Z_][A-Z0-9_]*=\S+ )+")  # "RAC_ZENOH_CLIENT_EXTRA=client.json rac ..."
QUICK = ["-s", "run.duration=10", "-s", "network.speedup=4"]  # each command runs clean; nothing here is timed
COMMANDS = ("rac ", "python3 ", "python3.11 ", "pip ", "ssh ")  # what a command line of the README starts with


def readme_commands(pages: list[Path] | None = None) -> list[str]:
    """The command lines of the pages' code blocks (continuations joined, prompts and comments dropped)."""
    out = []
    for page in pages or PAGES:
        out += page_commands(page)
    return out


def page_commands(page: Path) -> list[str]:
    out, pending = [], ""
    fence = ""  # inside a code block: its opening line
    for line in page.read_text().splitlines():
        if line.startswith("```"):
            fence = "" if fence else line.strip()
            continue
        if not fence or fence == "```text":  # a text block is what a command printed
            continue
        line = pending + PROMPT.sub("", line.strip())
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        line = ENV_PREFIX.sub("", line.split("  #")[0].strip())
        if line.startswith(COMMANDS):
            out.append(line)
    return out


def covered(command: str) -> str:
    """How this file runs a README command (the key of RUNNERS), or '' if it does not."""
    words = shlex.split(command)
    if command.startswith(("python3 -m venv", "python3.11 -m venv", "pip install")):
        return "setup"  # the quick start's and the test command's installs: .ci/run runs them on a fresh clone
    if words[:1] == ["ssh"]:
        return "hosts"
    if words[0] != "rac":
        return ""
    if words[1] in ("router", "world", "recorder", "robot", "live") or (
        words[1] == "run" and "--local-robots" in words
    ):
        return "hosts"
    if words[1] == "study" and "scale" not in words:
        return "dry-run"  # the fault study takes an hour: its line is checked as it would run
    return words[1] if words[1] in RUNNERS else "dry-run"


def test_every_readme_command_is_run_here():
    commands = readme_commands()
    assert len(commands) > 10
    assert [c for c in commands if not covered(c)] == []


@pytest.fixture(scope="module")
def workspace(tmp_path_factory, lockstep_log):
    """A folder with a scenario file (my.toml), and a run's log at logs/<run-id>.mcap."""
    root = tmp_path_factory.mktemp("readme")
    scenario = [
        "[robots]",
        "count = 4",
        "[basis]",
        "per_side = 6",
        "[integration]",
        "resolution = 60",
        "[truth]",
        "lp_resolution = 30",
        "verify_resolution = 90",
        "kmeans_restarts = 5",
        "[control]",
        "tdma_period = 0.4",
    ]
    (root / "my.toml").write_text("\n".join([*(f"# {o}" for o in SMALL), *scenario]) + "\n")
    (root / "logs").mkdir()
    for name in ("example", "lockstep"):  # logs/<run-id>.mcap, and the one `rac lockstep --log` writes
        (root / "logs" / f"{name}.mcap").write_bytes(lockstep_log.read_bytes())
    return root


def run(command: str, cwd: Path, *extra: str, timeout: float = 300) -> subprocess.CompletedProcess:
    words = shlex.split(command.replace("<run-id>", "example"))
    assert words[0] == "rac"
    return subprocess.run(
        [sys.executable, "-m", "world.cli", *words[1:], *extra],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def small() -> list[str]:
    return [arg for override in SMALL for arg in ("-s", override)]


def by(kind: str, pages: list[Path] | None = None) -> list[str]:
    return [c for c in readme_commands(pages) if covered(c) == kind]


def assert_clean(done: subprocess.CompletedProcess, allowed: tuple[int, ...]) -> None:
    assert done.returncode in allowed, (done.returncode, done.stderr[-3000:], done.stdout[-2000:])
    assert "Traceback" not in done.stderr


def test_the_log_commands(workspace):
    for kind in ("inspect", "check", "plot"):
        for command in by(kind):
            assert_clean(run(command, workspace), (0, 1, 4))
    assert (workspace / "figs" / "cost.png").is_file()


def test_the_config_commands(workspace):
    for command in by("config"):
        done = run(command, workspace)
        if "robots.count=0" in command:  # the README shows this one failing, and how
            assert done.returncode == 2 and done.stderr.strip() in README.read_text()
        else:
            assert_clean(done, (0,))


@pytest.mark.realtime("lifecycle")  # its assertions hold whether or not the run keeps time
def test_the_run_commands(workspace):
    for command in by("run"):
        if command == "rac run":
            continue  # the quick start's main job: the session's real run (tests/conftest.py real_run) is it
        if command.endswith("--live"):  # a port of its own, so parallel runs cannot collide
            command += " " + free_loopback_endpoint().rsplit(":", 1)[1]
        assert_clean(run(command, workspace, *small(), *QUICK), (0, 3))


def test_the_compare_commands(workspace):
    for command in by("compare"):
        if "field.path=" in command:
            if not SHARED_DATA.is_dir():
                continue  # the chamber light map is in ../shared/data, which this machine lacks
            command = command.replace(
                "'par_empty_chamber_long.csv'",
                f"'{SHARED_DATA / 'chamber_par_palmstudio' / 'par_empty_chamber_long.csv'}'",
            )
        assert_clean(
            run(
                command,
                workspace,
                *small(),
                "-s",
                "run.duration=15",
                "--seeds",
                "0",
                "--workers",
                "1",
                "--out",
                str(workspace / "compare"),
            ),
            (0, 1),
        )


def test_the_sweep_commands(workspace):
    for command in by("sweep"):
        command = command.replace("--seeds 0-9", "--seeds 0").replace("--seeds 0-5", "--seeds 0")
        command = re.sub(r"--scheduler tcp://\S+", "--scheduler local:1", command)  # a cluster of this machine
        assert_clean(
            run(
                command,
                workspace,
                *small(),
                "-s",
                "run.duration=8",
                "--workers",
                "1",
                "--out",
                str(workspace / "sweep"),
            ),
            (0,),
        )


def test_the_study_commands(workspace):
    commands = by("study")
    assert commands
    for command in commands:  # each at n = 4 and one seed, 3 simulated s per run
        command = re.sub(r"--robots \S+", "--robots 4", command)
        command = re.sub(r"--seeds \S+", "--seeds 0", command)
        command = re.sub(r"--(cap-per-robot|workers) \S+", "", command)
        out = workspace / "scale"
        done = run(
            command, workspace, *small(), "--cap-base", "3", "--cap-per-robot", "0", "--workers", "1", "--out", str(out)
        )
        assert_clean(done, (0,))
        assert (out / "scale.md").read_text().startswith("# Scale study: 2 lockstep runs")


def test_the_lockstep_commands(workspace):
    commands = by("lockstep")
    assert commands
    for command in commands:
        for log in re.findall(r"--log (\S+)", command):  # a log is never replaced: the workspace's copy goes
            (workspace / log).unlink(missing_ok=True)
        assert_clean(run(command, workspace, *small(), "-s", "run.duration=10"), (0, 3))
        for log in re.findall(r"--log (\S+)", command):
            assert (workspace / log).stat().st_size > 10_000


def on_loopback(command: str, ports: dict[str, str]) -> list[str]:
    """A multi-host README command as one host runs it: each host's router on a port of its own, the
    routers' link on loopback TCP (no certificates here; TLS and passwords are tested in network
    namespaces by tests/world/nodes/test_multihost.py), and no client extra file."""
    words = shlex.split(command)
    host = ports["b"] if "--link-connect" in words or words[1] == "robot" else ports["a"]
    out, skip = [], False
    for w in words[1:]:
        if skip:
            skip = False
            continue
        if w == "--extra":
            skip = True
            continue
        w = re.sub(r"(tls|tcp)/10\.0\.0\.1:7448", f"tcp/127.0.0.1:{ports['link']}", w)
        out.append(w.replace("127.0.0.1:7447", f"127.0.0.1:{host}"))
    return out


@pytest.mark.realtime("lifecycle")  # its assertions hold whether or not the run keeps time
def test_the_several_hosts_recipe_on_loopback(workspace, tmp_path):
    """The README's two routers, linked, with the run's world, recorder and robots 0-3 on the first and
    the other robots joining through the second."""
    ports = {k: free_loopback_endpoint().rsplit(":", 1)[1] for k in ("a", "b", "link")}
    recipe = [on_loopback(c, ports) for c in by("hosts", [DEPLOYMENT])]
    assert [w[0] for w in recipe] == ["router", "router", "run", "robot"]
    robot = recipe[3]
    recipe += [[*robot[:-1], str(i)] for i in range(5, 6)]
    spawned = Spawned()
    try:
        procs = {}
        for k, words in enumerate(recipe):
            name = f"{words[0]}{k}"
            if words[0] == "run":
                words = [*words, *small(), *QUICK, "-s", "robots.count=6", "--logs", str(workspace / "logs")]
            procs[name] = spawned.start(["-m", "world.cli", *words], log=tmp_path / f"{name}.log", cwd=workspace)
            if words[0] == "router":
                assert wait_for_port(f"tcp/127.0.0.1:{ports['a' if k == 0 else 'b']}", 20), (
                    tmp_path / f"{name}.log"
                ).read_text()
        run_code = procs["run2"].wait(timeout=180)
        codes = {name: p.wait(timeout=60) for name, p in procs.items() if name.startswith("robot")}
    finally:
        spawned.reap()
    logs = {p.name: p.read_text()[-1500:] for p in tmp_path.glob("*.log")}
    assert run_code in (0, 3), logs
    assert all(code == 0 for code in codes.values()), (codes, logs)
    assert (workspace / "logs" / "lab1.mcap").stat().st_size > 10_000


RUNNERS = {
    "inspect": test_the_log_commands,
    "check": test_the_log_commands,
    "plot": test_the_log_commands,
    "config": test_the_config_commands,
    "run": test_the_run_commands,
    "compare": test_the_compare_commands,
    "sweep": test_the_sweep_commands,
    "lockstep": test_the_lockstep_commands,
    "study": test_the_study_commands,
}


def readme_python_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)


def test_the_readme_python_runs_on_a_log(lockstep_log):
    """The notebook lines, on a lockstep run's log: every name they use exists and reads it."""
    blocks = readme_python_blocks()
    assert blocks
    for code in blocks:
        namespace: dict = {}
        exec(code.replace("logs/<run-id>.mcap", str(lockstep_log)), namespace)  # noqa: S102 (the README's own code)
        assert "run" in namespace


def test_the_other_commands_check_out_with_dry_run(workspace):
    """What no runner above runs whole (benchmarks, the long studies) is checked as the command checks it:
    its arguments, scenario and paths, with ``--dry-run``."""
    commands = by("dry-run")
    for command in commands:
        command = command.replace("figs", str(workspace / "figs"))
        done = run(command, workspace, "--dry-run")
        assert done.returncode == 0 and "rac: would " in done.stderr, (command, done.stderr[-2000:])


# ----------------------------------------------------------------------------- the pages themselves

LINK = re.compile(r"\]\(([^)\s]+)\)")


def test_every_relative_link_of_the_readme_and_the_docs_resolves():
    checked = 0
    for page in [README, *sorted((ROOT / "docs").rglob("*.md")), ROOT / "CHANGELOG.md"]:
        for target in LINK.findall(page.read_text()):
            if re.match(r"^[a-z]+:", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#", 1)[0]).resolve()
            assert path.exists(), f"{page.relative_to(ROOT)}: {target} does not resolve"
            checked += 1
    assert checked > 30


def test_the_readme_is_a_newcomers_page():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    assert not re.search(r"20[0-9]{2}-[0-9]{2}-[0-9]{2}|this (machine|host|VM)|\\.\\./shared|[Ii]ssue", text)
    headings = [line for line in text.splitlines() if line.startswith("## ")]
    assert headings == [
        "## Requirements",
        "## Install and run",
        "## What a run writes, and the log commands",
        "## Commands",
        "## The paper's comparison",
        "## Your own algorithm",
        "## Documentation",
        "## Licence and citation",
    ]


def _first_table(text: str) -> list[str]:
    lines = text.splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith("| seeds "))
    end = next((k for k in range(start, len(lines)) if not lines[k].startswith("|")), len(lines))
    return lines[start:end]


def test_the_readmes_headline_table_is_the_generated_page():
    page = (ROOT / "docs" / "results" / "compare.md").read_text()
    assert "Written by the command below" in page and "- command: `rac compare" in page and "- commit: " in page
    assert _first_table(README.read_text()) == _first_table(page)


def test_every_rac_command_is_in_the_readmes_table():
    from world.cli import NODES, build_parser

    parser = build_parser()
    (sub,) = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    table = README.read_text().split("## Commands", 1)[1].split("## ", 1)[0]
    for name in sub.choices:
        assert f"`rac {name}" in table or (name in NODES and f"`{name}`" in table), name
