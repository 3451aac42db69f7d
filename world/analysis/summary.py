"""``rac inspect``: what happened in a recorded run, as data, as text that fits a terminal, and as JSON.

``summarize(run)`` builds a :class:`Summary` from a :class:`world.analysis.runlog.RunLog`; ``render`` turns it into
text and ``Summary.as_json()`` into plain JSON types. Counts, bytes and rates come from the records'
headers (no payload is decoded for them); only the few messages a section needs are decoded: the last
truth sample and status, each robot's first and last state, the events and the fault batches.
"""

from __future__ import annotations

import math
import re
import statistics
import textwrap
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.wire import MODE_NAMES, to_builtins
from world.analysis.checkers import run_checks
from world.analysis.runlog import RunLog, sender_of
from world.sim.truth import describe_bound, largest_param_error

CONDENSE_ABOVE = 12  # robots: above this, timelines and robot lists are condensed unless asked for all
TOP_LINKS = 8  # links shown in the terminal's fault table
WIDTH = 100  # longer lines are wrapped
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
        scenario = {"name": s.run.name, "seed": s.run.seed, "robots": s.robots.count,
                    "basis": s.basis.per_side ** 2, "field": s.field.kind, "duration_limit_s": s.run.duration,
                    "dt": s.run.dt, "tdma_period_s": s.control.tdma_period, "speedup": s.network.speedup,
                    "faults": describe_configured_faults(run)}
    return {"run_id": run.run_id, "path": str(run.path), "file_bytes": run.file_bytes,
            "messages": sum(c.count for c in run.channels.values()), "scenario": scenario, "log_span_s": span,
            "run_time_s": None if run.last_truth is None else run.last_truth.t,
            "outcome": None if final is None else (final.reason or final.status),
            "status": None if final is None else final.status}


def describe_configured_faults(run: RunLog) -> str:
    """The scenario's fault section in one line ("none" when it injects nothing)."""
    s = run.scenario
    if s is None:
        return "unknown (no scenario)"
    f = s.faults
    network = []
    if f.loss != "none" and f.loss_rate > 0:
        network.append(f"{f.loss} loss {f.loss_rate:g}" + (f" (bursts of {f.burst_length:g})"
                                                            if f.loss == "gilbert" else ""))
    if f.delay != "none":
        network.append(f"{f.delay} delay {f.delay_mean:g} s" + (f" +- {f.delay_jitter:g}" if f.delay == "uniform"
                                                                 else ""))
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
    processes = [f"{p.kind} robot {p.robot} at {p.at:g} s" + (f" for {p.duration:g} s" if p.duration else "")
                 for p in f.processes]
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
        out.append({"robot": i, "mode": MODE_NAMES[mode] if mode is not None else "unknown",
                    "phase": state.phase if state else None, "alive": bool(alive[i]) if i < len(alive) else None,
                    "states": stats.count if stats else 0})
    return out


def _channels_section(run: RunLog, span_s: float) -> list[dict[str, Any]]:
    return [{"topic": topic, "schema": c.schema, "count": c.count, "bytes": c.bytes,
             "rate_hz": c.count / span_s if span_s > 0 else None} for topic, c in run.channels.items()]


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
    return {"source": source, **{k: base[k] for k in _SEQUENCE_KEYS}, "per_sender": _per_sender(base["gaps"]),
            "records_agree": agrees, "recomputed": {k: recomputed[k] for k in _SEQUENCE_KEYS},
            "rejected": run.rejected}


def _faults_section(run: RunLog) -> dict[str, Any]:
    table = run.faults
    processes = [{"kind": p.kind, "robot": p.robot, "t": p.t} for p in run.process_faults]
    configured = describe_configured_faults(run)
    if not len(table) and not processes:
        return {"injected": False, "configured": configured, "decisions": 0, "lost": 0, "by_reason": {},
                "links": [], "processes": []}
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
        links.append({"sender": s, "receiver": r, "decisions": int(on.sum()), "lost": int(lost.sum()),
                      "by_reason": reasons})
    return {"injected": True, "configured": configured, "decisions": len(table), "lost": int(table.lost.sum()),
            "by_reason": by_reason, "links": links, "processes": processes}


