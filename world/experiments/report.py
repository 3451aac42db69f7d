"""Results pages, written by the command that measures them (``--report docs/results/NAME.md``): the
figures as the command computed them, under a stamp that says where and how: the commit, the date, the
CPU model and core count, and the exact command line. No figure on such a page is typed by hand."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[2]


def commit() -> str:
    """The checkout's commit (short), marked when it has uncommitted changes; or why there is none."""
    try:
        head = subprocess.run(
            ["git", "-C", str(REPOSITORY), "rev-parse", "--short=12", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        if head.returncode != 0:
            return "unknown (not a git checkout)"
        dirty = subprocess.run(
            ["git", "-C", str(REPOSITORY), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10,
        )  # fmt: skip
        return head.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.TimeoutExpired):
        return "unknown (no git)"


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def stamp(command: list[str]) -> list[str]:
    """The stamp's markdown lines."""
    return [
        f"- command: `{shlex.join(command)}`",
        f"- commit: {commit()}",
        f"- date: {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}",
        f"- CPU: {cpu_model()}, {os.cpu_count()} cores",
    ]


def write_report(path: Path, title: str, body: str, *, command: list[str]) -> Path:
    """A results page: its title, the stamp, then the body (markdown, as the command rendered it)."""
    text = "\n".join([f"# {title}", "", "Written by the command below; do not edit by hand.", "", *stamp(command), ""])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n" + body.rstrip() + "\n", encoding="utf-8")
    return path
