"""What the CLI's subcommands share: scenario arguments, seed lists, printing."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from protocol.errors import ConfigError, Described


def scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="scenario TOML file (default: the built-in defaults)")
    override_arg(p, "override a scenario key, e.g. -s robots.count=25 (repeatable)")


def override_arg(p: argparse.ArgumentParser, text: str) -> None:
    p.add_argument("-s", "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=text)


def scheduler(text: str) -> str:
    from protocol.errors import ConfigError
    from world.experiments.distributed import check_scheduler

    try:
        return check_scheduler(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--scheduler: ")) from None


def scheduler_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scheduler",
        type=scheduler,
        metavar="tcp://HOST:PORT",
        help="run the points on this Dask distributed scheduler's workers ('local' or 'local:N': a "
        "cluster of N worker processes on this machine, made for the sweep)",
    )


def load(args: argparse.Namespace):
    """The scenario of the command line, its algorithm found and its parameters checked (ConfigError)."""
    from agents.plugins import checked
    from protocol.config import load_scenario

    return checked(load_scenario(args.scenario, args.overrides))


def base_dir(args: argparse.Namespace) -> Path | None:
    return Path(args.scenario).resolve().parent if args.scenario else None


def parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                lo, hi = part.split("-", 1)
                out.extend(range(int(lo), int(hi) + 1))
            elif part:
                out.append(int(part))
    except ValueError:
        out = []
    if not out or min(out) < 0:
        raise argparse.ArgumentTypeError(f"expected numbers like 0-4 or 0,2,5, got {text!r}")
    return out


def output_folder(path: str | Path | None, *, kind: str = "", what: str = "--out") -> Path:
    """The folder a command writes to (``path``, or logs/<kind>-<time> when it is None), made and probed
    before its work starts: a compare of many minutes must not end on an unwritable --out. Raises
    ConfigError (status 2) naming ``what``."""
    folder = Path(path) if path else Path(f"logs/{kind}-{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".rac-write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(what, "a folder this user can write", Described(f"{folder}: {exc.strerror or exc}")) from None
    return folder


def write_out(text: str) -> None:
    """Print, quietly accepting a reader that has gone (``rac inspect LOG | head``)."""
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def print_figures(title: str, figures: dict) -> None:
    width = max(len(k) for k in figures)
    print(title)
    for k, v in figures.items():
        print(f"  {k:<{width}}  {v:.4g}" if isinstance(v, float) else f"  {k:<{width}}  {v}")


def warn_at_start(scenario, truth) -> None:
    """The one-line warning of a poorly fitting basis (world.sim.resolve.start_warning), on stderr."""
    from world.sim.resolve import start_warning

    warning = start_warning(scenario, truth)
    if warning:
        print(f"rac: {warning}", file=sys.stderr, flush=True)
