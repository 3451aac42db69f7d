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
         "router": ("world.nodes.router", "a loopback Zenoh router")}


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
        raise argparse.ArgumentTypeError(f"expected seeds like 0-4 or 0,2,5, got {text!r}")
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

    launcher = Launcher(_load(args), logs_dir=Path(args.logs), base_dir=_base_dir(args), run_id=args.run_id)
    report = launcher.run()
    print_report(report)
    return report.exit_code


def _warn_at_start(scenario, truth) -> None:
    """The one-line warning of a poorly fitting basis (world.sim.resolve.start_warning), on stderr."""
    from world.sim.resolve import start_warning

    warning = start_warning(scenario, truth)
    if warning:
        print(f"rac: {warning}", file=sys.stderr, flush=True)


def cmd_lockstep(args: argparse.Namespace) -> int:
    from protocol.wire import dumps
    from world.sim.lockstep import run_lockstep, summary
    from world.sim.truth import compute_truth

    scenario = _load(args)
    truth = compute_truth(scenario, base_dir=_base_dir(args))
    _warn_at_start(scenario, truth)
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
    from world.experiments.estimators import estimator_table, parse_estimators, write_estimators
    from world.sim.truth import compute_truth

    scenario = _load(args)
    estimators = parse_estimators(args.estimators) if args.estimators else ()
    out = Path(args.out or f"logs/compare-{time.strftime('%Y%m%d-%H%M%S')}")
    started = time.perf_counter()
    truth = compute_truth(scenario)
    _warn_at_start(scenario, truth)
    truth, outcomes = run_comparison(scenario, args.seeds, workers=args.workers, estimators=estimators, truth=truth)
    paths = write_outputs(out, scenario, truth, outcomes)
    print(metrics_table(truth, outcomes, scenario))
    print()
    found = claims(truth, outcomes)
    for c in found:
        print(f"[{'ok' if c.holds else 'NO'}] {c.text}: {c.value}")
    if estimators:
        paths.update(write_estimators(out, scenario, truth, outcomes, estimators))
        print()
        print(estimator_table(truth, outcomes, estimators))
    print(f"\n{len(outcomes)} runs in {time.perf_counter() - started:.0f} s; wrote " +
          ", ".join(str(p) for p in paths.values()))
    return ExitStatus.OK if all(c.holds for c in found) else ExitStatus.FAILED


def cmd_basis(args: argparse.Namespace) -> int:
    from world.experiments.basis import run_basis

    scenario = _load(args)
    out = Path(args.out or f"logs/basis-{time.strftime('%Y%m%d-%H%M%S')}")
    result = run_basis(scenario, args.sizes, out, base_dir=_base_dir(args))
    print(result["table"])
    print(f"\nbasis.per_side = auto picks {result['why']}")
    print(f"wrote {result['markdown']}, {result['figure']}")
    return ExitStatus.OK


def _parse_sizes(text: str) -> list[int]:
    try:
        sizes = _parse_seeds(text)
    except argparse.ArgumentTypeError:
        sizes = []
    if not sizes or min(sizes) < 1 or max(sizes) > 60:
        raise argparse.ArgumentTypeError(f"expected basis sizes from 1 to 60 like 5-40 or 5,10,20, got {text!r}")
    return sorted(set(sizes))


def cmd_sweep(args: argparse.Namespace) -> int:
    from world.experiments.sweeps import parse_axis, run_sweep, write_sweep

    scenario = _load(args)
    axes = [parse_axis(text) for text in args.param]
    out = Path(args.out or f"logs/sweep-{time.strftime('%Y%m%d-%H%M%S')}")
    rows = run_sweep(scenario, axes, args.seeds, backend=args.backend, workers=args.workers, logs_dir=out / "runs")
    result = write_sweep(out, "sweep", rows, [a.key for a in axes], n_periods=scenario.robots.count)
    print(result["table"])
    print("wrote " + ", ".join(str(p) for p in result["paths"].values()))
    return ExitStatus.OK


