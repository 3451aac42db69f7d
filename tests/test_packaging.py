"""The package as a user installs it: ``python -m build`` makes an sdist and a wheel, and the wheel,
installed alone into a fresh virtual environment, runs ``rac --version`` and a one-second lockstep run
from outside the checkout (package data left out of the wheel, like the default scenario or the Foxglove
layout, fails here). Its dependencies are this environment's, seen through a .pth file, so the test needs
no network but the build's own."""

from __future__ import annotations

import json
import shutil
import site
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from conftest import SMALL

from protocol.version import VERSION

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    done = subprocess.run(list(args), cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert done.returncode in (0, 3), f"{args}: exit {done.returncode}\n{done.stderr[-3000:]}"
    return done


SKIP = (".git", ".venv", "venv", "logs", "build", "dist", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis")


@pytest.fixture(scope="module")
def dist(tmp_path_factory) -> Path:
    """The sdist and the wheel, built from a copy of the checkout: a build writes build/ and *.egg-info
    beside its sources, and a test writes nothing into the checkout."""
    out, source = tmp_path_factory.mktemp("dist"), tmp_path_factory.mktemp("source") / "project"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(*SKIP))
    run(sys.executable, "-m", "build", "--sdist", "--wheel", "--outdir", str(out), str(source), cwd=out, timeout=900)
    return out


@pytest.mark.processes
def test_the_wheel_holds_the_package_data_and_its_metadata(dist):
    (wheel,) = dist.glob("robust_adaptive_coverage-*.whl")
    assert wheel.name.startswith(f"robust_adaptive_coverage-{VERSION}-")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"world/scenarios/default.toml", "world/foxglove/layout.json", "protocol/version.py"} <= names
    meta = zipfile.ZipFile(wheel).read(f"robust_adaptive_coverage-{VERSION}.dist-info/METADATA").decode()
    assert f"Version: {VERSION}" in meta and "License-Expression: MIT" in meta and "Requires-Dist: pandas" in meta
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert len(declared) == meta.count("Requires-Dist:") - meta.count("extra ==")
    (sdist,) = dist.glob("robust_adaptive_coverage-*.tar.gz")
    assert sdist.stat().st_size > 10_000


@pytest.mark.processes
def test_the_wheel_alone_in_a_fresh_environment_runs(dist, tmp_path):
    (wheel,) = dist.glob("robust_adaptive_coverage-*.whl")
    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", str(venv), cwd=tmp_path)
    python = venv / "bin" / "python"
    purelib = run(str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=tmp_path)
    run(str(python), "-m", "pip", "install", "--no-deps", "--no-index", str(wheel), cwd=tmp_path)
    here = [p for p in site.getsitepackages() if Path(p).is_dir()]  # after the install: pip must not see ours
    (Path(purelib.stdout.strip()) / "deps-of-the-test.pth").write_text("\n".join(here) + "\n")  # after its own
    where = run(str(python), "-c", "import world, protocol; print(world.__file__)", cwd=tmp_path).stdout
    assert where.startswith(str(venv)), where  # the wheel's copy, not this checkout's
    rac = str(venv / "bin" / "rac")
    assert run(rac, "--version", cwd=tmp_path).stdout == f"rac {VERSION} (log format 2)\n"
    overrides = [x for o in [*SMALL, "run.duration=1"] for x in ("-s", o)]
    done = run(rac, "lockstep", *overrides, "--json", "--log", str(tmp_path / "one.mcap"), cwd=tmp_path)
    assert json.loads(done.stdout)["end_time"] == pytest.approx(1.0)
    shown = run(rac, "inspect", str(tmp_path / "one.mcap"), cwd=tmp_path).stdout
    assert f"written by rac {VERSION}" in shown and "layout.json" in shown  # the layout ships with the wheel
    assert "[run]" in run(rac, "config", cwd=tmp_path).stdout