def _timelines_section(run: RunLog) -> list[dict[str, Any]]:
    return [{"robot": i, "changes": [[start, phase] for start, _end, phase in run.phase_intervals(i)]}
            for i in range(run.n)]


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
    if last is not None:
        cost = last.cost
        out.update(t=last.t, cost=cost, cost_model=last.cost_model,
                   cost_over_kmeans=cost / kmeans if cost is not None and kmeans else None,
                   lyapunov=last.lyapunov, consensus=last.consensus,
                   max_centroid_error=_finite_max(last.centroid_error),
                   max_param_error=_finite_max(last.param_error), bound=last.bound, min_eig_sum=last.min_eig_sum,
                   l2_mean=_finite_mean(last.errors.l2), linf_max=_finite_max(last.errors.linf),
                   l2_optimal=None if basis is None else basis.optimal_l2,
                   phi_eps_max=None if basis is None else basis.phi_eps_max, converged=last.converged,
                   missed_ticks=last.missed_ticks, alive=int(last.alive.sum()))
        s = run.scenario
        if s is not None and basis is not None:
            out["largest_param_error"] = largest_param_error(basis.a_optimal, a_min=s.estimator.a_min,
                                                             a_max=s.estimator.a_max)
    if final is not None and final.summary is not None:
        w = final.summary
        out["final_status"] = {"outcome": w.outcome, "t": w.t, "ticks": w.ticks, "missed_ticks": w.missed_ticks,
                               "worst_lateness_s": w.worst_lateness_s, "zeroed_commands": w.zeroed_commands,
                               "alive": w.alive}
    return out


def checkers_section(run: RunLog) -> dict[str, Any]:
    """The checkers' verdicts; a checker's failure is shown in their place, never hiding the summary."""
    try:
        verdicts = run_checks(run)
    except Exception as exc:  # noqa: BLE001 - a checker's bug must not hide the rest of the summary
        return {"available": True, "verdicts": [], "error": f"run_checks: {type(exc).__name__}: {exc}"}
    out = []
    for v in verdicts:
        out.append({"name": v.name, "property": v.property, "status": v.status, "detail": v.detail,
                    "counterexamples": list(v.counterexamples)[:MAX_COUNTEREXAMPLES],
                    "counterexample_count": len(v.counterexamples), "stats": dict(v.stats)})
    return {"available": True, "verdicts": out, "error": None}


def _damage_section(run: RunLog) -> dict[str, Any]:
    d = run.damage
    return {"ok": d.ok, "description": d.describe(), "truncated": d.truncated, "corrupt_chunks": list(d.corrupt_chunks),
            "corrupt_attachments": list(d.corrupt_attachments), "section_crcs": list(d.section_crcs),
            "error": d.error, "chunks_read": d.chunks_read, "unknown_channel_messages": d.unknown_channel_messages,
            "undecodable": dict(d.undecodable), "undecodable_examples": list(d.undecodable_examples),
            "missing": run.missing()}


def _warnings(run: RunLog) -> list[str]:
    return [line.message for line in run.world_log if line.level >= WARNING_LEVEL]


def summarize(run: RunLog, *, with_checks: bool = True) -> Summary:
    """The whole summary of a run's log."""
    run_section = _run_section(run)
    return Summary(run=run_section, robots=_robots_section(run),
                   channels=_channels_section(run, run_section["log_span_s"]), sequences=_sequences_section(run),
                   faults=_faults_section(run), timelines=_timelines_section(run), metrics=_metrics_section(run),
                   checkers=checkers_section(run) if with_checks else {"available": False, "verdicts": [],
                                                                          "error": "not run"},
                   damage=_damage_section(run), warnings=_warnings(run))


# ----------------------------------------------------------------------------- text


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


def _num(x: Any, fmt: str = ".4g") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _render_channels(summary: Summary, *, everything: bool) -> list[str]:
    rows: dict[str, dict[str, Any]] = {}
    for c in summary.channels:
        key = c["topic"] if everything else channel_group(c["topic"])
        row = rows.setdefault(key, {"topics": 0, "count": 0, "bytes": 0, "rate": 0.0})
        row["topics"] += 1
        row["count"] += c["count"]
        row["bytes"] += c["bytes"]
        row["rate"] += c["rate_hz"] or 0.0
    width = max([len(k) for k in rows] + [10])
    lines = [f"channels{'':<{width - 6}}topics  messages    rate/s      bytes"]
    for key in sorted(rows):
        r = rows[key]
        lines.append(f"  {key:<{width}}{r['topics']:>6}{r['count']:>10}{r['rate']:>10.1f}{_size(r['bytes']):>11}")
    total = {"topics": len(summary.channels), "count": sum(c["count"] for c in summary.channels),
             "bytes": sum(c["bytes"] for c in summary.channels),
             "rate": sum(c["rate_hz"] or 0.0 for c in summary.channels)}
    lines.append(f"  {'total':<{width}}{total['topics']:>6}{total['count']:>10}{total['rate']:>10.1f}"
                 f"{_size(total['bytes']):>11}")
    return lines


