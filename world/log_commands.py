"""``rac inspect`` and ``rac plot``: reading a recorded run.

Both take the MCAP file alone. A damaged file (a killed recorder, a corrupt chunk) is read as far as
it can be and says what is missing; a file that is not a run's log is a ``LogReadError``, which ``rac``
reports as ``rac: error: ...`` with exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def cmd_inspect(args: argparse.Namespace) -> int:
    from world.analysis.summary import render, summarize
    from world.analysis.runlog import read_run

    summary = summarize(read_run(args.log))
    text = json.dumps(summary.as_json(), indent=1, allow_nan=False) + "\n" if args.json else \
        render(summary, everything=args.all)
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:  # ``rac inspect LOG | head``: the reader has gone, which is fine
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from world.analysis.runlog import read_run
    from world.analysis.plots import plot_all

    run = read_run(args.log)
    out = Path(args.out) if args.out else Path(args.log).with_suffix("").with_name(Path(args.log).stem + "-plots")
    if not run.damage.ok:
        print(f"note: {run.damage.describe()}", file=sys.stderr)
    for figure in plot_all(run, out, robot=args.robot):
        if figure.path is not None:
            print(figure.path)
        else:
            print(f"skipped {figure.name}: {figure.skipped}", file=sys.stderr)
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register this module's subcommands on ``rac``'s parser."""
    p = sub.add_parser("inspect", help="summarise a recorded run (MCAP log)")
    p.add_argument("log", metavar="LOG", help="the run's .mcap file")
    p.add_argument("--json", action="store_true", help="the same summary as JSON")
    p.add_argument("--all", action="store_true", help="every topic, robot timeline and lossy link")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("plot", help="draw a recorded run's figures as PNG files")
    p.add_argument("log", metavar="LOG", help="the run's .mcap file")
    p.add_argument("--out", metavar="DIR", help="output folder (default: LOG without .mcap, plus -plots)")
    p.add_argument("--robot", type=int, help="whose phi_hat Fig. 3 shows (default: the first with a state)")
    p.set_defaults(func=cmd_plot)
