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
import time
from pathlib import Path

from protocol.lifecycle import ExitStatus, configure_logging, pin_blas

NODES = {"robot": ("agents", "one robot process"), "world": ("world.nodes.world_process", "the world process of a run"),
         "recorder": ("world.nodes.recorder", "the recorder of a run"),
         "router": ("world.nodes.router", "the Zenoh router of a host"),
         "live": ("world.nodes.live", "a run's live Foxglove WebSocket view")}


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="scenario TOML file (default: the built-in defaults)")
    p.add_argument("-s", "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. -s robots.count=25 (repeatable)")


def _scheduler(text: str) -> str:
    from protocol.errors import ConfigError
    from world.experiments.distributed import check_scheduler

    try:
        return check_scheduler(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--scheduler: ")) from None


def _scheduler_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scheduler", type=_scheduler, metavar="tcp://HOST:PORT",
                   help="run the points on this Dask distributed scheduler's workers ('local' or 'local:N': a "
                        "cluster of N worker processes on this machine, made for the sweep)")


def _load(args: argparse.Namespace):
    from protocol.config import load_scenario

    return load_scenario(args.scenario, args.overrides)


def _base_dir(args: argparse.Namespace) -> Path | None:
    return Path(args.scenario).resolve().parent if args.scenario else None


def _parse_seeds(text: str) -> list[int]:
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


def _write(text: str) -> None:
    """Print, quietly accepting a reader that has gone (``rac inspect LOG | head``)."""
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _print_figures(title: str, figures: dict) -> None:
    width = max(len(k) for k in figures)
    print(title)
    for k, v in figures.items():
        print(f"  {k:<{width}}  {v:.4g}" if isinstance(v, float) else f"  {k:<{width}}  {v}")


# ----------------------------------------------------------------------------- running


def cmd_config(args: argparse.Namespace) -> int:
    from protocol.config import scenario_to_toml

    sys.stdout.write(scenario_to_toml(_load(args), with_docs=not args.bare))
    return ExitStatus.OK


def cmd_run(args: argparse.Namespace) -> int:
    from world.nodes.launcher import Launcher, print_report

    launcher = Launcher(_load(args), logs_dir=Path(args.logs), base_dir=_base_dir(args), run_id=args.run_id,
                        local_robots=tuple(args.robots) if args.robots is not None else None,
                        live_port=args.live)
    report = launcher.run()
    print_report(report)
    return report.exit_code


def cmd_lockstep(args: argparse.Namespace) -> int:
    from protocol.wire import dumps
    from world.sim.lockstep import run_lockstep, summary
    from world.sim.truth import compute_truth

    scenario = _load(args)
    truth = compute_truth(scenario, base_dir=_base_dir(args))
    last = [-float("inf")]

    def progress(world, states) -> None:
        if world.t - last[0] >= 5.0 - 1e-9:
            last[0] = world.t
            print(f"t={world.t:6.2f}s  {' '.join(s.phase[:2] for s in states)}", flush=True)

    if args.log:
        from world.experiments.runs import lockstep_to_mcap

        result = lockstep_to_mcap(scenario, truth, Path(args.log), on_tick=progress)
        print(f"wrote {args.log}")
    else:
        result = run_lockstep(scenario, truth, on_tick=progress)
    print(dumps(summary(result, truth), indent=1))
    return ExitStatus.OK if result.converged or not scenario.run.stop_on_convergence else ExitStatus.NOT_CONVERGED


def cmd_compare(args: argparse.Namespace) -> int:
    from world.experiments.compare import claims, metrics_table, run_comparison, write_outputs

    scenario = _load(args)
    out = Path(args.out or f"logs/compare-{time.strftime('%Y%m%d-%H%M%S')}")
    started = time.perf_counter()
    truth, outcomes = run_comparison(scenario, args.seeds, workers=args.workers)
    paths = write_outputs(out, scenario, truth, outcomes)
    print(metrics_table(truth, outcomes))
    print()
    found = claims(truth, outcomes)
    for c in found:
        print(f"[{'ok' if c.holds else 'NO'}] {c.text}: {c.value}")
    print(f"\n{len(outcomes)} runs in {time.perf_counter() - started:.0f} s; wrote " +
          ", ".join(str(p) for p in paths.values()))
    return ExitStatus.OK if all(c.holds for c in found) else ExitStatus.FAILED


