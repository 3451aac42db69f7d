"""``rac inspect``, ``rac check`` and ``rac plot``: what a recorded run's log says."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocol.lifecycle import ExitStatus
from world.cli.common import begin, command, emit_json, names, output_folder, write_out

STRICT_HELP = "decode every field of every record (a robot state's a_hat and an observation's samples too): slower"


def _checked_log(args: argparse.Namespace):
    """The LOG argument, opened far enough to know it is a rac log this version reads, of an algorithm
    installed here (else LogReadError): its path, and the scenario it carries (None if none parses)."""
    from protocol.reading import probe_log
    from world.analysis.collect import check_log_algorithm

    return Path(args.log), check_log_algorithm(probe_log(args.log))


def cmd_inspect(args: argparse.Namespace) -> int:
    from world.analysis.runlog import read_run
    from world.analysis.summary import summarize
    from world.analysis.summary_text import render

    log, _ = _checked_log(args)
    begin(args, f"summarise {log}")
    summary = summarize(read_run(log, strict=args.strict))
    if args.json:
        emit_json(summary.as_json())
    else:
        write_out(render(summary, everything=args.all))
    return ExitStatus.OK


def cmd_check(args: argparse.Namespace) -> int:
    from world.analysis.checkers import exit_status, run_checks
    from world.analysis.runlog import read_run

    log, _ = _checked_log(args)
    begin(args, f"check {log}")
    run = read_run(log, strict=args.strict)
    verdicts = run_checks(run, only=list(args.only) if args.only else None)
    missing = run.missing()
    if args.json:
        emit_json(
            {
                "log": str(log),
                "damage": run.damage.describe(),
                "missing": missing,
                "verdicts": [v.as_dict() for v in verdicts],
            }
        )
    else:
        lines = [f"{log}: {run.damage.describe()}"]
        if missing:
            lines.append("  missing: " + "; ".join(missing))
        width = max(len(v.name) for v in verdicts)
        status_width = max(7, *(len(v.status) for v in verdicts))
        for v in verdicts:
            seen = " (an observation: it decides nothing)" if v.kind == "observation" else ""
            lines.append(f"  {v.status:<{status_width}} {v.name:<{width}}  {v.detail}{seen}")
            lines += [f"  {' ' * status_width} {' ' * width}  e.g. {example}" for example in v.counterexamples[:3]]
        write_out("\n".join(lines) + "\n")
    return exit_status(verdicts)


def cmd_plot(args: argparse.Namespace) -> int:
    from protocol.errors import ConfigError
    from world.analysis.plots import plot_all
    from world.analysis.runlog import read_run

    log, scenario = _checked_log(args)
    if args.robot is not None and scenario is not None and not 0 <= args.robot < scenario.robots.count:
        raise ConfigError("--robot", f"a robot of the log's run, 0 to {scenario.robots.count - 1}", args.robot)
    out = output_folder(args.out or log.with_name(log.stem + "-plots"))
    begin(args, f"draw the figures of {log} into {out}", folders=(out,))
    run = read_run(log)
    if not run.damage.ok:
        print(f"note: {run.damage.describe()}", file=sys.stderr)
    figures = plot_all(run, out, robot=args.robot)
    drawn = ExitStatus.OK if any(f.path is not None for f in figures) else ExitStatus.FAILED
    if drawn != ExitStatus.OK:
        print(f"rac plot: error: no figure could be drawn from {log}", file=sys.stderr)
    if args.json:
        emit_json(
            {
                "log": str(log),
                "out": str(out),
                "figures": [{"name": f.name, "path": f.path and str(f.path), "skipped": f.skipped} for f in figures],
            }
        )
        return drawn
    for figure in figures:
        if figure.path is not None:
            write_out(f"{figure.path}\n")
        else:
            print(f"skipped {figure.name}: {figure.skipped}", file=sys.stderr)
    return drawn


def _robot(text: str) -> int:
    if not (text.isascii() and text.isdigit() and len(text) <= 5):
        raise argparse.ArgumentTypeError(f"expected a robot id (0, 1, ...), got {text!r}")
    return int(text)


def add_log_parsers(sub) -> None:
    from world.analysis.checkers import CHECKS

    p = command(sub, "inspect", "summarise a recorded run (MCAP log)")
    p.add_argument("log", metavar="LOG", help="the run's .mcap file")
    p.add_argument("--all", action="store_true", help="every topic, robot timeline and lossy link")
    p.add_argument("--strict", action="store_true", help=STRICT_HELP)
    p.set_defaults(func=cmd_inspect)

    p = command(sub, "check", "check a log's properties: true, false or unknown (exit 0, 1 or 4)")
    p.add_argument("log", metavar="LOG", help="a run's MCAP file")
    p.add_argument("--only", type=names(tuple(CHECKS), "checker names"), metavar="NAMES", help="comma-separated")
    p.add_argument("--strict", action="store_true", help=STRICT_HELP)
    p.set_defaults(func=cmd_check)

    p = command(sub, "plot", "draw a recorded run's figures as PNG files")
    p.add_argument("log", metavar="LOG", help="the run's .mcap file")
    p.add_argument("--out", metavar="DIR", help="output folder (default: LOG without .mcap, plus -plots)")
    p.add_argument("--robot", type=_robot, help="whose phi_hat Fig. 3 shows (default: the first with a state)")
    p.set_defaults(func=cmd_plot)
