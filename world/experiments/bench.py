"""Benchmarks that print figures (never timed tests).

The machines are shared and noisy, so every timing is printed beside a reference measured in the
same run: a 225 x 225 Cholesky factorisation, the single most expensive operation of a control step.
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from protocol.config import replace_in
from protocol.errors import RuntimeFailure, WireError
from protocol.scenario import Scenario
from protocol.wire import decode
from world.sim.lockstep import run_lockstep
from world.sim.truth import compute_truth


def reference_cholesky_ms(m: int = 225, repeats: int = 200) -> float:
    """Median time of one m x m Cholesky (LAPACK dpotrf) on this machine, now."""
    from agents.estimator import cholesky

    rng = np.random.default_rng(0)
    x = rng.standard_normal((m, 2 * m))
    a = x @ x.T / m + 1e-6 * np.eye(m)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        cholesky(a)
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def bench_core(scenario: Scenario) -> dict[str, Any]:
    """One robot's control step inside a full lockstep run of the scenario's algorithm, the bytes each robot
    sends per tick (by key: state, flood, cmd, event), and the runner's speed."""
    from world.experiments.compare import RunCosts

    truth = compute_truth(scenario)
    before = reference_cholesky_ms()
    step_times: list[float] = []
    costs = RunCosts()
    started = time.perf_counter()
    result = run_lockstep(scenario, truth, step_times=step_times, sink=costs)
    wall = time.perf_counter() - started
    after = reference_cholesky_ms()
    ms = 1e3 * np.array(step_times)
    ticks = len(result.trajectory)
    ref = (before + after) / 2
    per = scenario.robots.count * ticks
    sent = {f"{kind}_bytes_per_tick": costs.bytes[kind] / per for kind in ("state", "flood", "cmd", "event")}
    return {
        "algorithm": scenario.run.algorithm,
        "robots": scenario.robots.count,
        "m": truth.geometry.basis.m,
        "converged": result.converged,
        "bytes_per_tick": sum(costs.bytes.values()) / per,
        "neighbour_bytes_per_tick": (costs.bytes["state"] + costs.bytes["flood"]) / per,
        **sent,
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
        "steps": len(ms),
        "step_median_ms": float(np.median(ms)),
        "step_p90_ms": float(np.percentile(ms, 90)),
        "step_mean_ms": float(ms.mean()),
        "reference_cholesky_ms": ref,
        "step_median_over_cholesky": float(np.median(ms)) / ref,
        "lockstep_wall_s": wall,
        "lockstep_ticks_per_s": ticks / wall,
        "lockstep_robot_steps_per_s": len(ms) / wall,
        "simulated_s": result.end_time,
        "simulated_over_wall": result.end_time / wall,
    }


def bench_wire(scenario: Scenario, repeats: int = 2000) -> dict[str, Any]:
    """The strict decode (``protocol.wire.decode`` with the run's limits) and the encode of what a robot
    reads and writes every tick, at the scenario's m and n, in a warm loop: the median of ``repeats``."""
    from protocol.records import CommandMsg, Observation, RobotStateMsg
    from protocol.wire import Limits, decode, encode

    limits = Limits.of(scenario)
    n, m = limits.n, limits.m
    xmin, xmax, ymin, ymax = limits.bounds
    centre = ((xmin + xmax) / 2, (ymin + ymax) / 2)
    rng = np.random.default_rng(0)
    state = RobotStateMsg(
        robot=0, seq=1, stamp=1.0, tick=20, position=centre,
        a_hat=rng.uniform(scenario.estimator.a_min, scenario.estimator.a_max, m), mode=2, phase="cover",
        used=tuple(range(1, min(n, 7))), centroid=centre, lam_max=2.0, lam_min=0.5, beta_norm=0.1, mass=1.0,
    )  # fmt: skip
    samples = [(*centre, 0.5)] * scenario.sensor.samples_per_tick  # what the world sends each tick
    observation = Observation(
        robot=0, seq=1, stamp=1.0, tick=20, position=centre, samples=samples, neighbours=tuple(range(1, min(n, 7)))
    )
    command = CommandMsg(robot=0, seq=1, stamp=1.0, tick=20, velocity=(0.01, 0.0))

    def median_us(f: Any) -> float:
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            f()
            times.append(time.perf_counter() - t)
        return 1e6 * statistics.median(times)

    state_bytes, observation_bytes = encode(state), encode(observation)
    figures: dict[str, Any] = {"robots": n, "m": m, "state_bytes": len(state_bytes)}
    figures["decode_state_us"] = median_us(lambda: decode(RobotStateMsg, state_bytes, limits))
    figures["decode_observation_us"] = median_us(lambda: decode(Observation, observation_bytes, limits))
    figures["encode_state_us"] = median_us(lambda: encode(state))
    figures["encode_command_us"] = median_us(lambda: encode(command))
    figures["reference_cholesky_ms"] = reference_cholesky_ms()
    figures["decode_state_over_cholesky"] = figures["decode_state_us"] / 1e3 / figures["reference_cholesky_ms"]
    return figures


