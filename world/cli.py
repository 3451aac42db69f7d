"""``rac``: the command line. Every subcommand reads a scenario (file and ``--set key=value``).

Exit status: 0 done (and converged, for runs), 1 a run or process failed, 2 bad input (scenario,
files, arguments), 3 a run reached its time limit without converging, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from protocol.lifecycle import configure_logging, pin_blas

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_NOT_CONVERGED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="scenario TOML file (default: the built-in defaults)")
    p.add_argument("-s", "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. -s robots.count=25 (repeatable)")


def _load(args: argparse.Namespace):
    from protocol.config import load_scenario

    return load_scenario(args.scenario, args.overrides)


def _base_dir(args: argparse.Namespace) -> Path | None:
    return Path(args.scenario).resolve().parent if args.scenario else None


def _parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            lo, hi = part.split("-", 1)
            out.extend(range(int(lo), int(hi) + 1))
        elif part:
            out.append(int(part))
    if not out or min(out) < 0:
        raise argparse.ArgumentTypeError(f"expected seeds like 0-4 or 0,2,5, got {text!r}")
    return out


# ----------------------------------------------------------------------------- subcommands


def cmd_config(args: argparse.Namespace) -> int:
    from protocol.config import scenario_to_toml

    sys.stdout.write(scenario_to_toml(_load(args), with_docs=not args.bare))
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from world.nodes.launcher import Launcher, print_report

    scenario = _load(args)
    launcher = Launcher(scenario, logs_dir=Path(args.logs), base_dir=_base_dir(args), run_id=args.run_id)
    report = launcher.run()
    print_report(report)
    return report.exit_code


def _exec_module(module: str, argv: list[str]) -> int:
    """Become ``python -m module argv``: the process's own entry point, with nothing of ours around it."""
    os.execv(sys.executable, [sys.executable, "-m", module, *argv])
    return EXIT_FAILED  # not reached


def cmd_lockstep(args: argparse.Namespace) -> int:
    from world.sim.lockstep import run_lockstep, summary
    from world.sim.truth import compute_truth

    scenario = _load(args)
    truth = compute_truth(scenario, base_dir=_base_dir(args))
    last = [-math.inf]

    def progress(world, states) -> None:
        if world.t - last[0] >= 5.0 - 1e-9:
            last[0] = world.t
            phases = " ".join(s.phase[:2] for s in states)
            print(f"t={world.t:6.2f}s  {phases}", flush=True)

    result = run_lockstep(scenario, truth, on_tick=progress)
    print(json.dumps(summary(result, truth), indent=1))
    return EXIT_OK if result.converged or not scenario.run.stop_on_convergence else EXIT_NOT_CONVERGED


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
    return EXIT_OK if all(c.holds for c in found) else EXIT_FAILED


def _print_figures(title: str, figures: dict) -> None:
    width = max(len(k) for k in figures)
    print(title)
    for k, v in figures.items():
        print(f"  {k:<{width}}  {v:.4g}" if isinstance(v, float) else f"  {k:<{width}}  {v}")


def cmd_bench(args: argparse.Namespace) -> int:
    from world.experiments.bench import bench_core, bench_processes

    if args.suite == "inspect":
        from world.analysis.summary import bench_inspect

        if not args.scenario:
            print("rac: error: rac bench inspect LOG: expected a log file", file=sys.stderr)
            return EXIT_USAGE
        _print_figures(f"inspect: rac inspect on {args.scenario}", bench_inspect(args.scenario))
        return EXIT_OK
    scenario = _load(args)
    if args.suite in ("core", "all"):
        _print_figures("core: one robot's control step in a full lockstep run (cell, integrals, dead zone, "
                       "adaptation)", bench_core(scenario))
    if args.suite in ("processes", "all"):
        counts = tuple(int(c) for c in args.robots.split(","))
        for row in bench_processes(scenario, counts, logs_dir=Path(args.logs)):
            _print_figures(f"processes: {row['robots']} robot processes at speed-up {row['speedup']}", row)
            sys.stdout.flush()
    return EXIT_OK


