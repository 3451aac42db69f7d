"""``rac``: the command line. The grammar every command shares is in ``world.cli.common`` and docs/cli.md.

Exit status (``protocol.lifecycle.ExitStatus``), one meaning each: 0 done (a run converged, every
property holds); 1 failed (a run, a process or a property; an error met after the work started);
2 bad input or usage, found before any work; 3 a run reached its time limit without converging;
4 ``rac check``: some property undecided, none false; 130 interrupted. ``rac robot``, ``rac world``,
``rac recorder``, ``rac router`` and ``rac live`` become that process (``python -m ...``) with the
arguments as given.
"""

from __future__ import annotations

import argparse
import os
import sys

from world.cli.common import DryRun, Parser, global_options

NODES = {
    "robot": ("agents", "one robot process"),
    "world": ("world.nodes.world_process", "the world process of a run"),
    "recorder": ("world.nodes.recorder", "the recorder of a run"),
    "router": ("world.nodes.router", "the Zenoh router of a host"),
    "live": ("world.nodes.live", "a run's live Foxglove WebSocket view"),
}
INTERRUPTED = 130  # ExitStatus.INTERRUPTED, before protocol.lifecycle (and asyncio) is loaded
GLOBAL_FLAGS = ("-v", "--verbose", "-q", "--quiet")

EPILOG = """\
grammar (docs/cli.md): options go anywhere after the command, -v and -q anywhere on the line;
  --json      what a command computed, as one JSON document on stdout (JSON Lines: bench processes, bench all);
              progress and logs always go to stderr
  --dry-run   check the arguments, scenario and paths, say what would run, exit 0
  --seeds     seed lists (0-4, 0,2,5)      --robots   team sizes (10,25,50)    --workers  parallel runs
  --logs DIR  where run logs go            --log FILE  one log file            --out DIR  where results go
exit status: 0 done, 1 failed, 2 bad input or usage, 3 time limit, 4 some property undecided, 130 interrupted
"""


def build_parser() -> argparse.ArgumentParser:
    from protocol.version import LOG_FORMAT, VERSION
    from world.cli.bench import add_bench_parser
    from world.cli.experiments import add_experiment_parsers
    from world.cli.logs import add_log_parsers
    from world.cli.runs import add_run_parsers

    parser = Parser(
        prog="rac",
        description="Robust adaptive coverage for robot networks.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    global_options(parser, top=True)
    parser.add_argument("--version", action="version", version=f"rac {VERSION} (log format {LOG_FORMAT})")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_run_parsers(sub)
    for name, (_module, text) in NODES.items():  # handled before parsing (see main); listed for --help
        sub.add_parser(name, help=f"{text} (rac {name} -h for its options)", add_help=False)
    add_experiment_parsers(sub)
    add_log_parsers(sub)
    add_bench_parser(sub)
    return parser


def _node(argv: list[str]) -> tuple[str, list[str]] | None:
    """``rac [-v] robot ARGS``: the process to become and its arguments, if the command is one."""
    rest = list(argv)
    while rest and rest[0] in GLOBAL_FLAGS:
        rest.pop(0)
    if rest and rest[0] in NODES:
        given = argv[: len(argv) - len(rest)]
        if given:  # the process reads the level from its environment (protocol.lifecycle.configure_logging)
            from protocol.lifecycle import configure_logging

            configure_logging(
                "rac", verbose="-v" in given or "--verbose" in given, quiet="-q" in given or "--quiet" in given
            )
        return NODES[rest[0]][0], rest[1:]
    return None


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(sys.argv[1:] if argv is None else argv)
    except KeyboardInterrupt:  # at any point, its loading and parsing too: one line, not a traceback
        _forget_unhandled_interrupt()
        print("rac: interrupted", file=sys.stderr)
        return INTERRUPTED


def _forget_unhandled_interrupt() -> None:
    """An interrupt that went through a nested ``PyRun_*`` call (scipy's import makes one) sets CPython's
    "unhandled KeyboardInterrupt" flag, and catching it later does not clear it: the interpreter then ends
    itself by SIGINT (status -2) instead of with our 130. Any successful ``PyRun_*`` call resets the flag."""
    try:
        import ctypes

        ctypes.pythonapi.PyRun_SimpleString(b"pass")
    except (ImportError, AttributeError, OSError):  # not CPython: it has no such flag either
        pass


def _main(argv: list[str]) -> int:
    node = _node(argv)
    if node is not None:  # become that process: ``rac router --listen ...`` is ``python -m ...``
        module, rest = node
        os.execv(sys.executable, [sys.executable, "-m", module, *rest])
    from protocol.errors import RacError, RuntimeFailure, one_line
    from protocol.lifecycle import ExitStatus, configure_logging, pin_blas

    pin_blas()

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # a usage error (said in one line), --help or --version
        return exc.code if isinstance(exc.code, int) else ExitStatus.USAGE
    configure_logging("rac", verbose=args.verbose, quiet=args.quiet)
    args.command_line = ["rac", *argv]
    try:
        return args.func(args)
    except DryRun:
        return ExitStatus.OK
    except RuntimeFailure as exc:
        print(f"rac: error: {one_line(str(exc))}", file=sys.stderr)
        return ExitStatus.FAILED
    except RacError as exc:  # ConfigError, FieldDataError, LogReadError, WireError
        print(f"rac: error: {one_line(str(exc))}", file=sys.stderr)
        return ExitStatus.FAILED if getattr(args, "working", False) else ExitStatus.USAGE
