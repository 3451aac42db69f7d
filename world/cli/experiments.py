"""``rac compare``, ``basis``, ``sweep`` and ``study``: the experiments' commands and their arguments."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from protocol.lifecycle import ExitStatus
from world.cli.common import (
    base_dir,
    begin,
    check_report,
    command,
    dry_run_arg,
    emit_json,
    global_options,
    id_list,
    json_arg,
    load,
    names,
    number,
    output_folder,
    override_arg,
    parse_seeds,
    progress,
    report_arg,
    scheduler_arg,
    scheduler_of,
    team_sizes,
    warn_at_start,
    workers_arg,
    write_out,
    write_report,
)

CORES = os.cpu_count() or 1
_seconds = number(0.0, 1e6)


def _paths(paths: dict) -> str:
    return ", ".join(str(p) for p in paths.values())


def _seeds(seeds: list[int]) -> str:
    return f"{seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) else ",".join(map(str, seeds))


def cmd_compare(args: argparse.Namespace) -> int:
    from world.experiments.compare import (
        ALGORITHMS,
        claims,
        comparison_document,
        costs_table,
        metrics_table,
        parse_algorithms,
        run_comparison,
        write_costs,
        write_outputs,
    )
    from world.experiments.estimators import estimator_table, write_estimators
    from world.sim.truth import compute_truth

    scenario = load(args)
    algorithms, variants = parse_algorithms(args.algorithms) if args.algorithms else (ALGORITHMS, ())
    estimators = tuple(dict.fromkeys(variants + tuple(args.estimators or ())))
    out = output_folder(args.out, kind="compare")
    check_report(args)
    runs = len(args.seeds) * (len(algorithms) + len(estimators))
    begin(
        args, f"compare {', '.join(algorithms + estimators)} over {len(args.seeds)} seeds ({runs} lockstep runs) "
        f"into {out}", folders=(out,),
    )  # fmt: skip
    started = time.perf_counter()
    truth = compute_truth(scenario)
    warn_at_start(scenario, truth)
    truth, outcomes = run_comparison(
        scenario, args.seeds, workers=args.workers, algorithms=algorithms, estimators=estimators, truth=truth
    )
    paths = write_outputs(out, scenario, truth, outcomes)
    paths.update(write_costs(out, outcomes))
    found = claims(truth, outcomes)
    lines = [metrics_table(truth, outcomes, scenario), "", costs_table(outcomes), ""]
    lines += [f"[{'ok' if c.holds else 'NO'}] {c.text}: {c.value}" for c in found]
    if estimators:
        paths.update(write_estimators(out, scenario, truth, outcomes, estimators))
        lines += ["", estimator_table(truth, outcomes, estimators)]
    progress(f"{len(outcomes)} runs in {time.perf_counter() - started:.0f} s; wrote {_paths(paths)}")
    write_report(args, f"The paper's comparison: {scenario.run.name}, seeds {_seeds(args.seeds)}", "\n".join(lines))
    if args.json:
        costs = [{"algorithm": o.label, "seed": o.seed, **o.costs} for o in outcomes]
        document = comparison_document(scenario, truth, outcomes)
        emit_json({**document, "costs": costs, "paths": {k: str(p) for k, p in paths.items()}})
    else:
        write_out("\n".join(lines) + "\n")
    return ExitStatus.OK if all(c.holds for c in found) else ExitStatus.FAILED


def cmd_basis(args: argparse.Namespace) -> int:
    from world.experiments.basis import run_basis

    scenario = load(args)
    out = output_folder(args.out, kind="basis")
    check_report(args)
    begin(args, f"fit {len(args.sizes)} basis sizes into {out}", folders=(out,))
    result = run_basis(scenario, args.sizes, out, base_dir=base_dir(args))
    progress(f"wrote {result['markdown']}, {result['figure']}")
    write_report(
        args,
        f"Basis sizes: {scenario.field.kind} field",
        f"{result['table']}\n\nbasis.per_side = auto picks {result['why']}",
    )
    if args.json:
        emit_json(
            {k: result[k] for k in ("auto", "why", "fits")}
            | {"paths": [str(result["markdown"]), str(result["figure"])]}
        )
    else:
        write_out(f"{result['table']}\n\nbasis.per_side = auto picks {result['why']}\n")
    return ExitStatus.OK


def cmd_sweep(args: argparse.Namespace) -> int:
    from world.experiments.sweeps import parse_axis, run_sweep, write_sweep

    scenario = load(args)
    axes = [parse_axis(text) for text in args.param]
    out = output_folder(args.out, kind="sweep")
    points = 1
    for axis in axes:
        points *= len(axis.values)
    begin(args, f"run {points} points x {len(args.seeds)} seeds ({args.backend}) into {out}", folders=(out,))
    stats: dict[str, int] = {}
    rows = run_sweep(
        scenario, axes, args.seeds, backend=args.backend, workers=args.workers, logs_dir=out / "runs",
        scheduler=scheduler_of(args), stats=stats,
    )  # fmt: skip
    result = write_sweep(out, "sweep", rows, [a.key for a in axes], n_periods=scenario.robots.count)
    if args.scheduler:
        progress(f"{stats['runs']} runs on {args.scheduler}; {stats['retried']} run again after a worker died")
    progress("wrote " + _paths(result["paths"]))
    if args.json:
        emit_json(
            {"runs": rows, "summary": result["summary"], "paths": {k: str(p) for k, p in result["paths"].items()}}
        )
    else:
        write_out(result["table"] + "\n")
    return ExitStatus.OK


def cmd_study_faults(args: argparse.Namespace) -> int:
    from world.experiments.study import run_study

    out = output_folder(args.out, kind="study")
    check_report(args)
    seeds = args.seeds or list(range(12))
    begin(args, f"run the fault study over {len(seeds)} seeds into {out}", folders=(out,))
    result = run_study(out, seeds=seeds, workers=args.workers, scheduler=scheduler_of(args))
    retried = f"; {result['retried']} run again after a worker died" if args.scheduler else ""
    line = f"{result['runs']} runs in {result['seconds'] / 60:.1f} min{retried}; wrote {out}/study.md and figures"
    write_report(args, f"The fault study, seeds {_seeds(seeds)}", (out / "study.md").read_text())
    if args.json:
        sweeps = {name: r["summary"] for name, r in result["results"].items()}
        emit_json(
            {"runs": result["runs"], "seconds": result["seconds"], "retried": result["retried"], "sweeps": sweeps}
        )
        progress(line)
    else:
        write_out(line + "\n")
    return ExitStatus.OK


def cmd_study_algorithms(args: argparse.Namespace) -> int:
    from world.experiments.algorithms_study import run_study, stamp, study_cells, write_page

    out = output_folder(args.out, kind="algorithms")
    seeds = args.seeds or [0, 1, 2]
    chamber = args.chamber.resolve() if args.chamber else None
    begin(args, f"run the algorithms study ({study_cells(seeds, chamber)} lockstep runs) into {out}", folders=(out,))
    started, info = time.perf_counter(), stamp(sys.argv[1:])  # the commit that runs, not the one at the end
    cells, _ = run_study(
        seeds=seeds, workers=args.workers, chamber=chamber, overrides=args.overrides, progress=progress
    )
    page = write_page(out, cells, info, seeds=seeds, chamber=chamber, overrides=args.overrides)
    runs = sum(len(c.outcomes) for c in cells)
    line = f"{runs} runs in {(time.perf_counter() - started) / 60:.1f} min; wrote {page}"
    if args.json:
        emit_json({"runs": runs, "page": str(page), "out": str(out)})
        progress(line)
    else:
        write_out(line + "\n")
    return ExitStatus.OK


def cmd_study_scale(args: argparse.Namespace) -> int:
    from protocol.config import load_scenario
    from world.experiments.scale import SCALE_SCENARIO, run_scale, write_scale

    scenario = load_scenario(None, [*SCALE_SCENARIO, *args.overrides])
    out = output_folder(args.out, kind="scale")
    check_report(args)
    seeds = args.seeds or [0, 1]
    runs = len(args.robots) * len(seeds) * len(args.variants)
    begin(args, f"run the scale study ({runs} lockstep runs) into {out}", folders=(out,))
    started = time.perf_counter()
    rows = run_scale(
        scenario, robots=args.robots, seeds=seeds, variants=list(args.variants), workers=args.workers,
        cap_base=args.cap_base, cap_per_robot=args.cap_per_robot,
    )  # fmt: skip
    minutes = (time.perf_counter() - started) / 60
    result = write_scale(out, rows, minutes=minutes)
    progress(f"{len(rows)} runs in {minutes:.1f} min; wrote " + _paths(result["paths"]))
    write_report(args, "The scale study", result["table"])
    if args.json:
        emit_json({"runs": rows, "minutes": minutes, "paths": {k: str(p) for k, p in result["paths"].items()}})
    else:
        write_out(result["table"] + "\n")
    return ExitStatus.OK


def _regular_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    return path


def _basis_sizes(text: str) -> list[int]:
    return sorted(set(id_list(1, 60, "basis sizes")(text)))


def add_experiment_parsers(sub) -> None:
    from agents.estimator import DEAD_ZONES

    p = command(
        sub, "compare", "the paper's comparison: robust, standard, clairvoyant over seeds", scenario=True, report=True
    )
    p.add_argument("--seeds", type=parse_seeds, default=[0, 1, 2, 3, 4], help="e.g. 0-4 (default)")
    p.add_argument("--workers", type=workers_arg, default=CORES, help="parallel runs (default: cores)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: logs/compare-<time>)")
    p.add_argument(
        "--algorithms",
        metavar="LIST",
        help="the algorithms to compare (default robust,standard,clairvoyant): names of built-in algorithms or "
        "installed plugins (gp, ...), and robust dead-zone variants as robust:l2 or l2 (docs/algorithms.md)",
    )
    p.add_argument(
        "--estimators",
        type=names(tuple(DEAD_ZONES), "estimator.dead_zone values"),
        metavar="LIST",
        help="also run the robust algorithm with these estimator.dead_zone variants, e.g. "
        "verbatim,safe,l2,leakage,off (extra table and figures; docs/dead-zone.md)",
    )
    p.set_defaults(func=cmd_compare)

    p = command(
        sub,
        "basis",
        "how well each basis size fits the field, and what per_side = auto picks",
        scenario=True,
        report=True,
    )
    p.add_argument(
        "--sizes",
        type=_basis_sizes,
        default=list(range(5, 41, 5)),
        help="centres per side to fit, 1 to 60 (default 5,10,...,40; e.g. 5-40 for every one)",
    )
    p.add_argument("--out", metavar="DIR", help="output folder for basis.md and basis.png (default: logs/basis-<time>)")
    p.set_defaults(func=cmd_basis)

    p = command(sub, "sweep", "a grid of parameters times seeds, every run checked", scenario=True)
    p.add_argument(
        "--param", action="append", default=[], metavar="KEY=V1,V2,...",
        help="an axis of the grid, e.g. faults.loss_rate=0,0.1,0.2 (repeatable)",
    )  # fmt: skip
    p.add_argument("--seeds", type=parse_seeds, default=[0, 1, 2, 3, 4], help="e.g. 0-4 (default)")
    p.add_argument("--backend", choices=("lockstep", "processes"), default="lockstep")
    p.add_argument(
        "--workers", type=workers_arg, default=CORES,
        help="parallel lockstep runs; at most this many process runs at once, as the cores allow",
    )  # fmt: skip
    scheduler_arg(p)
    p.add_argument("--out", metavar="DIR", help="output folder (default logs/sweep-<time>)")
    p.set_defaults(func=cmd_sweep)

    _add_study_parser(sub)


def _add_study_parser(sub) -> None:
    from world.experiments.scale import VARIANTS

    p = sub.add_parser(
        "study",
        help="the documented studies: faults (loss, bursts, skew, drift, partition, crash; the default), "
        "scale (how the algorithm's times grow with n), or algorithms (robust against the GP baseline)",
    )
    forms = p.add_subparsers(dest="form", metavar="FORM")
    for parser in (p, command(forms, "faults", "the fault study (the default)", report=True)):
        parser.add_argument("--seeds", type=parse_seeds, default=None, help="default 0-11")
        parser.add_argument("--workers", type=workers_arg, default=CORES)
        scheduler_arg(parser)
        parser.add_argument("--out", metavar="DIR", help="output folder (default logs/study-<time>)")
        parser.set_defaults(func=cmd_study_faults)
    global_options(p)  # the study command itself runs the fault study: it takes the same options
    json_arg(p)
    report_arg(p)
    dry_run_arg(p)
    s = command(forms, "scale", "how the algorithm's times and its consensus grow with n", report=True)
    s.add_argument("--robots", type=team_sizes, default=[10, 25, 50, 100], help="team sizes n (default 10,25,50,100)")
    s.add_argument("--seeds", type=parse_seeds, default=None, help="default 0,1")
    s.add_argument(
        "--variants", type=names(tuple(VARIANTS), "variants"), default=("default", "perimeter", "zeta"),
        help="default (the paper), perimeter (the remedy: consensus weights l_ij / sum_k l_ik), "
        "zeta (the paper's gain zeta sqrt(n / 10))",
    )  # fmt: skip
    s.add_argument("--workers", type=workers_arg, default=CORES)
    s.add_argument("--cap-base", type=_seconds, default=60.0, help="each run's time limit is this ...")
    s.add_argument("--cap-per-robot", type=_seconds, default=6.0, help="... plus this times n (simulated s)")
    s.add_argument("--out", metavar="DIR", help="output folder (default logs/scale-<time>)")
    override_arg(s, "override a key of the study's scenario (repeatable)")
    s.set_defaults(func=cmd_study_scale)
    a = command(
        forms, "algorithms",
        "robust, l2, standard, clairvoyant and gp on four fields, at 0, 20 and 40% loss and with skew: a results page",
    )  # fmt: skip
    a.add_argument("--seeds", type=parse_seeds, default=None, help="default 0,1,2")
    a.add_argument("--workers", type=workers_arg, default=CORES)
    a.add_argument(
        "--chamber", type=_regular_file, metavar="CSV",
        help="the chamber's PAR map (par_empty_chamber_long.csv): its field is added to the study",
    )  # fmt: skip
    a.add_argument("--out", metavar="DIR", help="output folder (default logs/algorithms-<time>)")
    override_arg(a, "override a key of every run's scenario (repeatable)")
    a.set_defaults(func=cmd_study_algorithms)