def bench_processes(
    scenario: Scenario,
    counts: tuple[int, ...] = (10, 25, 50, 100),
    *,
    logs_dir: Path,
    speedup: float | str = "auto",
    duration: float | None = None,
    fidelity_for: tuple[int, ...] = (10,),
) -> list[dict]:
    """The scenario as real processes at several team sizes: the issue-13 figures per size (speed-up,
    outcome, simulated and wall s, robot CPU per tick against the median control step measured in the
    same run, missed ticks, memory, startup), and for the sizes in ``fidelity_for`` the final true cost
    against a lockstep run of the same scenario."""
    from world.analysis.costs import runtime_costs
    from world.analysis.runlog import read_run
    from world.nodes.launcher import Launcher

    out = []
    for n in counts:
        changes: dict[str, object] = {"robots.count": n, "network.speedup": speedup}
        if duration is not None:
            changes["run.duration"] = duration
        s = replace_in(scenario, **changes)
        report = Launcher(s, logs_dir=logs_dir, progress=None).run()
        w, r = report.world, report.recorder
        robots = [u for name, u in report.usage.items() if name.startswith("robot")]
        costs = runtime_costs(read_run(report.log_path)) if report.log_path is not None else None
        row = {
            "robots": n,
            "speedup": report.speedup,
            "outcome": report.outcome,
            "sim_s": report.simulated_s,
            "wall_s": report.wall_s,
            "robot_cpu_per_tick_ms": costs and costs["robot_cpu_per_tick_ms"],
            "control_step_ms": costs and costs["control_step_ms"],
            "ratio": costs and costs["ratio"],
            "missed_tick_fraction": w.missed_ticks / w.ticks if w is not None and w.ticks else None,
            "rss_mb_per_robot": statistics.fmean(u.rss_mb for u in robots) if robots else None,
            "startup_s": report.startup_s,
            "host_steal": report.steal_share,
            "robots_reporting": costs and costs["robots_reporting"],
            "step_share": costs and costs["step_share"],
            "world_cpu_s": report.usage["world"].cpu_s if "world" in report.usage else None,
            "recorder_cpu_s": report.usage["recorder"].cpu_s if "recorder" in report.usage else None,
            "router_cpu_s": report.usage["router"].cpu_s if "router" in report.usage else None,
            "messages": r.messages if r else None,
            "bytes_per_message": r.bytes / r.messages if r and r.messages else None,
            "sequence_gaps": r.sequences.total_gaps if r else None,
            "cost_ratio": w.cost_ratio if w else None,
            "log": str(report.log_path),
            "log_problem": report.log_problem,
        }
        if n in fidelity_for and w is not None and w.cost is not None:
            lock = run_lockstep(s, compute_truth(s))
            row.update(lockstep_cost=lock.final.cost, fidelity_cost_rel=abs(w.cost - lock.final.cost) / lock.final.cost)
        out.append(row)
    return out


