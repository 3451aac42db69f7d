"""``rac``: the command line. Every subcommand that runs reads a scenario (file and ``--set key=value``).

Exit status (``protocol.lifecycle.ExitStatus``): 0 done (and converged, for runs), 1 a run or process
failed, 2 bad input (scenario, files, arguments), 3 a run reached its time limit without converging,
130 interrupted. ``rac robot``, ``rac world``, ``rac recorder`` and ``rac router`` become that process
(``python -m ...``) with the arguments as given.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from protocol.lifecycle import ExitStatus, configure_logging, pin_blas
from world.cli.common import base_dir, load, output_folder, parse_seeds, scenario_args, warn_at_start, write_out
from world.cli.experiments import add_bench_parser, add_experiment_parsers

NODES = {
    "robot": ("agents", "one robot process"),
    "world": ("world.nodes.world_process", "the world process of a run"),
    "recorder": ("world.nodes.recorder", "the recorder of a run"),
    "router": ("world.nodes.router", "the Zenoh router of a host"),
    "live": ("world.nodes.live", "a run's live Foxglove WebSocket view"),
}


STRICT_HELP = "decode every field of every record (a robot state's a_hat and an observation's samples too): slower"


def cmd_config(args: argparse.Namespace) -> int:
    from agents.plugins import param_docs
    from protocol.config import scenario_to_toml

    scenario = load(args)
    sys.stdout.write(scenario_to_toml(scenario, with_docs=not args.bare, param_docs=param_docs(scenario)))
    return ExitStatus.OK


def cmd_run(args: argparse.Namespace) -> int:
    from world.nodes.launcher import Launcher, print_report

    launcher = Launcher(
        load(args),
        logs_dir=Path(args.logs),
        base_dir=base_dir(args),
        run_id=args.run_id,
        local_robots=tuple(args.robots) if args.robots is not None else None,
        live_port=args.live,
    )
    report = launcher.run()
    print_report(report)
    return report.exit_code


def cmd_lockstep(args: argparse.Namespace) -> int:
    from protocol.wire import dumps
    from world.sim.lockstep import run_lockstep, summary
    from world.sim.truth import compute_truth

    scenario = load(args)
    truth = compute_truth(scenario, base_dir=base_dir(args))
    warn_at_start(scenario, truth)
    last = [-float("inf")]

    def progress(world, states) -> None:
        if world.t - last[0] >= 5.0 - 1e-9:
            last[0] = world.t
            print(f"t={world.t:6.2f}s  {' '.join(getattr(s, 'phase', '?')[:2] for s in states)}", flush=True)

    if args.log:
        from world.experiments.runs import lockstep_to_mcap

        result = lockstep_to_mcap(scenario, truth, Path(args.log), on_tick=progress)
        print(f"wrote {args.log}")
    else:
        result = run_lockstep(scenario, truth, on_tick=progress)
    print(dumps(summary(result, truth), indent=1))
    return ExitStatus.OK if result.converged or not scenario.run.stop_on_convergence else ExitStatus.NOT_CONVERGED


def cmd_inspect(args: argparse.Namespace) -> int:
    from protocol.wire import dumps
    from world.analysis.runlog import read_run
    from world.analysis.summary import summarize
    from world.analysis.summary_text import render

    summary = summarize(read_run(args.log, strict=args.strict))
    write_out(dumps(summary.as_json(), indent=1) + "\n" if args.json else render(summary, everything=args.all))
    return ExitStatus.OK


def cmd_check(args: argparse.Namespace) -> int:
    from protocol.wire import dumps
    from world.analysis.checkers import CHECKS, exit_status, run_checks
    from world.analysis.runlog import read_run

    only = args.only.split(",") if args.only else None
    unknown = sorted(set(only or ()) - set(CHECKS))
    if unknown:
        print(
            f"rac: error: --only: expected names among {', '.join(CHECKS)}, got {', '.join(unknown)}", file=sys.stderr
        )
        return ExitStatus.USAGE
    run = read_run(args.log, strict=args.strict)
    verdicts = run_checks(run, only=only)
    missing = run.missing()
    if args.json:
        write_out(
            dumps(
                {
                    "log": str(args.log),
                    "damage": run.damage.describe(),
                    "missing": missing,
                    "verdicts": [v.as_dict() for v in verdicts],
                }
            )
            + "\n"
        )
    else:
        lines = [f"{args.log}: {run.damage.describe()}"]
        if missing:
            lines.append("  missing: " + "; ".join(missing))
        width = max(len(v.name) for v in verdicts)
        status_width = max(7, *(len(v.status) for v in verdicts))
        for v in verdicts:
            lines.append(f"  {v.status:<{status_width}} {v.name:<{width}}  {v.detail}")
            lines += [f"  {' ' * status_width} {' ' * width}  e.g. {example}" for example in v.counterexamples[:3]]
        write_out("\n".join(lines) + "\n")
    return exit_status(verdicts)


def cmd_plot(args: argparse.Namespace) -> int:
    from world.analysis.plots import plot_all
    from world.analysis.runlog import read_run

    run = read_run(args.log)
    out = output_folder(args.out or Path(args.log).with_name(Path(args.log).stem + "-plots"))
    if not run.damage.ok:
        print(f"note: {run.damage.describe()}", file=sys.stderr)
    for figure in plot_all(run, out, robot=args.robot):
        if figure.path is not None:
            print(figure.path)
        else:
            print(f"skipped {figure.name}: {figure.skipped}", file=sys.stderr)
    return ExitStatus.OK


def build_parser() -> argparse.ArgumentParser:
    from protocol.version import LOG_FORMAT, VERSION

    parser = argparse.ArgumentParser(prog="rac", description="Robust adaptive coverage for robot networks.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at debug level")
    parser.add_argument("--version", action="version", version=f"rac {VERSION} (log format {LOG_FORMAT})")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("config", help="print the resolved scenario as documented TOML")
    scenario_args(p)
    p.add_argument("--bare", action="store_true", help="without the comments")
    p.set_defaults(func=cmd_config)

    p = sub.add_parser("run", help="the main job: one process per robot, a world, a recorder, a router")
    scenario_args(p)
    p.add_argument("--logs", default="logs", help="where the MCAP log and process logs go (default logs/)")
    p.add_argument("--run-id", help="run id (default: time and a random suffix)")
    p.add_argument(
        "--live",
        type=int,
        nargs="?",
        const=8765,
        metavar="PORT",
        help="serve the run live to Foxglove over its WebSocket protocol on 127.0.0.1:PORT (default 8765)",
    )
    p.add_argument(
        "--robots",
        type=parse_seeds,
        metavar="IDS",
        help="start only these robots here, e.g. 0-3 (the others run on other hosts and join the router "
        "named by network.connect; see docs/deployment.md)",
    )
    p.set_defaults(func=cmd_run)

    for name, (_module, text) in NODES.items():  # handled before parsing (see main); listed for --help
        sub.add_parser(name, help=f"{text} (rac {name} -h for its options)", add_help=False)

    p = sub.add_parser("lockstep", help="run a scenario in one process, in simulated time")
    scenario_args(p)
    p.add_argument(
        "--log", metavar="MCAP", help="also write the run's records as a log that rac inspect, check and plot read"
    )
    p.set_defaults(func=cmd_lockstep)

    add_experiment_parsers(sub)

    p = sub.add_parser("inspect", help="summarise a recorded run (MCAP log)")
    p.add_argument("log", metavar="LOG", help="the run's .mcap file")
    p.add_argument("--json", action="store_true", help="the same summary as JSON")
    p.add_argument("--all", action="store_true", help="every topic, robot timeline and lossy link")
    p.add_argument("--strict", action="store_true", help=STRICT_HELP)
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("check", help="check a log's properties: true, false or unknown (exit 0, 1 or 2)")
    p.add_argument("log", help="a run's MCAP file")
    p.add_argument("--json", action="store_true", help="verdicts as JSON")
    p.add_argument("--only", help="comma-separated checker names")
    p.add_argument("--strict", action="store_true", help=STRICT_HELP)
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("plot", help="draw a recorded run's figures as PNG files")
    p.add_argument("log", metavar="LOG", help="the run's .mcap file")
    p.add_argument("--out", metavar="DIR", help="output folder (default: LOG without .mcap, plus -plots)")
    p.add_argument("--robot", type=int, help="whose phi_hat Fig. 3 shows (default: the first with a state)")
    p.set_defaults(func=cmd_plot)

    add_bench_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in NODES:  # become that process: ``rac router --listen ...`` is ``python -m ...``
        os.execv(sys.executable, [sys.executable, "-m", NODES[argv[0]][0], *argv[1:]])
    pin_blas()
    from protocol.errors import ConfigError, FieldDataError, LogReadError, RuntimeFailure

    args = build_parser().parse_args(argv)
    configure_logging("rac", verbose=args.verbose)
    try:
        return args.func(args)
    except (ConfigError, FieldDataError, LogReadError) as exc:
        print(f"rac: error: {exc}", file=sys.stderr)
        return ExitStatus.USAGE
    except RuntimeFailure as exc:
        print(f"rac: error: {exc}", file=sys.stderr)
        return ExitStatus.FAILED
    except KeyboardInterrupt:
        print("rac: interrupted", file=sys.stderr)
        return ExitStatus.INTERRUPTED
