"""``rac inspect``: what happened in a recorded run, as data, as text that fits a terminal, and as JSON.

``summarize(run)`` builds a :class:`Summary` from a :class:`world.analysis.runlog.RunLog`;
``world.analysis.summary_text.render`` turns it into text and ``Summary.as_json()`` into plain JSON types.
Counts, bytes and rates come from the records' headers (no payload is decoded for them); only the few
messages a section needs are decoded: the last truth sample and status, each robot's first and last
state, the events and the fault batches.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.wire import MODE_NAMES, to_builtins
from world.analysis.checkers import run_checks
from world.analysis.runlog import RunLog, sender_of
from world.sim.bound import largest_param_error

CONDENSE_ABOVE = 12  # robots: above this, timelines and robot lists are condensed unless asked for all
TOP_LINKS = 8  # links shown in the terminal's fault table
MAX_COUNTEREXAMPLES = 10  # per verdict in the summary (their count is kept)
WARNING_LEVEL = 3  # foxglove.Log: 3 warning, 4 error, 5 fatal
LAYOUT = Path(__file__).resolve().parents[1] / "foxglove" / "layout.json"  # the Foxglove layout shipped with us


@dataclass
class Summary:
    """Everything ``rac inspect`` shows; each section is plain data (see ``as_json``)."""

    run: dict[str, Any]
    robots: list[dict[str, Any]]
    channels: list[dict[str, Any]]
    sequences: dict[str, Any]
    faults: dict[str, Any]
    timelines: list[dict[str, Any]]
    metrics: dict[str, Any]
    checkers: dict[str, Any]
    damage: dict[str, Any]
    warnings: list[str] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        """The summary with only JSON types (non-finite numbers become null)."""
        return to_builtins(asdict(self))


def channel_group(topic: str) -> str:
    """A topic with its robot id replaced by ``*`` (/robot/3/state -> /robot/*/state)."""
    return re.sub(r"/\d+(?=/|$)", "/*", topic)


# ----------------------------------------------------------------------------- sections


def _run_section(run: RunLog) -> dict[str, Any]:
    s = run.scenario
    firsts = [c.first_ns for c in run.channels.values()]
    lasts = [c.last_ns for c in run.channels.values()]
    span = float((max(lasts) - min(firsts)) / 1e9) if firsts else 0.0
    final = run.final_status
    scenario = None
    if s is not None:
        scenario = {
            "name": s.run.name,
            "seed": s.run.seed,
            "robots": s.robots.count,
            "basis": s.basis.per_side**2,
            "field": s.field.kind,
            "duration_limit_s": s.run.duration,
            "dt": s.run.dt,
            "tdma_period_s": s.control.tdma_period,
            "speedup": s.network.speedup,
            "faults": describe_configured_faults(run),
        }
    return {
        "run_id": run.run_id,
        "path": str(run.path),
        "writer": run.writer,
        "log_format": run.log_format,
        "file_bytes": run.file_bytes,
        "messages": sum(c.count for c in run.channels.values()),
        "scenario": scenario,
        "log_span_s": span,
        "run_time_s": None if run.last_truth is None else run.last_truth.t,
        "outcome": None if final is None else (final.reason or final.status),
        "status": None if final is None else final.status,
    }


def describe_configured_faults(run: RunLog) -> str:
    """The scenario's fault section in one line ("none" when it injects nothing)."""
    s = run.scenario
    if s is None:
        return "unknown (no scenario)"
    f = s.faults
    network = []
    if f.loss != "none" and f.loss_rate > 0:
        network.append(
            f"{f.loss} loss {f.loss_rate:g}" + (f" (bursts of {f.burst_length:g})" if f.loss == "gilbert" else "")
        )
    if f.delay != "none":
        network.append(
            f"{f.delay} delay {f.delay_mean:g} s" + (f" +- {f.delay_jitter:g}" if f.delay == "uniform" else "")
        )
    if f.duplicate_rate > 0:
        network.append(f"duplicates {f.duplicate_rate:g}")
    if f.airtime > 0:
        network.append(f"TDMA airtime {f.airtime:g} s")
    for p in f.partitions:
        who = f" robot {p.robot}" if p.kind == "isolate" else ""
        network.append(f"partition {p.kind}{who} {p.start:g}-{p.end:g} s")
    parts = []
    if network:
        until = f", until t = {f.active_until:g} s" if f.active_until < 1e8 else ""
        parts.append(f"network ({f.scope} traffic{until}): " + ", ".join(network))
    processes = [
        f"{p.kind} robot {p.robot} at {p.at:g} s" + (f" for {p.duration:g} s" if p.duration else "")
        for p in f.processes
    ]
    if processes:
        parts.append("processes: " + ", ".join(processes))
    return "; ".join(parts) or "none"


def _robots_section(run: RunLog) -> list[dict[str, Any]]:
    last = run.last_truth
    modes = last.modes.tolist() if last is not None else []
    alive = last.alive.tolist() if last is not None else []
    out = []
    for i, state in enumerate(run.final_states):
        mode = modes[i] if i < len(modes) and 0 <= modes[i] < len(MODE_NAMES) else None
        if mode is None and state is not None:  # a dead robot: the world no longer knows; its last state does
            mode = state.mode
        stats = run.channels.get(f"/robot/{i}/state")
        out.append(
            {
                "robot": i,
                "mode": MODE_NAMES[mode] if mode is not None else "unknown",
                "phase": state.phase if state else None,
                "alive": bool(alive[i]) if i < len(alive) else None,
                "states": stats.count if stats else 0,
            }
        )
    return out


def _channels_section(run: RunLog, span_s: float) -> list[dict[str, Any]]:
    return [
        {
            "topic": topic,
            "schema": c.schema,
            "count": c.count,
            "bytes": c.bytes,
            "rate_hz": c.count / span_s if span_s > 0 else None,
        }
        for topic, c in run.channels.items()
    ]


_SEQUENCE_KEYS = ("gaps", "total_gaps", "before_join", "duplicates", "reordered", "restarts")


def _per_sender(gaps: dict[str, int]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for topic, count in sorted(gaps.items()):
        entry = out.setdefault(sender_of(topic), {"missing": 0, "topics": {}})
        entry["missing"] += count
        entry["topics"][topic] = count
    return out


def _sequences_section(run: RunLog) -> dict[str, Any]:
    recomputed = to_builtins(run.sequences)
    recorded = run.recorder_summary
    if recorded is not None:
        base = to_builtins(recorded.sequences)
        source = "recorder summary"
        agrees = all(base[k] == recomputed[k] for k in ("gaps", "duplicates", "reordered"))
    else:
        base = recomputed
        source = "recomputed from the records (no recorder summary)"
        agrees = None
    return {
        "source": source,
        **{k: base[k] for k in _SEQUENCE_KEYS},
        "per_sender": _per_sender(base["gaps"]),
        "records_agree": agrees,
        "recomputed": {k: recomputed[k] for k in _SEQUENCE_KEYS},
        "rejected": run.rejected,
    }


def _faults_section(run: RunLog) -> dict[str, Any]:
    table = run.fault_table
    processes = [{"kind": p.kind, "robot": p.robot, "t": p.t} for p in run.process_faults]
    configured = describe_configured_faults(run)
    if not len(table) and not processes:
        return {
            "injected": False,
            "configured": configured,
            "decisions": 0,
            "lost": 0,
            "by_reason": {},
            "links": [],
            "processes": [],
        }
    by_reason: dict[str, int] = {}
    for reason in table.reason[table.lost]:
        by_reason[str(reason)] = by_reason.get(str(reason), 0) + 1
    links = []
    for s, r in sorted({(int(s), int(r)) for s, r in zip(table.sender, table.receiver)}):
        on = (table.sender == s) & (table.receiver == r)
        lost = on & table.lost
        reasons: dict[str, int] = {}
        for reason in table.reason[lost]:
            reasons[str(reason)] = reasons.get(str(reason), 0) + 1
        links.append(
            {"sender": s, "receiver": r, "decisions": int(on.sum()), "lost": int(lost.sum()), "by_reason": reasons}
        )
    return {
        "injected": True,
        "configured": configured,
        "decisions": len(table),
        "lost": int(table.lost.sum()),
        "by_reason": by_reason,
        "links": links,
        "processes": processes,
    }


def _timelines_section(run: RunLog) -> list[dict[str, Any]]:
    return [
        {"robot": i, "changes": [[start, phase] for start, _end, phase in run.phase_intervals(i)]} for i in range(run.n)
    ]


def _finite_max(values: np.ndarray) -> float | None:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def _finite_mean(values: np.ndarray) -> float | None:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


def _metrics_section(run: RunLog) -> dict[str, Any]:
    last = run.last_truth
    final = run.final_status
    kmeans = run.kmeans_cost
    basis = run.basis
    out: dict[str, Any] = {"t": None, "kmeans_cost": kmeans}
    out["kmeans_restarts"] = basis.kmeans_restarts if basis is not None else None  # None: not recorded
    out["kmeans_restarts_asked"] = basis.kmeans_restarts_asked if basis is not None else None
    if last is not None:
        cost = last.cost
        out.update(
            t=last.t,
            cost=cost,
            cost_model=last.cost_model,
            cost_over_kmeans=cost / kmeans if cost is not None and kmeans else None,
            lyapunov=last.lyapunov,
            consensus=last.consensus,
            max_centroid_error=_finite_max(last.centroid_error),
            max_param_error=_finite_max(last.param_error),
            bound=last.bound,
            min_eig_sum=last.min_eig_sum,
            l2_mean=_finite_mean(last.errors.l2),
            linf_max=_finite_max(last.errors.linf),
            l2_optimal=None if basis is None else basis.optimal_l2,
            phi_eps_max=None if basis is None else basis.phi_eps_max,
            converged=last.converged,
            missed_ticks=last.missed_ticks,
            alive=int(last.alive.sum()),
        )
        s = run.scenario
        if s is not None and basis is not None:
            out["largest_param_error"] = largest_param_error(
                basis.a_optimal, a_min=s.estimator.a_min, a_max=s.estimator.a_max
            )
    if final is not None and final.summary is not None:
        w = final.summary
        out["final_status"] = {
            "outcome": w.outcome,
            "t": w.t,
            "ticks": w.ticks,
            "missed_ticks": w.missed_ticks,
            "worst_lateness_s": w.worst_lateness_s,
            "zeroed_commands": w.zeroed_commands,
            "alive": w.alive,
        }
    return out


def checkers_section(run: RunLog) -> dict[str, Any]:
    """The checkers' verdicts; a checker's failure is shown in their place, never hiding the summary."""
    try:
        verdicts = run_checks(run)
    except Exception as exc:  # noqa: BLE001 - a checker's bug must not hide the rest of the summary
        return {"available": True, "verdicts": [], "error": f"run_checks: {type(exc).__name__}: {exc}"}
    out = []
    for v in verdicts:
        out.append(
            {
                "name": v.name,
                "kind": v.kind,
                "property": v.property,
                "status": v.status,
                "detail": v.detail,
                "counterexamples": list(v.counterexamples)[:MAX_COUNTEREXAMPLES],
                "counterexample_count": len(v.counterexamples),
                "stats": dict(v.stats),
            }
        )
    return {"available": True, "verdicts": out, "error": None}


def _damage_section(run: RunLog) -> dict[str, Any]:
    d = run.damage
    return {
        "ok": d.ok,
        "description": d.describe(),
        "truncated": d.truncated,
        "corrupt_chunks": list(d.corrupt_chunks),
        "corrupt_attachments": list(d.corrupt_attachments),
        "section_crcs": list(d.section_crcs),
        "error": d.error,
        "chunks_read": d.chunks_read,
        "unknown_channel_messages": d.unknown_channel_messages,
        "undecodable": dict(d.undecodable),
        "undecodable_examples": list(d.undecodable_examples),
        "missing": run.missing(),
    }


def _warnings(run: RunLog) -> list[str]:
    return [line.message for line in run.world_log if line.level >= WARNING_LEVEL]


def summarize(run: RunLog, *, with_checks: bool = True) -> Summary:
    """The whole summary of a run's log."""
    run_section = _run_section(run)
    return Summary(
        run=run_section,
        robots=_robots_section(run),
        channels=_channels_section(run, run_section["log_span_s"]),
        sequences=_sequences_section(run),
        faults=_faults_section(run),
        timelines=_timelines_section(run),
        metrics=_metrics_section(run),
        checkers=checkers_section(run) if with_checks else {"available": False, "verdicts": [], "error": "not run"},
        damage=_damage_section(run),
        warnings=_warnings(run),
    )
