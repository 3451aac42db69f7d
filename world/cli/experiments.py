"""``rac compare``, ``basis``, ``sweep``, ``study`` and ``bench``: the experiments' commands and their arguments."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from protocol.lifecycle import ExitStatus
from world.cli.common import (
    base_dir,
    load,
    output_folder,
    override_arg,
    parse_seeds,
    print_figures,
    scenario_args,
    scheduler_arg,
    warn_at_start,
    write_out,
)


def cmd_compare(args: argparse.Namespace) -> int:
    from world.experiments.compare import (
        ALGORITHMS,
        claims,
        costs_table,
        metrics_table,
        parse_algorithms,
        run_comparison,
        write_costs,
        write_outputs,
    )
    from world.experiments.estimators import estimator_table, parse_estimators, write_estimators
    from world.sim.truth import compute_truth

    scenario = load(args)
    algorithms, variants = parse_algorithms(args.algorithms) if args.algorithms else (ALGORITHMS, ())
    estimators = tuple(dict.fromkeys(variants + (parse_estimators(args.estimators) if args.estimators else ())))
    out = output_folder(args.out, kind="compare")
    started = time.perf_counter()
    truth = compute_truth(scenario)
    warn_at_start(scenario, truth)
    truth, outcomes = run_comparison(
        scenario, args.seeds, workers=args.workers, algorithms=algorithms, estimators=estimators, truth=truth
    )
    paths = write_outputs(out, scenario, truth, outcomes)
    paths.update(write_costs(out, outcomes))
    print(metrics_table(truth, outcomes, scenario))
    print()
    print(costs_table(outcomes))
    print()
    found = claims(truth, outcomes)
    for c in found:
        print(f"[{'ok' if c.holds else 'NO'}] {c.text}: {c.value}")
    if estimators:
        paths.update(write_estimators(out, scenario, truth, outcomes, estimators))
        print()
        print(estimator_table(truth, outcomes, estimators))
    print(
        f"\n{len(outcomes)} runs in {time.perf_counter() - started:.0f} s; wrote "
        + ", ".join(str(p) for p in paths.values())
    )
    return ExitStatus.OK if all(c.holds for c in found) else ExitStatus.FAILED


def cmd_basis(args: argparse.Namespace) -> int:
    from world.experiments.basis import run_basis

    scenario = load(args)
    out = output_folder(args.out, kind="basis")
    result = run_basis(scenario, args.sizes, out, base_dir=base_dir(args))
    print(result["table"])
    print(f"\nbasis.per_side = auto picks {result['why']}")
    print(f"wrote {result['markdown']}, {result['figure']}")
    return ExitStatus.OK


def _parse_sizes(text: str) -> list[int]:
    try:
        sizes = parse_seeds(text)
    except argparse.ArgumentTypeError:
        sizes = []
    if not sizes or min(sizes) < 1 or max(sizes) > 60:
        raise argparse.ArgumentTypeError(f"expected basis sizes from 1 to 60 like 5-40 or 5,10,20, got {text!r}")
    return sorted(set(sizes))


def cmd_sweep(args: argparse.Namespace) -> int:
    from world.experiments.sweeps import parse_axis, run_sweep, write_sweep

    scenario = load(args)
    axes = [parse_axis(text) for text in args.param]
    out = output_folder(args.out, kind="sweep")
    stats: dict[str, int] = {}
    rows = run_sweep(
        scenario,
        axes,
        args.seeds,
        backend=args.backend,
        workers=args.workers,
        logs_dir=out / "runs",
        scheduler=args.scheduler,
        stats=stats,
    )
    result = write_sweep(out, "sweep", rows, [a.key for a in axes], n_periods=scenario.robots.count)
    print(result["table"])
    if args.scheduler:
        print(f"{stats['runs']} runs on {args.scheduler}; {stats['retried']} run again after a worker died")
    print("wrote " + ", ".join(str(p) for p in result["paths"].values()))
    return ExitStatus.OK


def cmd_study(args: argparse.Namespace) -> int:
    if args.form == "scale":
        return cmd_study_scale(args)
    if args.form == "algorithms":
        return cmd_study_algorithms(args)
    from world.experiments.study import run_study

    out = output_folder(args.out, kind="study")
    result = run_study(out, seeds=args.seeds or list(range(12)), workers=args.workers, scheduler=args.scheduler)
    retried = f"; {result['retried']} run again after a worker died" if args.scheduler else ""
    print(f"{result['runs']} runs in {result['seconds'] / 60:.1f} min{retried}; wrote {out}/study.md and figures")
    return ExitStatus.OK


def cmd_study_algorithms(args: argparse.Namespace) -> int:
    from protocol.errors import ConfigError, Described
    from world.experiments.algorithms_study import run_study, stamp, write_page

    chamber = Path(args.chamber).resolve() if args.chamber else None
    if chamber is not None and not chamber.is_file():
        raise ConfigError("--chamber", "the chamber's CSV of samples", Described(f"{chamber}: no such file"))
    out = output_folder(args.out, kind="algorithms")
    seeds = args.seeds or [0, 1, 2]
    started, info = time.perf_counter(), stamp(sys.argv[1:])  # the commit that runs, not the one at the end
    cells, _ = run_study(seeds=seeds, workers=args.workers, chamber=chamber, overrides=args.overrides)
    page = write_page(out, cells, info, seeds=seeds, chamber=chamber, overrides=args.overrides)
    print(f"{sum(len(c.outcomes) for c in cells)} runs in {(time.perf_counter() - started) / 60:.1f} min; wrote {page}")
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
    scenario = load_scenario(None, [*SCALE_SCENARIO, *args.overrides])
    out = output_folder(args.out, kind="scale")
    started = time.perf_counter()
    try:
        rows = run_scale(
            scenario,
            robots=robots,
            seeds=args.seeds or [0, 1],
            variants=variants,
            workers=args.workers,
            cap_base=args.cap_base,
            cap_per_robot=args.cap_per_robot,
        )
    except ValueError as exc:
        print(f"rac: error: --{exc}", file=sys.stderr)
        return ExitStatus.USAGE
    minutes = (time.perf_counter() - started) / 60
    result = write_scale(out, rows, minutes=minutes)
    print(result["table"])
    print(f"\n{len(rows)} runs in {minutes:.1f} min; wrote " + ", ".join(str(p) for p in result["paths"].values()))
    return ExitStatus.OK


def cmd_bench(args: argparse.Namespace) -> int:
    from protocol.config import with_algorithm
    from protocol.wire import dumps
    from world.experiments.bench import bench_core, bench_inspect, bench_processes, bench_wire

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
        print_figures(f"inspect: rac inspect on {args.scenario}", bench_inspect(args.scenario))
        return ExitStatus.OK
    scenario = load(args)
    if args.suite in ("core", "all"):
        for kind in _bench_algorithms(args, scenario):
            figures = bench_core(with_algorithm(scenario, kind))
            if args.json:
                print(dumps(figures))
            else:
                print_figures(
                    f"core: one {kind} robot's control step in a full lockstep run, and what each robot sends a tick",
                    figures,
                )
            sys.stdout.flush()
    if args.suite in ("wire", "all"):
        figures = bench_wire(scenario)
        if args.json:
            print(dumps(figures))
        else:
            print_figures("wire: a robot's strict decodes and encodes of one tick's records, in a warm loop", figures)
    if args.suite in ("processes", "all"):
        try:
            counts = tuple(int(c) for c in args.robots.split(","))
            speedup = args.speedup if args.speedup == "auto" else float(args.speedup)
        except ValueError:
            print(
                f"rac: error: --robots {args.robots!r} / --speedup {args.speedup!r}: expected counts like "
                "10,25 and a number or auto",
                file=sys.stderr,
            )
            return ExitStatus.USAGE
        for row in bench_processes(scenario, counts, logs_dir=Path(args.logs), speedup=speedup, duration=args.duration):
            if args.json:
                print(dumps(row))
            else:
                print_figures(f"processes: {row['robots']} robot processes at speed-up {row['speedup']}", row)
            sys.stdout.flush()
    return ExitStatus.OK


def _bench_algorithms(args: argparse.Namespace, scenario) -> tuple[str, ...]:
    """rac bench core --algorithms robust,gp: the algorithms to measure (default: the scenario's)."""
    from agents.plugins import find
    from protocol.errors import ConfigError

    if not args.algorithms:
        return (scenario.run.algorithm,)
    names = tuple(dict.fromkeys(a.strip() for a in args.algorithms.split(",") if a.strip()))
    if not names:
        raise ConfigError("--algorithms", "a comma-separated list of algorithms, e.g. robust,gp", args.algorithms)
    for name in names:
        find(name, key="--algorithms")
    return names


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
        print(
            f"rac: error: --tools: expected names among inspect, check, plot, got {', '.join(unknown)}", file=sys.stderr
        )
        return ExitStatus.USAGE
    figures = bench_large_log(
        load(args),
        gb=args.gb,
        log=log,
        keep=args.keep,
        real_s=args.real_s,
        window_s=args.window_s,
        tools=tools,
        progress=lambda text: print(f"generating {log}: {text}", file=sys.stderr, flush=True),
    )
    write_out(dumps(figures, indent=1) + "\n")
    return ExitStatus.OK


def add_bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks that print figures")
    p.add_argument(
        "suite",
        choices=("core", "wire", "processes", "inspect", "links", "large-log", "all"),
        help="which benchmark (inspect takes a log in place of the scenario; large-log generates a log "
        "of --gb GB from the scenario, unless --log names one that exists, and measures rac inspect, "
        "check and plot on it)",
    )
    scenario_args(p)
    p.add_argument(
        "--algorithms", metavar="LIST", help="core: the algorithms to measure, e.g. robust,gp (default: the scenario's)"
    )
    p.add_argument("--robots", default="10,25,50,100", help="team sizes for the processes benchmark")
    p.add_argument("--speedup", default="auto", help="speed-up of the processes benchmark: a number or auto")
    p.add_argument("--duration", type=float, help="simulated seconds per processes run (default: the scenario's)")
    p.add_argument("--json", action="store_true", help="one JSON object per line instead of a table")
    p.add_argument("--loss", help="links: kernel loss rates, e.g. 0,0.05,0.1,0.2 (root, network namespaces)")
    p.add_argument("--link", choices=("tcp", "udp"), default="tcp", help="links: the routers' link protocol")
    p.add_argument("--logs", default="logs", help="where the benchmark runs' logs go")
    p.add_argument("--gb", type=float, default=1.0, help="large-log: the log's size in GB (default 1)")
    p.add_argument(
        "--log",
        metavar="MCAP",
        help="large-log: the log to measure, generated there if it does not exist "
        "(default: rac-large-log-<gb>gb.mcap in the temporary folder)",
    )
    p.add_argument("--keep", action="store_true", help="large-log: keep a log it generated (default: deleted)")
    p.add_argument(
        "--real-s",
        type=float,
        help="large-log: simulated seconds of the real lockstep run before the "
        "steady state is continued (default: the scenario's run.duration)",
    )
    p.add_argument(
        "--window-s",
        type=float,
        default=10.0,
        help="large-log: seconds of the real run's end repeated to continue it (default 10)",
    )
    p.add_argument("--tools", default="inspect,check,plot", help="large-log: which tools to measure")
    p.set_defaults(func=cmd_bench)


def add_experiment_parsers(sub) -> None:
    p = sub.add_parser(
        "compare", help="the paper's comparison: robust, standard, clairvoyant (or --algorithms) over seeds"
    )
    scenario_args(p)
    p.add_argument("--seeds", type=parse_seeds, default=[0, 1, 2, 3, 4], help="e.g. 0-4 (default)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel runs (default: cores)")
    p.add_argument("--out", help="output folder (default: logs/compare-<time>)")
    p.add_argument(
        "--algorithms",
        metavar="LIST",
        help="the algorithms to compare (default robust,standard,clairvoyant): names of built-in algorithms or "
        "installed plugins (gp, ...), and robust dead-zone variants as robust:l2 or l2 (docs/algorithms.md)",
    )
    p.add_argument(
        "--estimators",
        metavar="LIST",
        help="also run the robust algorithm with these estimator.dead_zone variants, e.g. "
        "verbatim,safe,l2,leakage,off (extra table and figures; docs/dead-zone.md)",
    )
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("basis", help="how well each basis size fits the field, and what per_side = auto picks")
    scenario_args(p)
    p.add_argument(
        "--sizes",
        type=_parse_sizes,
        default=list(range(5, 41, 5)),
        help="centres per side to fit (default 5,10,...,40; e.g. 5-40 for every one)",
    )
    p.add_argument("--out", help="output folder for basis.md and basis.png (default: logs/basis-<time>)")
    p.set_defaults(func=cmd_basis)

    p = sub.add_parser("sweep", help="a grid of parameters times seeds, every run checked")
    scenario_args(p)
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="an axis of the grid, e.g. faults.loss_rate=0,0.1,0.2 (repeatable)",
    )
    p.add_argument("--seeds", type=parse_seeds, default=[0, 1, 2, 3, 4])
    p.add_argument("--backend", choices=("lockstep", "processes"), default="lockstep")
    p.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="parallel lockstep runs; at most this many process runs at once, as the cores allow",
    )
    scheduler_arg(p)
    p.add_argument("--out", help="output folder (default logs/sweep-<time>)")
    p.set_defaults(func=cmd_sweep)

    add_study_parser(sub)


