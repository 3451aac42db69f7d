"""``rac bench SUITE``: benchmarks that print figures (never timed tests). Each suite is its own command
with its own options, so an option that does not apply to it is refused, not ignored."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from protocol.lifecycle import ExitStatus
from world.cli.common import (
    begin,
    check_report,
    command,
    emit_json,
    load,
    names,
    number,
    output_folder,
    print_figures,
    progress,
    scenario_args,
    team_sizes,
    write_report,
)

TITLES = {
    "core": "core: one robot's control step in a full lockstep run (cell, integrals, dead zone, adaptation)",
    "wire": "wire: a robot's strict decodes and encodes of one tick's records, in a warm loop",
}
CORE_PLUGIN = "core: one {kind} robot's control step in a full lockstep run, and the bytes each robot sends a tick"


def _speedup(text: str) -> float | str:
    return "auto" if text == "auto" else number(0.0, 100.0, low_open=True)(text)


def _table(title: str, figures: dict) -> str:
    rows = [f"| {k} | {f'{v:.4g}' if isinstance(v, float) else v} |" for k, v in figures.items()]
    return "\n".join([f"## {title}", "", "| figure | value |", "|---|---|", *rows, ""])


def _say(args: argparse.Namespace, figures: dict, title: str) -> None:
    if args.json:
        emit_json(figures, lines=args.suite == "all")
    else:
        print_figures(title, figures)
    args.report_sections = [*getattr(args, "report_sections", []), _table(title, figures)]


def _report(args: argparse.Namespace) -> None:
    write_report(args, f"rac bench {args.suite}", "\n".join(getattr(args, "report_sections", [])))


def cmd_core_wire(args: argparse.Namespace) -> int:
    from protocol.config import with_algorithm
    from world.experiments.bench import bench_core, bench_wire

    scenario = load(args)
    check_report(args)
    suites = ("core", "wire") if args.suite == "all" else (args.suite,)
    kinds = _algorithms(args, scenario)
    begin(args, f"benchmark {', '.join(suites)}" + (f" ({', '.join(kinds)})" if "core" in suites else ""))
    for suite in suites:
        for kind in kinds if suite == "core" else (scenario.run.algorithm,):
            figures = (bench_core if suite == "core" else bench_wire)(with_algorithm(scenario, kind))
            title = TITLES[suite] if suite != "core" or kind == "robust" else CORE_PLUGIN.format(kind=kind)
            _say(args, {"suite": suite, **figures} if args.suite == "all" else figures, title)
    if args.suite == "all":
        _processes(args, scenario)
    _report(args)
    return ExitStatus.OK


def _algorithms(args: argparse.Namespace, scenario) -> tuple[str, ...]:
    """``--algorithms robust,gp``: the algorithms core measures (default: the scenario's), each one found."""
    from agents.plugins import find
    from protocol.errors import ConfigError

    if not getattr(args, "algorithms", None):
        return (scenario.run.algorithm,)
    kinds = tuple(dict.fromkeys(a.strip() for a in args.algorithms.split(",") if a.strip()))
    if not kinds:
        raise ConfigError("--algorithms", "a comma-separated list of algorithms, e.g. robust,gp", args.algorithms)
    for kind in kinds:
        find(kind, key="--algorithms")
    return kinds


def cmd_processes(args: argparse.Namespace) -> int:
    from world.nodes.outputs import check_folder

    scenario = load(args)
    check_folder(Path(args.logs), "--logs")
    check_report(args)
    begin(args, f"run {', '.join(map(str, args.robots))} robot processes at speed-up {args.speedup}")
    _processes(args, scenario)
    _report(args)
    return ExitStatus.OK


def _processes(args: argparse.Namespace, scenario) -> None:
    from world.experiments.bench import bench_processes

    for row in bench_processes(
        scenario, tuple(args.robots), logs_dir=Path(args.logs), speedup=args.speedup, duration=args.duration
    ):
        title = f"processes: {row['robots']} robot processes at speed-up {row['speedup']}"
        if args.json:
            emit_json({"suite": "processes", **row} if args.suite == "all" else row, lines=True)
        else:
            print_figures(title, row)
        args.report_sections = [*getattr(args, "report_sections", []), _table(title, row)]


def cmd_inspect(args: argparse.Namespace) -> int:
    from protocol.reading import probe_log
    from world.experiments.bench import bench_inspect

    probe_log(args.log)
    check_report(args)
    begin(args, f"time rac inspect on {args.log}")
    _say(args, bench_inspect(args.log), f"inspect: rac inspect on {args.log}")
    _report(args)
    return ExitStatus.OK


def cmd_links(args: argparse.Namespace) -> int:
    from protocol.errors import RuntimeFailure
    from world.experiments.hosts import cannot_make_hosts
    from world.experiments.link_study import run_link_study

    out = output_folder(args.out or Path("logs") / f"links-{time.strftime('%Y%m%d-%H%M%S')}")
    why = cannot_make_hosts()
    if why is not None:
        raise RuntimeFailure(f"rac bench links: {why}")
    begin(args, f"measure kernel loss {args.loss} on {args.link} host links into {out}", folders=(out,))
    result = run_link_study(out, losses=tuple(args.loss), link=args.link)
    progress(f"wrote {out}/links.md and {result['figure']}")
    if args.json:
        emit_json({"rows": result["rows"], "paths": [str(out / "links.md"), str(result["figure"])]})
    else:
        print(result["table"])
    return ExitStatus.OK


def cmd_large_log(args: argparse.Namespace) -> int:
    from world.experiments.bench import bench_large_log

    scenario = load(args)
    log = Path(args.log) if args.log else Path(tempfile.gettempdir()) / f"rac-large-log-{args.gb:g}gb.mcap"
    check_report(args)
    begin(args, f"measure {', '.join(args.tools)} on {log} ({args.gb:g} GB, generated if absent)")
    figures = bench_large_log(
        scenario, gb=args.gb, log=log, keep=args.keep, real_s=args.real_s, window_s=args.window_s, tools=args.tools,
        progress=lambda text: progress(f"generating {log}: {text}"),
    )  # fmt: skip
    _say(args, figures, f"large-log: rac {', '.join(args.tools)} on {log}")
    _report(args)
    return ExitStatus.OK


def _loss_rates(text: str) -> list[float]:
    rate = number(0.0, 1.0)
    try:
        return [rate(part) for part in text.split(",")]
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected loss rates in [0, 1] like 0,0.05,0.1, got {text!r}") from None


def _processes_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robots", type=team_sizes, default=[10, 25, 50, 100], help="team sizes (default 10,25,50,100)")
    p.add_argument("--speedup", type=_speedup, default="auto", help="a number in (0, 100], or auto (default)")
    p.add_argument("--duration", type=number(0.0, 1e6, low_open=True), help="simulated s per run (default: scenario's)")
    p.add_argument("--logs", default="logs", metavar="DIR", help="where the runs' logs go (default logs/)")


def add_bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks that print figures (rac bench SUITE -h for a suite's options)")
    suites = p.add_subparsers(dest="suite", required=True, metavar="SUITE")
    made = {}
    for suite, text in (
        ("core", "one robot's control step in a full lockstep run"),
        ("wire", "the strict decode and encode of one tick's records"),
        ("all", "core, wire and processes, as JSON Lines with --json"),
        ("processes", "the scenario as real processes at several team sizes (JSON Lines with --json)"),
        ("inspect", "how long rac inspect takes on a log, and its memory"),
        ("links", "kernel loss on real host links against the fault model (root: network namespaces)"),
        ("large-log", "a log of --gb GB generated from the scenario, and the log tools on it"),
    ):
        made[suite] = command(suites, suite, text, report=suite != "links", lines=suite in ("processes", "all"))
    for suite in ("core", "wire", "all", "processes", "large-log"):
        scenario_args(made[suite])
    for suite in ("core", "wire", "all"):
        made[suite].set_defaults(func=cmd_core_wire)
    for suite in ("core", "all"):
        made[suite].add_argument(
            "--algorithms", metavar="LIST", help="core: the algorithms to measure, e.g. robust,gp (default: scenario's)"
        )
    for suite in ("all", "processes"):
        _processes_args(made[suite])
    made["processes"].set_defaults(func=cmd_processes)
    made["inspect"].add_argument("log", metavar="LOG", help="a run's .mcap file")
    made["inspect"].set_defaults(func=cmd_inspect)
    links = made["links"]
    links.add_argument("--loss", type=_loss_rates, default=[0.0, 0.05, 0.1, 0.2], help="kernel loss rates")
    links.add_argument("--link", choices=("tcp", "udp"), default="tcp", help="the routers' link protocol")
    links.add_argument("--out", metavar="DIR", help="output folder (default logs/links-<time>)")
    links.set_defaults(func=cmd_links)
    large = made["large-log"]
    large.add_argument("--gb", type=number(0.0, 1000.0, low_open=True), default=1.0, help="the log's size in GB")
    large.add_argument(
        "--log", metavar="FILE",
        help="the log to measure, generated there if it does not exist (default: rac-large-log-<gb>gb.mcap in "
        "the temporary folder)",
    )  # fmt: skip
    large.add_argument("--keep", action="store_true", help="keep a log it generated (default: deleted)")
    large.add_argument(
        "--real-s", type=number(0.0, 1e6, low_open=True),
        help="simulated s of the real lockstep run before its steady state is continued (default: run.duration)",
    )  # fmt: skip
    large.add_argument(
        "--window-s", type=number(0.0, 1e6, low_open=True), default=10.0,
        help="seconds of the real run's end repeated to continue it (default 10)",
    )  # fmt: skip
    large.add_argument(
        "--tools", type=names(("inspect", "check", "plot"), "tools"), default=("inspect", "check", "plot"),
        help="which tools to measure (default inspect,check,plot)",
    )  # fmt: skip
    large.set_defaults(func=cmd_large_log)