def cmd_sweep(args: argparse.Namespace) -> int:
    from world.experiments.sweeps import parse_axis, run_sweep, write_sweep

    scenario = _load(args)
    axes = [parse_axis(text) for text in args.param]
    out = Path(args.out or f"logs/sweep-{time.strftime('%Y%m%d-%H%M%S')}")
    stats: dict[str, int] = {}
    rows = run_sweep(scenario, axes, args.seeds, backend=args.backend, workers=args.workers, logs_dir=out / "runs",
                     scheduler=args.scheduler, stats=stats)
    result = write_sweep(out, "sweep", rows, [a.key for a in axes], n_periods=scenario.robots.count)
    print(result["table"])
    if args.scheduler:
        print(f"{stats['runs']} runs on {args.scheduler}; {stats['retried']} run again after a worker died")
    print("wrote " + ", ".join(str(p) for p in result["paths"].values()))
    return ExitStatus.OK


def cmd_study(args: argparse.Namespace) -> int:
    if args.form == "scale":
        return cmd_study_scale(args)
    from world.experiments.study import run_study

    out = Path(args.out or f"logs/study-{time.strftime('%Y%m%d-%H%M%S')}")
    result = run_study(out, seeds=args.seeds or list(range(12)), workers=args.workers, scheduler=args.scheduler)
    retried = f"; {result['retried']} run again after a worker died" if args.scheduler else ""
    print(f"{result['runs']} runs in {result['seconds'] / 60:.1f} min{retried}; wrote {out}/study.md and figures")
    return ExitStatus.OK


def cmd_study_scale(args: argparse.Namespace) -> int:
    from protocol.config import load_scenario
    from world.experiments.scale import SCALE_SCENARIO, run_scale, write_scale

    try:
        robots = [int(c) for c in args.robots.split(",")]
    except ValueError:
        robots = []
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if not robots or min(robots) < 1:
        print(f"rac: error: --robots: expected counts like 10,25,50,100, got {args.robots!r}", file=sys.stderr)
        return ExitStatus.USAGE
    out = Path(args.out or f"logs/scale-{time.strftime('%Y%m%d-%H%M%S')}")
    scenario = load_scenario(None, [*SCALE_SCENARIO, *args.overrides])
    started = time.perf_counter()
    try:
        rows = run_scale(scenario, robots=robots, seeds=args.seeds or [0, 1], variants=variants, workers=args.workers,
                         cap_base=args.cap_base, cap_per_robot=args.cap_per_robot)
    except ValueError as exc:
        print(f"rac: error: --{exc}", file=sys.stderr)
        return ExitStatus.USAGE
    minutes = (time.perf_counter() - started) / 60
    result = write_scale(out, rows, minutes=minutes)
    print(result["table"])
    print(f"\n{len(rows)} runs in {minutes:.1f} min; wrote " + ", ".join(str(p) for p in result["paths"].values()))
    return ExitStatus.OK