def add_study_parser(sub) -> None:
    p = sub.add_parser(
        "study",
        help="the documented studies: faults (loss, bursts, skew, drift, partition, crash), "
        "scale (how the algorithm's times grow with n), or algorithms (the results page against the GP)",
    )
    p.add_argument(
        "form",
        nargs="?",
        choices=("faults", "scale", "algorithms"),
        default="faults",
        help="which study (default faults; algorithms: robust, l2, standard, clairvoyant and gp on four fields, "
        "at 0, 20 and 40%% loss and with skew, as a results page)",
    )
    p.add_argument("--seeds", type=parse_seeds, default=None, help="default 0-11 (faults), 0,1 (scale)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    scheduler_arg(p)
    p.add_argument("--out", help="output folder (default logs/study-<time> or logs/scale-<time>)")
    p.add_argument("--robots", default="10,25,50,100", help="scale: team sizes n")
    p.add_argument("--chamber", metavar="CSV", help="algorithms: the chamber's PAR map (par_empty_chamber_long.csv)")
    p.add_argument(
        "--variants",
        default="default,perimeter,zeta",
        help="scale: default (the paper), perimeter (the remedy: consensus weights l_ij / sum_k l_ik), "
        "zeta (the paper's gain zeta sqrt(n / 10))",
    )
    p.add_argument("--cap-base", type=float, default=60.0, help="scale: each run's time limit is this ...")
    p.add_argument("--cap-per-robot", type=float, default=6.0, help="scale: ... plus this times n (simulated s)")
    override_arg(p, "scale: override a key of the study's scenario (repeatable)")
    p.set_defaults(func=cmd_study)
