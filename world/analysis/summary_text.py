"""``rac inspect``'s text: a :class:`world.analysis.summary.Summary` rendered to fit a terminal."""

from __future__ import annotations

import math
import statistics
import textwrap
from typing import Any

from world.analysis.summary import CONDENSE_ABOVE, LAYOUT, TOP_LINKS, Summary, channel_group
from world.sim.bound import describe_bound

WIDTH = 100  # longer lines are wrapped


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
    total = {
        "topics": len(summary.channels),
        "count": sum(c["count"] for c in summary.channels),
        "bytes": sum(c["bytes"] for c in summary.channels),
        "rate": sum(c["rate_hz"] or 0.0 for c in summary.channels),
    }
    lines.append(
        f"  {'total':<{width}}{total['topics']:>6}{total['count']:>10}{total['rate']:>10.1f}{_size(total['bytes']):>11}"
    )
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
    agree = {True: "; the records agree", False: "; the records DIFFER (recomputed below)", None: ""}[
        seq["records_agree"]
    ]
    lines = [f"sequence gaps ({seq['source']}{agree})"]
    if not seq["per_sender"]:
        lines.append("  none")
    for sender, entry in sorted(seq["per_sender"].items()):
        topics = ", ".join(f"{_short_topic(t)} {n}" for t, n in entry["topics"].items())
        lines.append(f"  {sender}: {entry['missing']} missing ({topics})")
    if seq["records_agree"] is False:
        lines.append(
            f"  recomputed from the records: {seq['recomputed']['total_gaps']} missing in "
            f"{len(seq['recomputed']['gaps'])} topics"
        )
    extras = []
    for key, label in (
        ("duplicates", "duplicates"),
        ("reordered", "reordered"),
        ("restarts", "restarts"),
        ("before_join", "sent before the recorder joined"),
    ):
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
    lines = [
        f"faults (configured: {faults['configured']})",
        f"  network: {faults['decisions']} decisions, {faults['lost']} lost ({reasons})",
    ]
    lossy = sorted((link for link in faults["links"] if link["lost"]), key=lambda link: -link["lost"])
    for link in lossy[:TOP_LINKS]:
        why = ", ".join(f"{k} {v}" for k, v in sorted(link["by_reason"].items()))
        lines.append(
            f"    {link['sender']:>3} -> {link['receiver']:<3} {link['lost']:>5} of {link['decisions']:<6} "
            f"({100 * link['lost'] / link['decisions']:.1f}%: {why})"
        )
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
            lines.append(
                f"  {phase:<9} {len(ts):>3} robots entered, from {min(ts):.2f} to {max(ts):.2f} s "
                f"(median {statistics.median(ts):.2f})"
            )
    lines.append("  (every robot's timeline: --all or --json)")
    return lines


def _kmeans_restarts(done: int | None, asked: int | None) -> str:
    if not done:
        return ""  # a log from before the restarts were recorded
    if asked and done < asked:
        return f" (best of {done} of {asked} restarts: truth.kmeans_budget_s cut them)"
    return f" (best of {done} restarts)"


def _render_metrics(m: dict[str, Any]) -> list[str]:
    if m.get("t") is None:
        return ["final metrics: no ground-truth sample in the log"]
    ratio = (
        f" = {m['cost_over_kmeans']:.4f} x the k-means reference {_num(m['kmeans_cost'])}"
        + _kmeans_restarts(m.get("kmeans_restarts"), m.get("kmeans_restarts_asked"))
        if m.get("cost_over_kmeans")
        else " (no k-means reference in the log)"
    )
    lines = [
        f"final metrics (last truth sample, t = {_num(m['t'], '.2f')} s; {m.get('alive')} robots alive"
        + (", converged" if m.get("converged") else "")
        + ")",
        f"  cost H {_num(m.get('cost'))}{ratio}; under K^T a {_num(m.get('cost_model'))}",
        f"  consensus spread {_num(m.get('consensus'))}, max |p - C_hat| {_num(m.get('max_centroid_error'))}, "
        f"max |a_hat - a| {_num(m.get('max_param_error'))} (bound (17): {_num(m.get('bound'))})",
        *_bound_line(m),
        f"  L2(phi_hat - phi) mean {_num(m.get('l2_mean'))} (optimal reconstruction {_num(m.get('l2_optimal'))}),"
        f" Linf max {_num(m.get('linf_max'))}, Lyapunov V {_num(m.get('lyapunov'))}",
    ]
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
    mark = {"true": "ok", "false": "FAIL", "unknown": "?", "not applicable": "n/a"}
    lines = ["checkers"]
    for v in c["verdicts"]:
        cx = f" [{v['counterexample_count']} counterexamples]" if v["counterexample_count"] else ""
        lines.append(f"  {mark.get(v['status'], v['status']):>4}  {v['name']}: {v['detail']}{cx}")
    return lines


def render(summary: Summary, *, everything: bool = False) -> str:
    """The summary as text that fits a terminal (``everything``: every topic, robot and link)."""
    r = summary.run
    lines = [
        f"run {r['run_id']}  {r['path']}  ({_size(r['file_bytes'])}, {r['messages']} messages)",
        f"written by {r['writer'] or 'an unnamed writer'}, log format {r['log_format']}",
    ]
    s = r["scenario"]
    if s is None:
        lines.append("scenario: not in the log")
    else:
        lines.append(
            f"scenario {s['name']!r}, seed {s['seed']}: {s['robots']} robots, m = {s['basis']}, "
            f"field {s['field']}, limit {s['duration_limit_s']:g} s, T = {s['tdma_period_s']:g} s, "
            f"speed-up {s['speedup']:g}"
        )
        lines.append(f"  faults configured: {s['faults']}")
    run_time = _num(r["run_time_s"], ".2f")
    run_time = "unknown (no truth sample)" if run_time == "-" else f"{run_time} s (last truth sample)"
    lines.append(
        f"duration: run time {run_time}, log spans "
        f"{r['log_span_s']:.2f} s; outcome: {r['outcome'] or 'no final status'}"
    )
    lines.append(f"damage: {summary.damage['description']}")
    if summary.damage["missing"]:
        lines.append("  missing: " + "; ".join(summary.damage["missing"]))
    lines.append("")
    modes: dict[str, list[int]] = {}
    for rb in summary.robots:
        modes.setdefault(rb["mode"] + ("" if rb["alive"] is not False else " (dead)"), []).append(rb["robot"])
    if everything or len(summary.robots) <= CONDENSE_ABOVE:
        robots = "  ".join(
            f"{rb['robot']} {rb['mode']}" + ("" if rb["alive"] is not False else " (dead)") for rb in summary.robots
        )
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
        lines.append(
            f"world warnings ({len(summary.warnings)}): "
            + " | ".join(shown)
            + (" | ..." if len(summary.warnings) > 3 else "")
        )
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
