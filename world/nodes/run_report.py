"""A run's report, as the launcher ends it: what it reached, what each process did, and how it is said
(``rac run``'s summary, and its ``--json`` document)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from protocol.lifecycle import ExitStatus
from protocol.log_records import RecorderSummary
from protocol.records import WorldSummary
from world.nodes.processes import Usage
from world.nodes.steal import WORTH_SAYING


@dataclass
class RunReport:
    run_id: str
    outcome: str = "not started"
    exit_code: int = ExitStatus.FAILED
    log_path: Path | None = None
    log_problem: str | None = None  # why the log does not hold the whole run (None: it does)
    world: WorldSummary | None = None
    simulated_s: float | None = None  # how far the run got: the world's final status, else its last truth sample
    recorder: RecorderSummary | None = None
    wall_s: float = 0.0
    prepare_s: float = 0.0  # of wall_s: resolving the scenario (the LP, k-means and calibration, on first use)
    startup_s: float | None = None  # from the launch to the clock's start (prepare_s included)
    speedup: float | None = None  # the run's speed-up (the chosen one, for "auto")
    steal_share: float | None = None  # CPU time the hypervisor gave to other guests, monitor's start to run's end
    children: dict[str, int | None] = field(default_factory=dict)  # name -> exit status
    failed: dict[str, str] = field(default_factory=dict)  # a robot whose process failed -> its error line
    usage: dict[str, Usage] = field(default_factory=dict)  # name -> its last sample


def error_line(path: Path) -> str | None:
    """The last line of a process's log that says an error, if any (its tail only: a log may be large)."""
    try:
        with path.open("rb") as f:
            f.seek(max(0, f.seek(0, 2) - 64_000))
            lines = f.read().decode("utf-8", errors="replace").splitlines()
    except OSError:
        return None
    said = [line.strip() for line in lines if "error:" in line]
    return said[-1][:400] if said else None


def report_json(report: RunReport) -> dict:
    """The report as plain JSON types (``rac run --json``)."""
    from dataclasses import asdict

    from protocol.wire import to_builtins

    out = {k: v for k, v in asdict(report).items() if k not in ("world", "recorder", "log_path")}
    out |= {"log": None if report.log_path is None else str(report.log_path)}
    out |= {"world": to_builtins(report.world), "recorder": to_builtins(report.recorder)}
    return to_builtins(out)


def print_report(report: RunReport, out=None) -> None:
    import sys

    out = out or sys.stdout
    w = report.world
    t = f"{report.simulated_s:.2f}" if report.simulated_s is not None else "no"
    prepared = (
        f" (of which {report.prepare_s:.1f} s resolving: the LP and k-means on first use, an auto speed-up)"
        if report.prepare_s >= 1.0
        else ""
    )
    print(
        f"\nrun {report.run_id}: {report.outcome} after {t} simulated s, {report.wall_s:.1f} s wall{prepared}", file=out
    )
    if w is not None:
        for key, label in (
            ("cost_ratio", "cost / k-means optimum"),
            ("l2", "L2(phi_hat - phi)"),
            ("max_centroid_error", "max |p_i - C_hat_i|"),
            ("consensus", "consensus spread"),
            ("missed_ticks", "world ticks missed"),
            ("alive", "robots alive at the end"),
        ):
            value = getattr(w, key)
            if value is not None:
                print(f"  {label:<24} {value:.4f}" if isinstance(value, float) else f"  {label:<24} {value}", file=out)
    for name, said in report.failed.items():
        print(f"  {name + ' FAILED':<24} {said}", file=out)
    robots = [u for name, u in report.usage.items() if name.startswith("robot")]
    if robots and report.wall_s > 0:
        cpu = sum(u.cpu_s for u in robots) / len(robots)
        peak = max(u.peak_rss_mb for u in robots)
        print(f"  {'per robot process':<24} {cpu:.1f} CPU s on average, peak RSS {peak:.0f} MB", file=out)
    if report.steal_share is not None and report.steal_share >= WORTH_SAYING:
        print(
            f"  {'host CPU steal':<24} {report.steal_share:.0%} of the CPU time wanted here went to other guests "
            "of the hypervisor",
            file=out,
        )
    r = report.recorder
    if r is not None:
        print(
            f"  {'recorded':<24} {r.messages} messages, {r.sequences.total_gaps} sequence gaps, {r.rejected} rejected",
            file=out,
        )
    if report.log_problem is not None:
        print(f"  {'log':<24} INCOMPLETE: {report.log_problem}", file=out)
    if report.log_path is not None:
        print(f"  log: {report.log_path}", file=out)