def cmd_bench(args: argparse.Namespace) -> int:
    from protocol.wire import dumps
    from world.experiments.bench import bench_core, bench_inspect, bench_processes

    if args.suite == "links":
        from world.experiments.link_study import LOSSES, run_link_study

        losses = tuple(float(x) for x in args.loss.split(",")) if args.loss else LOSSES
        out = Path(args.logs) / f"links-{time.strftime('%Y%m%d-%H%M%S')}"
        try:
            result = run_link_study(out, losses=losses, link=args.link)
        except RuntimeError as exc:
            print(f"rac: error: {exc}", file=sys.stderr)
            return ExitStatus.USAGE
        print(f"\n{result['table']}\nwrote {out}/links.md and {result['figure']}")
        return ExitStatus.OK
    if args.suite == "large-log":
        return _bench_large_log(args)
    if args.suite == "inspect":
        if not args.scenario:
            print("rac: error: rac bench inspect LOG: expected a log file", file=sys.stderr)
            return ExitStatus.USAGE
        _print_figures(f"inspect: rac inspect on {args.scenario}", bench_inspect(args.scenario))
        return ExitStatus.OK
    scenario = _load(args)
    if args.suite in ("core", "all"):
        figures = bench_core(scenario)
        if args.json:
            print(dumps(figures))
        else:
            _print_figures("core: one robot's control step in a full lockstep run (cell, integrals, dead zone, "
                           "adaptation)", figures)
    if args.suite in ("processes", "all"):
        try:
            counts = tuple(int(c) for c in args.robots.split(","))
            speedup = args.speedup if args.speedup == "auto" else float(args.speedup)
        except ValueError:
            print(f"rac: error: --robots {args.robots!r} / --speedup {args.speedup!r}: expected counts like "
                  "10,25 and a number or auto", file=sys.stderr)
            return ExitStatus.USAGE
        for row in bench_processes(scenario, counts, logs_dir=Path(args.logs), speedup=speedup,
                                   duration=args.duration):
            if args.json:
                print(dumps(row))
            else:
                _print_figures(f"processes: {row['robots']} robot processes at speed-up {row['speedup']}", row)
            sys.stdout.flush()
    return ExitStatus.OK


def _bench_large_log(args: argparse.Namespace) -> int:
    import tempfile

    from protocol.wire import dumps
    from world.experiments.bench import bench_large_log

    if args.gb <= 0:
        print(f"rac: error: --gb: expected a positive size, got {args.gb:g}", file=sys.stderr)
        return ExitStatus.USAGE
    log = Path(args.log) if args.log else Path(tempfile.gettempdir()) / f"rac-large-log-{args.gb:g}gb.mcap"
    tools = tuple(args.tools.split(","))
    unknown = sorted(set(tools) - {"inspect", "check", "plot"})
    if unknown:
        print(f"rac: error: --tools: expected names among inspect, check, plot, got {', '.join(unknown)}",
              file=sys.stderr)
        return ExitStatus.USAGE
    figures = bench_large_log(_load(args), gb=args.gb, log=log, keep=args.keep, real_s=args.real_s,
                              window_s=args.window_s, tools=tools,
                              progress=lambda text: print(f"generating {log}: {text}", file=sys.stderr, flush=True))
    _write(dumps(figures, indent=1) + "\n")
    return ExitStatus.OK


# ----------------------------------------------------------------------------- reading logs


def cmd_inspect(args: argparse.Namespace) -> int:
    from protocol.wire import dumps
    from world.analysis.runlog import read_run
    from world.analysis.summary import render, summarize

    summary = summarize(read_run(args.log, strict=args.strict))
    _write(dumps(summary.as_json(), indent=1) + "\n" if args.json else render(summary, everything=args.all))
    return ExitStatus.OK


def cmd_check(args: argparse.Namespace) -> int:
    from protocol.wire import dumps
    from world.analysis.checkers import CHECKS, exit_status, run_checks
    from world.analysis.runlog import read_run

    only = args.only.split(",") if args.only else None
    unknown = sorted(set(only or ()) - set(CHECKS))
    if unknown:
        print(f"rac: error: --only: expected names among {', '.join(CHECKS)}, got {', '.join(unknown)}",
              file=sys.stderr)
        return ExitStatus.USAGE
    run = read_run(args.log, strict=args.strict)
    verdicts = run_checks(run, only=only)
    if args.json:
        _write(dumps({"log": str(args.log), "damage": run.damage.describe(),
                      "verdicts": [v.as_dict() for v in verdicts]}) + "\n")
    else:
        lines = [f"{args.log}: {run.damage.describe()}"]
        width = max(len(v.name) for v in verdicts)
        for v in verdicts:
            lines.append(f"  {v.status:<7} {v.name:<{width}}  {v.detail}")
            lines += [f"          {' ' * width}  e.g. {example}" for example in v.counterexamples[:3]]
        _write("\n".join(lines) + "\n")
    return exit_status(verdicts)