def bench_inspect(path: str | Path) -> dict[str, Any]:
    """How long ``rac inspect`` takes on one log, and its peak memory: reading, summarising (with the
    checkers), rendering."""
    from world.analysis.runlog import read_run
    from world.analysis.summary import checkers_section, summarize
    from world.analysis.summary_text import render

    started = time.perf_counter()
    run = read_run(path)
    read_s = time.perf_counter() - started
    t = time.perf_counter()
    summary = summarize(run, with_checks=False)
    summary_s = time.perf_counter() - t
    t = time.perf_counter()
    summary.checkers = checkers_section(run)
    checks_s = time.perf_counter() - t
    t = time.perf_counter()
    render(summary)
    render_s = time.perf_counter() - t
    total = time.perf_counter() - started
    return {
        "path": str(path),
        "file_bytes": run.file_bytes,
        "file_mb": run.file_bytes / 1e6,
        "messages": run.records,
        "robots": run.n,
        "chunks": run.damage.chunks_read,
        "inspect_s": total,
        "s_per_gb": total / (run.file_bytes / 1e9) if run.file_bytes else None,
        "read_s": read_s,
        "summary_s": summary_s,
        "checkers_s": checks_s,
        "render_s": render_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


# ----------------------------------------------------------------------------- the log tools on a large log

GOAL_RSS_MB = 1024.0  # issue 13: rac inspect and rac check on a log of 1 GB or more peak at or below 1 GB RSS
GOAL_S_PER_GB = 60.0  # ... and take at most 60 s per GB
BARE_READ = "import sys; from protocol.reading import scan_log; scan_log(sys.argv[1], lambda message, log: None)"


# Runs one command and prints its usage as JSON. A small process of its own stands between this one and
# the command: Linux carries a process's peak RSS across fork and exec, so a child forked from a large
# benchmark process would report the benchmark's peak as its own.
_MEASURE = """import json, os, subprocess, sys, time
started = time.perf_counter()
proc = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL)
_pid, status, usage = os.wait4(proc.pid, 0)
print(json.dumps({"wall_s": time.perf_counter() - started, "cpu_s": usage.ru_utime + usage.ru_stime,
                  "peak_rss_mb": usage.ru_maxrss / 1024, "exit": os.waitstatus_to_exitcode(status)}))
"""


def measure(args: list[str]) -> dict[str, Any]:
    """One command in a process of its own: wall and CPU seconds, peak RSS and exit status."""
    with tempfile.TemporaryFile() as err:
        done = subprocess.run(
            [sys.executable, "-I", "-c", _MEASURE, *args], stdout=subprocess.PIPE, stderr=err, check=True
        )
        err.seek(0)
        tail = err.read()[-400:].decode("utf-8", errors="replace").strip()
    try:
        row = decode(dict[str, Any], done.stdout)
    except WireError as exc:
        raise RuntimeFailure(f"measuring {' '.join(args)}: its usage could not be read ({exc})") from None
    if tail and row["exit"] not in (0, 1, 2):
        row["stderr_tail"] = tail
    return row


def tool_commands(log: Path, plots: Path) -> dict[str, list[str]]:
    """The commands measured: the bare pass of the reader (the reference), then each log tool (with -P: the
    installed code, not a ``world`` folder that happens to be in the current directory)."""
    python = [sys.executable, "-P"]
    return {
        "bare_read": [*python, "-c", BARE_READ, str(log)],
        "inspect": [*python, "-m", "world.cli", "inspect", str(log)],
        "check": [*python, "-m", "world.cli", "check", str(log)],
        "plot": [*python, "-m", "world.cli", "plot", str(log), "--out", str(plots)],
    }


def _with_rates(row: dict[str, Any], gb: float, bare: dict[str, Any] | None) -> dict[str, Any]:
    row = dict(row, s_per_gb=row["wall_s"] / gb, cpu_s_per_gb=row["cpu_s"] / gb)
    if bare is not None:
        row.update(wall_over_bare_read=row["wall_s"] / bare["wall_s"], cpu_over_bare_read=row["cpu_s"] / bare["cpu_s"])
    return row


def bench_log_tools(log: Path, *, tools: tuple[str, ...] = ("inspect", "check", "plot")) -> dict[str, Any]:
    """Each log tool on ``log`` in its own process, with the reader's bare pass as the reference measured in
    the same run (the machine is shared: ratios to it say more than seconds)."""
    from protocol.log_end import recorder_summary

    size = log.stat().st_size
    gb = size / 1e9
    recorder, _problem = recorder_summary(log)
    messages = recorder.messages if recorder is not None else None
    out: dict[str, Any] = {
        "log": str(log),
        "file_bytes": size,
        "file_gb": gb,
        "messages": messages,
        "cpus": os.cpu_count(),
        "load_before": list(os.getloadavg()),
    }
    with tempfile.TemporaryDirectory(prefix="rac-bench-plots-") as plots:
        commands = tool_commands(log, Path(plots))
        bare = _with_rates(measure(commands["bare_read"]), gb, None)
        out["bare_read"] = bare
        for name in tools:
            out[name] = _with_rates(measure(commands[name]), gb, bare)
    out["load_after"] = list(os.getloadavg())
    out["goal"] = {"peak_rss_mb": GOAL_RSS_MB, "s_per_gb": GOAL_S_PER_GB, "min_file_gb": 1.0}
    out["meets_goal"] = {
        name: bool(
            gb >= 1.0
            and out[name]["peak_rss_mb"] <= GOAL_RSS_MB
            and out[name]["s_per_gb"] <= GOAL_S_PER_GB
            and out[name]["exit"] in (0, 1, 2)
        )
        for name in tools
        if name in ("inspect", "check")
    }
    return out


def bench_large_log(
    scenario: Scenario,
    *,
    gb: float,
    log: Path,
    keep: bool,
    real_s: float | None = None,
    window_s: float = 10.0,
    tools: tuple[str, ...] = ("inspect", "check", "plot"),
    progress=None,
) -> dict[str, Any]:
    """``rac bench large-log``: a log of ``gb`` GB at ``log`` (generated unless it exists: see
    ``world.experiments.large_log``), then the log tools on it. The log is deleted after unless ``keep``
    or it was there before."""
    from world.experiments.large_log import write_large_log

    generated = None
    existed = log.exists()
    if not existed:
        started = time.process_time()
        generated = write_large_log(
            scenario, log, target_bytes=int(gb * 1e9), real_s=real_s, window_s=window_s, progress=progress
        )
        generated["generate_cpu_s"] = time.process_time() - started
        generated["generate_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    try:
        out = bench_log_tools(log, tools=tools)
    finally:
        if not existed and not keep:
            log.unlink(missing_ok=True)
    out["generated"] = generated
    out["kept"] = existed or keep
    out["reference_cholesky_ms"] = reference_cholesky_ms()
    return out
