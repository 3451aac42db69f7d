"""Where runs and commands write: checked before any work starts (one line, exit 2, when refused), and
created exclusively when the work starts, so that no run overwrites another's output."""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path
from typing import BinaryIO

from protocol.errors import ConfigError, Described, RuntimeFailure


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def check_folder(path: Path, what: str) -> None:
    """``path`` is a folder this user can write, or one that can be made: else ConfigError naming ``what``.
    Makes nothing."""
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    try:
        mode = probe.stat().st_mode
    except OSError as exc:
        raise ConfigError(what, "a folder this user can write", Described(f"{path}: {_why(exc)}")) from None
    if not stat.S_ISDIR(mode):
        got = f"{path}: {probe} is not a folder" if probe != path else f"{path}: not a folder"
        raise ConfigError(what, "a folder this user can write", Described(got))
    try:  # a probe that leaves nothing behind: access() says yes to root where mkdir says no (/proc)
        os.rmdir(tempfile.mkdtemp(prefix=".rac-probe-", dir=probe))
    except OSError as exc:
        where = f"{path}: {_why(exc)}" if probe == path else f"{path}: cannot make a folder in {probe}: {_why(exc)}"
        raise ConfigError(what, "a folder this user can write", Described(where)) from None


def check_new_file(path: Path, what: str) -> None:
    """``path`` can be made as a new file: its folder is writable (or can be made), and nothing is there."""
    if os.path.lexists(path):
        kind = "a folder" if path.is_dir() else "a file"
        raise ConfigError(what, "a path where nothing is yet (no log is ever replaced)", Described(f"{path}, {kind}"))
    check_folder(path.parent, what)


def make_folder(path: Path, what: str) -> Path:
    """``path`` made (with its parents) and probed: it is writable. Raises ConfigError naming ``what``."""
    check_folder(path, what)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".rac-write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(what, "a folder this user can write", Described(f"{path}: {_why(exc)}")) from None
    return path


def create_exclusive(path: Path) -> BinaryIO:
    """A new file at ``path``, opened for writing; RuntimeFailure if anything is there already (another run
    made it since the check): nothing is replaced."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        return path.open("xb")
    except FileExistsError:
        raise RuntimeFailure(
            f"{path} exists: another run wrote it after this one started; nothing was replaced"
        ) from None


def run_outputs(logs_dir: Path, run_id: str) -> tuple[Path, Path, Path]:
    """The log, the resolved scenario and the process folder of run ``run_id``."""
    return logs_dir / f"{run_id}.mcap", logs_dir / f"{run_id}.toml", logs_dir / f"{run_id}.d"


def check_run_outputs(logs_dir: Path, run_id: str) -> None:
    """Before a run: its folder can be written and no output of a run with this id is there."""
    check_folder(logs_dir, "--logs")
    taken = [p for p in run_outputs(logs_dir, run_id) if os.path.lexists(p)]
    if taken:
        raise ConfigError(
            "--run-id", f"an id no run in {logs_dir} has used", Described(f"{run_id!r} ({taken[0]} exists)")
        )


def claim_run(logs_dir: Path, run_id: str) -> None:
    """Hold run ``run_id``'s outputs: its process folder made exclusively (a second run of the id, started
    since the check, fails here, before any process, and replaces nothing)."""
    _, _, folder = run_outputs(logs_dir, run_id)
    try:
        logs_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RuntimeFailure(f"cannot make {logs_dir}: {_why(exc)}") from None
    try:
        folder.mkdir()
    except FileExistsError:
        raise RuntimeFailure(
            f"run id {run_id!r} is taken in {logs_dir} ({folder} exists): nothing was replaced"
        ) from None