def cmd_plot(args: argparse.Namespace) -> int:
    from world.analysis.plots import plot_all
    from world.analysis.runlog import read_run

    run = read_run(args.log)
    out = Path(args.out) if args.out else Path(args.log).with_suffix("").with_name(Path(args.log).stem + "-plots")
    if not run.damage.ok:
        print(f"note: {run.damage.describe()}", file=sys.stderr)
    for figure in plot_all(run, out, robot=args.robot):
        if figure.path is not None:
            print(figure.path)
        else:
            print(f"skipped {figure.name}: {figure.skipped}", file=sys.stderr)
    return ExitStatus.OK


# ----------------------------------------------------------------------------- the parser


def _bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks that print figures")
    p.add_argument("suite", choices=("core", "processes", "inspect", "links", "large-log", "all"),
                   help="which benchmark (inspect takes a log in place of the scenario; large-log generates a log "
                        "of --gb GB from the scenario, unless --log names one that exists, and measures rac inspect, "
                        "check and plot on it)")
    _scenario_args(p)
    p.add_argument("--robots", default="10,25,50,100", help="team sizes for the processes benchmark")
    p.add_argument("--speedup", default="auto", help="speed-up of the processes benchmark: a number or auto")
    p.add_argument("--duration", type=float, help="simulated seconds per processes run (default: the scenario's)")
    p.add_argument("--json", action="store_true", help="one JSON object per line instead of a table")
    p.add_argument("--loss", help="links: kernel loss rates, e.g. 0,0.05,0.1,0.2 (root, network namespaces)")
    p.add_argument("--link", choices=("tcp", "udp"), default="tcp", help="links: the routers' link protocol")
    p.add_argument("--logs", default="logs", help="where the benchmark runs' logs go")
    p.add_argument("--gb", type=float, default=1.0, help="large-log: the log's size in GB (default 1)")
    p.add_argument("--log", metavar="MCAP", help="large-log: the log to measure, generated there if it does not exist "
                                               "(default: rac-large-log-<gb>gb.mcap in the temporary folder)")
    p.add_argument("--keep", action="store_true", help="large-log: keep a log it generated (default: deleted)")
    p.add_argument("--real-s", type=float, help="large-log: simulated seconds of the real lockstep run before the "
                                                "steady state is continued (default: the scenario's run.duration)")
    p.add_argument("--window-s", type=float, default=10.0, help="large-log: seconds of the real run's end repeated "
                                                                "to continue it (default 10)")
    p.add_argument("--tools", default="inspect,check,plot", help="large-log: which tools to measure")
    p.set_defaults(func=cmd_bench)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rac", description="Robust adaptive coverage for robot networks.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at debug level")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("config", help="print the resolved scenario as documented TOML")
    _scenario_args(p)
    p.add_argument("--bare", action="store_true", help="without the comments")
    p.set_defaults(func=cmd_config)

    p = sub.add_parser("run", help="the main job: one process per robot, a world, a recorder, a router")
    _scenario_args(p)
    p.add_argument("--logs", default="logs", help="where the MCAP log and process logs go (default logs/)")
    p.add_argument("--run-id", help="run id (default: time and a random suffix)")
    p.add_argument("--live", type=int, nargs="?", const=8765, metavar="PORT",
                   help="serve the run live to Foxglove over its WebSocket protocol on 127.0.0.1:PORT (default 8765)")
    p.add_argument("--robots", type=_parse_seeds, metavar="IDS",
                   help="start only these robots here, e.g. 0-3 (the others run on other hosts and join the router "
                        "named by network.connect; see docs/deployment.md)")
    p.set_defaults(func=cmd_run)

    for name, (_module, text) in NODES.items():  # handled before parsing (see main); listed for --help
        sub.add_parser(name, help=f"{text} (rac {name} -h for its options)", add_help=False)

    p = sub.add_parser("lockstep", help="run a scenario in one process, in simulated time")
    _scenario_args(p)
    p.add_argument("--log", metavar="MCAP", help="also write the run's records as a log that rac inspect, check "
                                                 "and plot read")
    p.set_defaults(func=cmd_lockstep)

    p = sub.add_parser("compare", help="the paper's comparison: robust, standard, clairvoyant over seeds")
    _scenario_args(p)
    p.add_argument("--seeds", type=_parse_seeds, default=[0, 1, 2, 3, 4], help="e.g. 0-4 (default)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel runs (default: cores)")
    p.add_argument("--out", help="output folder (default: logs/compare-<time>)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("sweep", help="a grid of parameters times seeds, every run checked")
    _scenario_args(p)
    p.add_argument("--param", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="an axis of the grid, e.g. faults.loss_rate=0,0.1,0.2 (repeatable)")
    p.add_argument("--seeds", type=_parse_seeds, default=[0, 1, 2, 3, 4])
    p.add_argument("--backend", choices=("lockstep", "processes"), default="lockstep")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="parallel lockstep runs; at most this many process runs at once, as the cores allow")
    _scheduler_arg(p)
    p.add_argument("--out", help="output folder (default logs/sweep-<time>)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("study", help="the documented studies: faults (loss, bursts, skew, drift, partition, crash), "
                                     "or scale (how the algorithm's times grow with n)")
    p.add_argument("form", nargs="?", choices=("faults", "scale"), default="faults",
                   help="which study (default faults)")
    p.add_argument("--seeds", type=_parse_seeds, default=None, help="default 0-11 (faults), 0,1 (scale)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    _scheduler_arg(p)
    p.add_argument("--out", help="output folder (default logs/study-<time> or logs/scale-<time>)")
    p.add_argument("--robots", default="10,25,50,100", help="scale: team sizes n")
    p.add_argument("--variants", default="default,perimeter,zeta",
                   help="scale: default (the paper), perimeter (the remedy: consensus weights l_ij / sum_k l_ik), "
                        "zeta (the paper's gain zeta sqrt(n / 10))")
    p.add_argument("--cap-base", type=float, default=60.0, help="scale: each run's time limit is this ...")
    p.add_argument("--cap-per-robot", type=float, default=6.0, help="scale: ... plus this times n (simulated s)")
    p.add_argument("-s", "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="scale: override a key of the study's scenario (repeatable)")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("inspect", help="summarise a recorded run (MCAP log)")
    p.add_argument("log", metavar="LOG", help="the run's .mcap file")
    p.add_argument("--json", action="store_true", help="the same summary as JSON")
    p.add_argument("--all", action="store_true", help="every topic, robot timeline and lossy link")
    p.add_argument("--strict", action="store_true", help="decode every field of every record (a robot state's a_hat "
                                                         "and an observation's samples too): slower")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("check", help="check a log's properties: true, false or unknown (exit 0, 1 or 2)")
    p.add_argument("log", help="a run's MCAP file")
    p.add_argument("--json", action="store_true", help="verdicts as JSON")
    p.add_argument("--only", help="comma-separated checker names")
    p.add_argument("--strict", action="store_true", help="decode every field of every record (a robot state's a_hat "
                                                         "and an observation's samples too): slower")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("plot", help="draw a recorded run's figures as PNG files")
    p.add_argument("log", metavar="LOG", help="the run's .mcap file")
    p.add_argument("--out", metavar="DIR", help="output folder (default: LOG without .mcap, plus -plots)")
    p.add_argument("--robot", type=int, help="whose phi_hat Fig. 3 shows (default: the first with a state)")
    p.set_defaults(func=cmd_plot)

    _bench_parser(sub)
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


if __name__ == "__main__":
    sys.exit(main())
