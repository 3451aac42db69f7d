"""The grammar every ``rac`` command shares (docs/cli.md): the global options, the option types with one
meaning each, ``--json`` and ``--dry-run``, and the line between checking a command's input and doing
its work (``begin``)."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

from protocol.errors import ConfigError

MAX_WORKERS = 256


class Parser(argparse.ArgumentParser):
    """argparse, with a usage error said in one line: ``rac run: error: ...``, exit status 2, by the parser
    of the command it belongs to (an option the command does not take too: ``rac study faults: error:``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.set_defaults(_parser=self)  # the innermost command's parser is the one left in the namespace

    def parse_args(self, args: Any = None, namespace: Any = None) -> argparse.Namespace:  # type: ignore[override]
        parsed, extras = self.parse_known_args(args, namespace)
        if extras:
            getattr(parsed, "_parser", self).error(f"unrecognized arguments: {' '.join(extras)}")
        return parsed

    def error(self, message: str) -> NoReturn:
        from protocol.errors import one_line

        self.exit(2, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


def global_options(p: argparse.ArgumentParser, *, top: bool = False) -> None:
    """``-v`` and ``-q``, which go anywhere on the line: before the command or after it."""
    default = False if top else argparse.SUPPRESS  # a subcommand's parse must not reset the top level's
    group = p.add_argument_group("global options (anywhere on the line)")
    group.add_argument("-v", "--verbose", action="store_true", default=default, help="also log debug lines (stderr)")
    group.add_argument("-q", "--quiet", action="store_true", default=default, help="log warnings and errors only")


def command(
    sub: Any, name: str, text: str, *, scenario: bool = False, report: bool = False, lines: bool = False
) -> argparse.ArgumentParser:
    """A command's parser with what every command has: ``-v``/``-q``, ``--json`` (``lines``: JSON Lines) and
    ``--dry-run``; with ``scenario``, the scenario file and ``-s``; with ``report``, ``--report``."""
    p = sub.add_parser(name, help=text)
    global_options(p)
    if scenario:
        scenario_args(p)
    json_arg(p, lines=lines)
    if report:
        report_arg(p)
    dry_run_arg(p)
    return p


def json_arg(p: argparse.ArgumentParser, *, lines: bool = False) -> None:
    text = (
        "JSON Lines on stdout: one object per result, as each is measured"
        if lines
        else "the figures as one JSON document on stdout (progress stays on stderr)"
    )
    p.add_argument("--json", action="store_true", help=text)


def dry_run_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="check the arguments, scenario and paths, say what would run (stderr) and exit 0 without running",
    )


def report_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--report", metavar="FILE",
        help="also write the figures as a results page (markdown) stamped with the commit, date, CPU and this "
        "command line, e.g. docs/results/compare.md",
    )  # fmt: skip


def check_report(args: argparse.Namespace) -> None:
    """``--report``'s folder can be written (ConfigError before any work, else)."""
    from world.nodes.outputs import check_folder

    if args.report:
        check_folder(Path(args.report).parent, "--report")


def write_report(args: argparse.Namespace, title: str, body: str) -> None:
    """The results page of ``--report``, if asked for."""
    if not args.report:
        return
    from world.experiments.report import write_report as write

    progress(f"wrote {write(Path(args.report), title, body, command=getattr(args, 'command_line', ['rac']))}")


class DryRun(Exception):
    """``--dry-run``: everything is checked, and nothing is run."""


def begin(args: argparse.Namespace, plan: str, *, folders: tuple[Path, ...] = ()) -> None:
    """The command's input is checked: what follows is its work, where an error is a failure (exit 1),
    not bad input. With ``--dry-run`` it says ``plan`` and stops here; else it makes ``folders`` (checked
    already, by ``output_folder``)."""
    from world.nodes.outputs import make_folder

    if getattr(args, "dry_run", False):
        print(f"rac: would {plan}", file=sys.stderr)
        raise DryRun
    for folder in folders:
        make_folder(folder, "--out")
    args.working = True


# ----------------------------------------------------------------------------- option types


def _type(name: str, parse: Any) -> Any:
    parse.__name__ = name  # argparse names the type in its own messages
    return parse


def integer(low: int, high: int) -> Any:
    def parse(text: str) -> int:
        try:
            value = int(text, 10) if text.strip().lstrip("+-").isascii() else None
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected a whole number from {low} to {high}, got {text!r}")
        return value

    return _type("integer", parse)


def number(low: float, high: float, *, low_open: bool = False) -> Any:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        ok = math.isfinite(value) and (low < value if low_open else low <= value) and value <= high
        if not ok:
            shown = f"({low:g}, {high:g}]" if low_open else f"[{low:g}, {high:g}]"
            raise argparse.ArgumentTypeError(f"expected a number in {shown}, got {text!r}")
        return value

    return _type("number", parse)