def cmd_study(args: argparse.Namespace) -> int:
    from world.experiments.study import run_study

    out = Path(args.out or f"logs/study-{time.strftime('%Y%m%d-%H%M%S')}")
    result = run_study(out, seeds=args.seeds, workers=args.workers)
    print(f"{result['runs']} runs in {result['seconds'] / 60:.1f} min; wrote {out}/study.md and figures")
    return ExitStatus.OK


def cmd_bench(args: argparse.Namespace) -> int:
    from world.experiments.bench import bench_core, bench_inspect, bench_processes

    if args.suite == "inspect":
        if not args.scenario:
            print("rac: error: rac bench inspect LOG: expected a log file", file=sys.stderr)
            return ExitStatus.USAGE
        _print_figures(f"inspect: rac inspect on {args.scenario}", bench_inspect(args.scenario))
        return ExitStatus.OK
    scenario = _load(args)
    if args.suite in ("core", "all"):
        _print_figures("core: one robot's control step in a full lockstep run (cell, integrals, dead zone, "
                       "adaptation)", bench_core(scenario))
    if args.suite in ("processes", "all"):
        counts = tuple(int(c) for c in args.robots.split(","))
        for row in bench_processes(scenario, counts, logs_dir=Path(args.logs)):
            _print_figures(f"processes: {row['robots']} robot processes at speed-up {row['speedup']}", row)
            sys.stdout.flush()
    return ExitStatus.OK


# ----------------------------------------------------------------------------- reading logs


def cmd_inspect(args: argparse.Namespace) -> int:
    from protocol.wire import dumps
    from world.analysis.runlog import read_run
    from world.analysis.summary import render, summarize

    summary = summarize(read_run(args.log))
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
    run = read_run(args.log)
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
    p.add_argument("--estimators", metavar="LIST",
                   help="also run the robust algorithm with these estimator.dead_zone variants, e.g. "
                        "verbatim,safe,l2,leakage,off (extra table and figures; docs/dead-zone.md)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("basis", help="how well each basis size fits the field, and what per_side = auto picks")
    _scenario_args(p)
    p.add_argument("--sizes", type=_parse_sizes, default=list(range(5, 41, 5)),
                   help="centres per side to fit (default 5,10,...,40; e.g. 5-40 for every one)")
    p.add_argument("--out", help="output folder for basis.md and basis.png (default: logs/basis-<time>)")
    p.set_defaults(func=cmd_basis)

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

    p = sub.add_parser("inspect", help="summarise a recorded run (MCAP log)")
    p.add_argument("log", metavar="LOG", help="the run's .mcap file")
    p.add_argument("--json", action="store_true", help="the same summary as JSON")
    p.add_argument("--all", action="store_true", help="every topic, robot timeline and lossy link")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("check", help="check a log's properties: true, false or unknown (exit 0, 1 or 2)")
    p.add_argument("log", help="a run's MCAP file")
    p.add_argument("--json", action="store_true", help="verdicts as JSON")
    p.add_argument("--only", help="comma-separated checker names")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("plot", help="draw a recorded run's figures as PNG files")
    p.add_argument("log", metavar="LOG", help="the run's .mcap file")
    p.add_argument("--out", metavar="DIR", help="output folder (default: LOG without .mcap, plus -plots)")
    p.add_argument("--robot", type=int, help="whose phi_hat Fig. 3 shows (default: the first with a state)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("bench", help="benchmarks that print figures")
    p.add_argument("suite", choices=("core", "processes", "inspect", "all"),
                   help="which benchmark (inspect takes a log in place of the scenario)")
    _scenario_args(p)
    p.add_argument("--robots", default="10,25,50", help="team sizes for the processes benchmark")
    p.add_argument("--logs", default="logs", help="where the benchmark runs' logs go")
    p.set_defaults(func=cmd_bench)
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
