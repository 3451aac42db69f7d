"""``rac config``, ``rac run`` and ``rac lockstep``: a scenario resolved, run as processes, or run in one
process in simulated time."""

from __future__ import annotations

import argparse
from pathlib import Path

from protocol.lifecycle import ExitStatus
from world.cli.common import (
    base_dir,
    begin,
    command,
    emit_json,
    load,
    port,
    print_figures,
    progress,
    robot_ids,
    warn_at_start,
    write_out,
)


def cmd_config(args: argparse.Namespace) -> int:
    from agents.plugins import param_docs
    from protocol.config import scenario_to_dict, scenario_to_toml

    if args.reference:
        from protocol.scenario_reference import reference_markdown

        begin(args, "print the scenario reference")
        write_out(reference_markdown())
        return ExitStatus.OK
    scenario = load(args)
    begin(args, "print the resolved scenario")
    if args.json:
        emit_json(scenario_to_dict(scenario))
    else:
        write_out(scenario_to_toml(scenario, with_docs=not args.bare, param_docs=param_docs(scenario)))
    return ExitStatus.OK


def cmd_run(args: argparse.Namespace) -> int:
    from world.nodes.launcher import Launcher
    from world.nodes.run_report import print_report, report_json

    launcher = Launcher(
        load(args),
        logs_dir=Path(args.logs),
        base_dir=base_dir(args),
        run_id=args.run_id,
        local_robots=tuple(args.local_robots) if args.local_robots is not None else None,
        live_port=args.live,
        progress=progress,
    )
    begin(args, f"run {launcher.scenario.robots.count} robot processes, logging to {launcher.mcap_path}")
    report = launcher.run()
    if args.json:
        emit_json(report_json(report))
    else:
        print_report(report)
    return report.exit_code


def cmd_lockstep(args: argparse.Namespace) -> int:
    from world.sim.lockstep import run_lockstep, summary
    from world.sim.truth import compute_truth

    scenario = load(args)
    log = Path(args.log) if args.log else None
    if log is not None:
        from world.experiments.runs import check_log_path

        check_log_path(log)
    begin(args, f"run {scenario.robots.count} robots in lockstep" + (f", logging to {log}" if log else ""))
    truth = compute_truth(scenario, base_dir=base_dir(args))
    warn_at_start(scenario, truth)
    last = [-float("inf")]

    def on_tick(world, states) -> None:
        if world.t - last[0] >= 5.0 - 1e-9:
            last[0] = world.t
            progress(f"t={world.t:6.2f}s  {' '.join(getattr(s, 'phase', '?')[:2] for s in states)}")

    if log is not None:
        from world.experiments.runs import lockstep_to_mcap

        result = lockstep_to_mcap(scenario, truth, log, on_tick=on_tick)
        progress(f"wrote {log}")
    else:
        result = run_lockstep(scenario, truth, on_tick=on_tick)
    figures = summary(result, truth)
    if args.json:
        emit_json(figures)
    else:
        print_figures(f"lockstep run of {scenario.robots.count} robots, seed {scenario.run.seed}", figures)
    return ExitStatus.OK if result.converged or not scenario.run.stop_on_convergence else ExitStatus.NOT_CONVERGED


def add_run_parsers(sub) -> None:
    p = command(sub, "config", "print the resolved scenario as documented TOML", scenario=True)
    p.add_argument("--bare", action="store_true", help="without the comments")
    p.add_argument("--reference", action="store_true", help="every key's type, default, unit and meaning (markdown)")
    p.set_defaults(func=cmd_config)

    p = command(sub, "run", "the main job: one process per robot, a world, a recorder, a router", scenario=True)
    p.add_argument("--logs", default="logs", metavar="DIR", help="where the log and process folder go (default logs/)")
    p.add_argument("--run-id", help="run id: letters, digits, '-' and '_' (default: time and a random suffix)")
    p.add_argument(
        "--live",
        type=port,
        nargs="?",
        const=8765,
        metavar="PORT",
        help="serve the run live to Foxglove over its WebSocket protocol on 127.0.0.1:PORT (default 8765; "
        "0: any free port, said at the start)",
    )
    p.add_argument(
        "--local-robots",
        type=robot_ids,
        metavar="IDS",
        help="start only these robot ids here, e.g. 0-3 (the others run on other hosts and join the router "
        "named by network.connect; see docs/deployment.md)",
    )
    p.set_defaults(func=cmd_run)

    p = command(sub, "lockstep", "run a scenario in one process, in simulated time", scenario=True)
    p.add_argument(
        "--log", metavar="FILE", help="also write the run's records as a log that rac inspect, check and plot read"
    )
    p.set_defaults(func=cmd_lockstep)
