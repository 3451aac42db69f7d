"""docs/tutorial-plugin.md, run: its files are examples/lloyd's, the package is installed the way pip lays it
out (the module and a dist-info folder with the entry points its pyproject.toml declares), and each ``rac``
command of the page runs in a process of its own on a small scenario. Without the dist-info, the same module
on the path is not found: the entry point is what finds it."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from conftest import SMALL

pytestmark = pytest.mark.processes

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "tutorial-plugin.md"
EXAMPLE = ROOT / "examples" / "lloyd"


def blocks() -> list[tuple[str, str]]:
    """(language, text) of each fenced block of the page."""
    return re.findall(r"^```(\w*)\n(.*?)^```", PAGE.read_text(), flags=re.S | re.M)


def commands() -> list[list[str]]:
    return [
        shlex.split(line[2:])
        for lang, text in blocks()
        if not lang
        for line in text.splitlines()
        if line.startswith("$ ")
    ]


def install(site: Path, *, with_entry_points: bool = True) -> None:
    """What ``pip install ./examples/lloyd`` leaves in site-packages: the package, and its dist-info with the
    entry points of its pyproject.toml (built here: the suite runs offline, without build isolation)."""
    project = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]
    shutil.copytree(EXAMPLE / "rac_lloyd", site / "rac_lloyd")
    if not with_entry_points:
        return
    info = site / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n")
    lines = [
        f"[{group}]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items())
        for group, eps in project["entry-points"].items()
    ]
    (info / "entry_points.txt").write_text("\n".join(lines))


def rac(args: list[str], site: Path, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(site)}
    small = [] if args[0] in ("check", "config") else [a for o in SMALL for a in ("-s", o)]
    seeds = ["--seeds", "0", "--workers", "1"] if args[0] == "compare" else []
    return subprocess.run(
        [sys.executable, "-P", "-m", "world.cli", *args, *small, *seeds],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def test_the_pages_files_are_the_examples():
    shown = {text.splitlines()[0].removeprefix("# file: "): text for _, text in blocks() if text.startswith("# file: ")}
    assert sorted(shown) == ["examples/lloyd/pyproject.toml", "examples/lloyd/rac_lloyd/__init__.py"]
    for path, text in shown.items():
        assert (ROOT / path).read_text() == text, f"{path} differs from the tutorial's"


def test_the_tutorial_runs_and_the_entry_point_is_what_finds_the_plugin(tmp_path):
    listed = commands()
    assert [c[0] for c in listed] == ["pip", "rac", "rac", "rac", "rac"]
    (said,) = [text.strip() for lang, text in blocks() if lang == "text"]  # what the page says a user sees
    bare, site = tmp_path / "bare", tmp_path / "site"
    bare.mkdir(), site.mkdir()
    install(bare, with_entry_points=False)  # importable as rac_lloyd, but no entry point names it
    refused = rac(listed[-1][1:], bare, tmp_path)
    assert refused.returncode == 2 and refused.stderr.strip().splitlines() == [said]
    assert said.startswith("rac: error: algorithm.kind: expected one of robust, standard") and said.endswith("'lloyd'")
    install(site)
    for command in listed[1:]:
        done = rac(command[1:], site, tmp_path)
        assert done.returncode == 0, (command, done.stdout[-2000:], done.stderr[-2000:])
        if command[1] == "config":
            assert "[algorithm.params]\n# where the guess of phi peaks\ncentre = [0.5, 0.5]" in done.stdout
        if command[1] == "check":
            lines = done.stdout.splitlines()
            assert sum("not applicable" in line for line in lines) == 8
            assert all(f"true           {name}" in done.stdout for name in ("reach-cover", "centroids"))
    metrics = json.loads(next(tmp_path.glob("logs/compare-*/metrics.json")).read_text())
    assert {r["algorithm"] for r in metrics["runs"]} == {"lloyd", "gp", "clairvoyant"}
    assert metrics["scenario"]["algorithm"]["params"]["centre"] == [0.15, 0.15]
    by = {r["algorithm"]: r["metrics"] for r in metrics["runs"]}
    assert by["clairvoyant"]["cost_ratio"] <= by["lloyd"]["cost_ratio"]  # a guess is no better than knowing
    assert by["lloyd"]["l2_over_optimal"] > 2 * by["gp"]["l2_over_optimal"]  # and much worse than learning