def id_list(low: int, high: int, what: str) -> Any:
    """``0-4`` or ``0,2,5`` (or both): ``what`` in [low, high], at most 10,000 of them."""

    def parse(text: str) -> list[int]:
        out: list[int] = []
        try:
            for part in text.split(","):
                lo, sep, hi = part.partition("-")
                if not (lo.strip().isascii() and hi.strip().isascii()):
                    raise ValueError
                first, last = int(lo), int(hi) if sep else int(lo)
                if not 0 <= last - first <= 10_000:
                    raise ValueError
                out.extend(range(first, last + 1))
        except ValueError:
            out = []
        if not out or min(out) < low or max(out) > high or len(out) > 10_000:
            raise argparse.ArgumentTypeError(f"expected {what} from {low} to {high} like 0-4 or 0,2,5, got {text!r}")
        return out

    return _type(what, parse)


parse_seeds = id_list(0, 2**32 - 1, "seeds")
team_sizes = id_list(1, 1000, "team sizes")
robot_ids = id_list(0, 9999, "robot ids")
workers_arg = integer(1, MAX_WORKERS)


def port(text: str) -> int:
    value = None
    if text.isascii() and text.isdigit() and len(text) <= 5:
        value = int(text)
    if value is None or value > 65535:
        raise argparse.ArgumentTypeError(f"expected a port in 0-65535 (0: any free one), got {text!r}")
    return value


def names(allowed: tuple[str, ...], what: str) -> Any:
    """A comma-separated list of names among ``allowed``."""

    def parse(text: str) -> tuple[str, ...]:
        got = tuple(n.strip() for n in text.split(",") if n.strip())
        unknown = sorted(set(got) - set(allowed))
        if not got or unknown:
            shown = ", ".join(unknown) or repr(text)
            raise argparse.ArgumentTypeError(f"expected {what} among {', '.join(allowed)}, got {shown}")
        return got

    return _type(what, parse)


# ----------------------------------------------------------------------------- scenarios, files, output


def scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="scenario TOML file (default: the built-in defaults)")
    override_arg(p, "override a scenario key, e.g. -s robots.count=25 (repeatable)")


def override_arg(p: argparse.ArgumentParser, text: str) -> None:
    p.add_argument("-s", "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=text)


def scheduler(text: str) -> str:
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
    p.add_argument(
        "--scheduler-timeout", type=number(0.0, 3600.0, low_open=True), default=30.0, metavar="S",
        help="seconds to connect to the scheduler and hear from it (default 30)",
    )  # fmt: skip
    p.add_argument(
        "--point-timeout", type=number(0.0, 1e6, low_open=True), default=3600.0, metavar="S",
        help="the longest wait, in seconds, for the next point to finish on the scheduler (default 3600)",
    )  # fmt: skip


def scheduler_of(args: argparse.Namespace):
    """The Dask scheduler of ``--scheduler`` with its timeouts, or None."""
    from world.experiments.distributed import Scheduler

    if args.scheduler is None:
        return None
    return Scheduler(args.scheduler, args.scheduler_timeout, args.point_timeout)


def load(args: argparse.Namespace):
    """The scenario of the command line, checked whole before any work: its keys, ranges and budgets
    (``protocol.config``), its algorithm found and its parameters checked (``agents.plugins``), and its
    field, built once (a field file is read and checked here)."""
    from agents.plugins import checked
    from protocol.config import load_scenario
    from world.sim.fields import check_field

    scenario = checked(load_scenario(args.scenario, args.overrides))
    check_field(scenario, base_dir=base_dir(args))
    return scenario


def base_dir(args: argparse.Namespace) -> Path | None:
    return Path(args.scenario).resolve().parent if args.scenario else None


def output_folder(path: str | Path | None, *, kind: str = "", what: str = "--out") -> Path:
    """The folder a command will write to (``path``, or logs/<kind>-<time> when it is None), checked before
    its work starts (a compare of many minutes must not end on an unwritable --out): ConfigError (status 2)
    naming ``what``. ``begin(..., folders=...)`` makes it."""
    from world.nodes.outputs import check_folder

    folder = Path(path) if path else Path(f"logs/{kind}-{time.strftime('%Y%m%d-%H%M%S')}")
    check_folder(folder, what)
    return folder


def write_out(text: str) -> None:
    """Print, quietly accepting a reader that has gone (``rac inspect LOG | head``)."""
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def emit_json(document: Any, *, lines: bool = False) -> None:
    """One JSON document on stdout (``lines``: one compact line of JSON Lines)."""
    from protocol.wire import dumps

    write_out(dumps(document, indent=None if lines else 1) + "\n")


def print_figures(title: str, figures: dict) -> None:
    width = max(len(k) for k in figures)
    lines = [title]
    for k, v in figures.items():
        lines.append(f"  {k:<{width}}  {v:.4g}" if isinstance(v, float) else f"  {k:<{width}}  {v}")
    write_out("\n".join(lines) + "\n")


def progress(text: str) -> None:
    """A progress line: stderr, so that stdout holds only what a command computed."""
    print(text, file=sys.stderr, flush=True)


def warn_at_start(scenario, truth) -> None:
    """The one-line warning of a poorly fitting basis (world.sim.resolve.start_warning), on stderr."""
    from world.sim.resolve import start_warning

    warning = start_warning(scenario, truth)
    if warning:
        print(f"rac: {warning}", file=sys.stderr, flush=True)