def _short_topic(topic: str) -> str:
    """/robot/3/state -> state, /faults/3 -> faults; others whole."""
    parts = topic.strip("/").split("/")
    if parts[0] == "robot" and len(parts) == 3:
        return parts[2]
    if parts[0] == "faults" and len(parts) == 2 and parts[1].isdigit():
        return "faults"
    return topic


def _render_sequences(seq: dict[str, Any]) -> list[str]:
    agree = {True: "; the records agree", False: "; the records DIFFER (recomputed below)",
             None: ""}[seq["records_agree"]]
    lines = [f"sequence gaps ({seq['source']}{agree})"]
    if not seq["per_sender"]:
        lines.append("  none")
    for sender, entry in sorted(seq["per_sender"].items()):
        topics = ", ".join(f"{_short_topic(t)} {n}" for t, n in entry["topics"].items())
        lines.append(f"  {sender}: {entry['missing']} missing ({topics})")
    if seq["records_agree"] is False:
        lines.append(f"  recomputed from the records: {seq['recomputed']['total_gaps']} missing in "
                     f"{len(seq['recomputed']['gaps'])} topics")
    extras = []
    for key, label in (("duplicates", "duplicates"), ("reordered", "reordered"), ("restarts", "restarts"),
                       ("before_join", "sent before the recorder joined")):
        if seq.get(key):
            extras.append(f"{label}: " + ", ".join(f"{t} {n}" for t, n in sorted(seq[key].items())))
    if seq["rejected"]:
        extras.append(f"rejected payloads: {seq['rejected']}")
    lines += [f"  {e}" for e in extras]
    return lines


def _render_faults(faults: dict[str, Any]) -> list[str]:
    if not faults["injected"]:
        return [f"faults: no fault injection (configured: {faults['configured']})"]
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(faults["by_reason"].items())) or "none lost"
    lines = [f"faults (configured: {faults['configured']})",
             f"  network: {faults['decisions']} decisions, {faults['lost']} lost ({reasons})"]
    lossy = sorted((link for link in faults["links"] if link["lost"]), key=lambda link: -link["lost"])
    for link in lossy[:TOP_LINKS]:
        why = ", ".join(f"{k} {v}" for k, v in sorted(link["by_reason"].items()))
        lines.append(f"    {link['sender']:>3} -> {link['receiver']:<3} {link['lost']:>5} of {link['decisions']:<6} "
                     f"({100 * link['lost'] / link['decisions']:.1f}%: {why})")
    if len(lossy) > TOP_LINKS:
        lines.append(f"    ... {len(lossy) - TOP_LINKS} more links with losses (--all or --json)")
    for p in faults["processes"]:
        lines.append(f"  process: {p['kind']} robot {p['robot']} at t = {_num(p['t'], '.2f')} s")
    return lines


def _render_timelines(summary: Summary, *, everything: bool) -> list[str]:
    lines = ["mode timelines (true time in s: phase entered)"]
    if everything or len(summary.timelines) <= CONDENSE_ABOVE:
        for tl in summary.timelines:
            steps = "  ".join(f"{t:6.2f} {phase}" for t, phase in tl["changes"]) or "no state messages"
            lines.append(f"  robot {tl['robot']:>2}  {steps}")
        return lines
    entered: dict[str, list[float]] = {}
    for tl in summary.timelines:
        for t, phase in tl["changes"][1:]:
            entered.setdefault(phase, []).append(t)
    for phase in ("partition", "stopped", "wait", "tour", "cover"):
        ts = entered.get(phase)
        if ts:
            lines.append(f"  {phase:<9} {len(ts):>3} robots entered, from {min(ts):.2f} to {max(ts):.2f} s "
                         f"(median {statistics.median(ts):.2f})")
    lines.append("  (every robot's timeline: --all or --json)")
    return lines


def _render_metrics(m: dict[str, Any]) -> list[str]:
    if m.get("t") is None:
        return ["final metrics: no ground-truth sample in the log"]
    ratio = f" = {m['cost_over_kmeans']:.4f} x the k-means reference {_num(m['kmeans_cost'])}" \
        if m.get("cost_over_kmeans") else " (no k-means reference in the log)"
    lines = [f"final metrics (last truth sample, t = {_num(m['t'], '.2f')} s; {m.get('alive')} robots alive"
             + (", converged" if m.get("converged") else "") + ")",
             f"  cost H {_num(m.get('cost'))}{ratio}; under K^T a {_num(m.get('cost_model'))}",
             f"  consensus spread {_num(m.get('consensus'))}, max |p - C_hat| {_num(m.get('max_centroid_error'))}, "
             f"max |a_hat - a| {_num(m.get('max_param_error'))} (bound (17): {_num(m.get('bound'))})",
             *_bound_line(m),
             f"  L2(phi_hat - phi) mean {_num(m.get('l2_mean'))} (optimal reconstruction {_num(m.get('l2_optimal'))}),"
             f" Linf max {_num(m.get('linf_max'))}, Lyapunov V {_num(m.get('lyapunov'))}"]
    fs = m.get("final_status")
    if fs:
        lines.append("  world: " + ", ".join(f"{k} {_num(v) if isinstance(v, float) else v}" for k, v in fs.items()))
    return lines