def cmd_check(args: argparse.Namespace) -> int:
    from world.analysis.checkers import check_trace, exit_status
    from world.analysis.runlog import read_run
    from world.analysis.legacy_trace import trace_from_log

    run = read_run(args.log)
    if run.scenario is None:
        from protocol.errors import LogReadError
        raise LogReadError(f"{args.log}: expected a run's scenario in the log's metadata, found none")
    verdicts = check_trace(trace_from_log(run), only=args.only.split(",") if args.only else None)
    if args.json:
        print(json.dumps({"log": str(args.log), "damage": run.damage.describe(),
                          "verdicts": [v.as_dict() for v in verdicts]}, default=float))
    else:
        print(f"{args.log}: {run.damage.describe()}")
        width = max(len(v.name) for v in verdicts)
        for v in verdicts:
            print(f"  {v.status:<7} {v.name:<{width}}  {v.detail}")
            for example in v.counterexamples[:3]:
                print(f"          {' ' * width}  e.g. {example}")
    return exit_status(verdicts)


def cmd_sweep(args: argparse.Namespace) -> int:
    from world.experiments.sweeps import parse_axis, run_sweep, write_sweep

    scenario = _load(args)
    axes = [parse_axis(text) for text in args.param]
    out = Path(args.out or f"logs/sweep-{time.strftime('%Y%m%d-%H%M%S')}")
    rows = run_sweep(scenario, axes, args.seeds, backend=args.backend, workers=args.workers,
                     logs_dir=out / "runs")
    result = write_sweep(out, "sweep", rows, [a.key for a in axes], n_periods=scenario.robots.count)
    print(result["table"])
    print("wrote " + ", ".join(str(p) for p in result["paths"].values()))
    return EXIT_OK


def cmd_study(args: argparse.Namespace) -> int:
    from world.experiments.study import run_study

    out = Path(args.out or f"logs/study-{time.strftime('%Y%m%d-%H%M%S')}")
    result = run_study(out, seeds=args.seeds, workers=args.workers)
    print(f"{result['runs']} runs in {result['seconds'] / 60:.1f} min; wrote {out}/study.md and figures")
    return EXIT_OK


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
    p.set_defaults(func=cmd_run)

    for name, module, text in (("robot", "agents", "one robot process (python -m agents)"),
                               ("world", "world.nodes.world_process", "the world process of a run"),
                               ("recorder", "world.nodes.recorder", "the recorder of a run"),
                               ("router", "world.nodes.router", "a loopback Zenoh router")):
        p = sub.add_parser(name, help=text, add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=lambda a, m=module: _exec_module(m, a.rest))

    p = sub.add_parser("lockstep", help="run a scenario in one process, in simulated time")
    _scenario_args(p)
    p.set_defaults(func=cmd_lockstep)

    p = sub.add_parser("compare", help="the paper's comparison: robust, standard, clairvoyant over seeds")
    _scenario_args(p)
    p.add_argument("--seeds", type=_parse_seeds, default=[0, 1, 2, 3, 4], help="e.g. 0-4 (default)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel runs (default: cores)")
    p.add_argument("--out", help="output folder (default: logs/compare-<time>)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("check", help="check a log's properties: true, false or unknown (exit 0, 1 or 2)")
    p.add_argument("log", help="a run's MCAP file")
    p.add_argument("--json", action="store_true", help="verdicts as JSON")
    p.add_argument("--only", help="comma-separated checker names")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("sweep", help="a grid of parameters times seeds, every run checked")
    _scenario_args(p)
    p.add_argument("--param", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="an axis of the grid, e.g. faults.loss_rate=0,0.1,0.2 (repeatable)")
    p.add_argument("--seeds", type=_parse_seeds, default=[0, 1, 2, 3, 4])
    p.add_argument("--backend", choices=("lockstep", "processes"), default="lockstep")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel lockstep runs")
    p.add_argument("--out", help="output folder (default logs/sweep-<time>)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("study", help="the documented fault study (loss, bursts, skew, drift, partition, crash)")
    p.add_argument("--seeds", type=_parse_seeds, default=list(range(12)))
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--out", help="output folder (default logs/study-<time>)")
    p.set_defaults(func=cmd_study)

    from world import log_commands

    log_commands.add_commands(sub)

    p = sub.add_parser("bench", help="benchmarks that print figures")
    p.add_argument("suite", choices=("core", "processes", "inspect", "all"),
                   help="which benchmark (inspect takes a log in place of the scenario)")
    _scenario_args(p)
    p.add_argument("--robots", default="10,25,50", help="team sizes for the processes benchmark")
    p.add_argument("--logs", default="logs", help="where the benchmark runs' logs go")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    pin_blas()
    from protocol.errors import ConfigError, FieldDataError, LogReadError, RuntimeFailure

    args = build_parser().parse_args(argv)
    configure_logging("rac", verbose=args.verbose)
    try:
        return args.func(args)
    except (ConfigError, FieldDataError, LogReadError) as exc:
        print(f"rac: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except RuntimeFailure as exc:
        print(f"rac: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("rac: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