def _bound_line(m: dict[str, Any]) -> list[str]:
    bound, error, largest = m.get("bound"), m.get("max_param_error"), m.get("largest_param_error")
    if bound is None or error is None or largest is None or not math.isfinite(bound):
        return []
    return [f"  {describe_bound(bound, error, largest, m.get('min_eig_sum'))}"]


def _render_checkers(c: dict[str, Any]) -> list[str]:
    if not c["available"] and c["error"] is None:
        return ["checkers: not available"]
    if c["error"] is not None:
        return [f"checkers: failed ({c['error']})"]
    if not c["verdicts"]:
        return ["checkers: none ran"]
    mark = {"true": "ok", "false": "FAIL", "unknown": "?"}
    lines = ["checkers"]
    for v in c["verdicts"]:
        cx = f" [{v['counterexample_count']} counterexamples]" if v["counterexample_count"] else ""
        lines.append(f"  {mark.get(v['status'], v['status']):>4}  {v['name']}: {v['detail']}{cx}")
    return lines


def render(summary: Summary, *, everything: bool = False) -> str:
    """The summary as text that fits a terminal (``everything``: every topic, robot and link)."""
    r = summary.run
    lines = [f"run {r['run_id']}  {r['path']}  ({_size(r['file_bytes'])}, {r['messages']} messages)"]
    s = r["scenario"]
    if s is None:
        lines.append("scenario: not in the log")
    else:
        lines.append(f"scenario {s['name']!r}, seed {s['seed']}: {s['robots']} robots, m = {s['basis']}, "
                     f"field {s['field']}, limit {s['duration_limit_s']:g} s, T = {s['tdma_period_s']:g} s, "
                     f"speed-up {s['speedup']:g}")
        lines.append(f"  faults configured: {s['faults']}")
    lines.append(f"duration: run time {_num(r['run_time_s'], '.2f')} s (last truth sample), log spans "
                 f"{r['log_span_s']:.2f} s; outcome: {r['outcome'] or 'no final status'}")
    lines.append(f"damage: {summary.damage['description']}")
    if summary.damage["missing"]:
        lines.append("  missing: " + "; ".join(summary.damage["missing"]))
    lines.append("")
    modes: dict[str, list[int]] = {}
    for rb in summary.robots:
        modes.setdefault(rb["mode"] + ("" if rb["alive"] is not False else " (dead)"), []).append(rb["robot"])
    if everything or len(summary.robots) <= CONDENSE_ABOVE:
        robots = "  ".join(f"{rb['robot']} {rb['mode']}" + ("" if rb["alive"] is not False else " (dead)")
                           for rb in summary.robots)
    else:
        robots = ", ".join(f"{len(ids)} {mode}" for mode, ids in sorted(modes.items()))
    lines.append(f"robots ({len(summary.robots)}), final modes: {robots or 'none'}")
    lines += _render_timelines(summary, everything=everything)
    lines.append("")
    lines += _render_channels(summary, everything=everything)
    lines.append("")
    lines += _render_sequences(summary.sequences)
    lines += _render_faults(summary.faults)
    lines.append("")
    lines += _render_metrics(summary.metrics)
    if summary.warnings:
        shown = summary.warnings[:3]
        lines.append(f"world warnings ({len(summary.warnings)}): " + " | ".join(shown)
                     + (" | ..." if len(summary.warnings) > 3 else ""))
    lines += _render_checkers(summary.checkers)
    lines.append(f"foxglove: open the .mcap in Foxglove and import the layout {LAYOUT}")
    return "\n".join(_wrapped(lines)) + "\n"


def _wrapped(lines: list[str]) -> list[str]:
    out = []
    for line in lines:
        if len(line) <= WIDTH:
            out.append(line)
            continue
        indent = " " * (len(line) - len(line.lstrip()) + 4)
        out += textwrap.wrap(line, width=WIDTH, subsequent_indent=indent, break_on_hyphens=False)
    return out
