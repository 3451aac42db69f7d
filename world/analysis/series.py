"""The numbers behind ``rac plot``'s figures, as pure functions of a recorded run: flood latency, clock
offsets, losses per link and per sender, and fault periods."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.records import LOST_REASONS
from world.analysis.checkers import flood_latencies as latencies_from_events
from world.analysis.runlog import RunLog, sender_of

RANDOM_LOSS = ("loss", "burst-loss")  # what the configured loss rate predicts; partitions and collisions aside


def finite_max(a: np.ndarray, axis: int) -> np.ndarray:
    """nanmax along ``axis`` that gives NaN (not a warning) where a slice has no finite value."""
    finite = np.isfinite(a)
    out = np.where(finite, a, -np.inf).max(axis=axis)
    return np.where(finite.any(axis=axis), out, np.nan)


@dataclass(frozen=True)
class FloodLatency:
    """Algorithm 2's flood latency: from the last robot entering explore (true time ``last_explore``) to
    each robot planning its tour, i.e. learning that every entry of its mode tuple is explore."""

    last_explore: float | None  # s, true time
    latencies: dict[int, float]  # robot -> s
    n_T: float  # the n T that Algorithm 2 waits (s)
    source: str  # where the times come from


def flood_latency(run: RunLog) -> FloodLatency:
    """Per robot: true time of its tour event minus the true time the last robot entered explore (the
    checker's definition, ``world.analysis.checkers.flood_latencies``). Event times are tick * dt of the
    observation the robot acted on."""
    s = run.scenario
    n_T = s.robots.count * s.control.tdma_period if s is not None else float("nan")
    last, latencies, _ = latencies_from_events(run)
    return FloodLatency(last, latencies, n_T, "tour events (tick * dt)")


def clock_offsets(run: RunLog, robot: int) -> tuple[np.ndarray, np.ndarray]:
    """(t (S,), offset (S,)) of a robot's state messages: t is the run time of the recorder's receive
    time, offset = (publish_time - start) / 1e9 - t, the robot's clock reading minus the recorder's, in
    run seconds. Delivery latency (and the robot's own step time) makes it more negative."""
    on = run.state_table.of(robot)
    start = run.start_unix_ns
    if not on.any() or start is None:
        return np.zeros(0), np.zeros(0)
    log_time, publish = run.state_table.log_time[on], run.state_table.publish_time[on]
    t = run.run_time(log_time)
    return t, (publish - start) / 1e9 - t


@dataclass(frozen=True)
class LinkLoss:
    """One link's losses: configured mean loss against measured (from the receiver's fault records)."""

    sender: int
    receiver: int
    decisions: int  # messages the receiver's fault layer judged (in scope, before the faults stop)
    configured: float  # the scenario's mean loss rate for this link
    measured: float  # fraction lost to the loss model (loss, burst-loss)
    other_lost: dict[str, int] = field(default_factory=dict)  # partition, collision: counts


def link_losses(run: RunLog) -> list[LinkLoss]:
    """Configured against measured loss per link, from the ``/faults/<receiver>`` records.

    Only decisions the loss model applies to are counted: kinds within ``faults.scope`` and true times
    before ``faults.active_until``."""
    table = run.fault_table
    s = run.scenario
    if not len(table):
        return []
    f = s.faults if s is not None else None
    configured = f.loss_rate if f is not None and f.loss != "none" else 0.0
    kinds = ("flood",) if f is not None and f.scope == "flood" else ("flood", "state")
    until = f.active_until if f is not None else np.inf
    judged = np.isin(table.kind, kinds) & (table.t < until)
    out = []
    for sender, receiver in sorted({(int(a), int(b)) for a, b in zip(table.sender[judged], table.receiver[judged])}):
        on = judged & (table.sender == sender) & (table.receiver == receiver)
        count = int(on.sum())
        random = int((on & table.lost & np.isin(table.reason, RANDOM_LOSS)).sum())
        other = {
            str(r): int((on & table.lost & (table.reason == r)).sum()) for r in LOST_REASONS if r not in RANDOM_LOSS
        }
        out.append(
            LinkLoss(
                sender,
                receiver,
                count,
                configured,
                random / count if count else float("nan"),
                {k: v for k, v in other.items() if v},
            )
        )
    return out


def sender_losses(run: RunLog) -> dict[str, tuple[int, int]]:
    """Per sender: (messages missing at the recorder by sequence gaps, messages received), from the
    recorder summary, else recomputed from the records."""
    summary = run.recorder_summary
    gaps = (summary.sequences if summary is not None else run.sequences).gaps
    out: dict[str, list[int]] = {}
    for topic, stats in run.channels.items():
        if topic.startswith("/_recorder"):
            continue
        entry = out.setdefault(sender_of(topic), [0, 0])
        entry[0] += int(gaps.get(topic, 0))
        entry[1] += stats.count
    return {k: (v[0], v[1]) for k, v in out.items()}


def fault_periods(run: RunLog) -> dict[int, list[tuple[float, float, str]]]:
    """Per robot, (start, end, what) in true time: process pauses and crashes (from ``/faults/processes``),
    partitions (from the scenario) and death (the truth's ``alive`` turning false)."""
    known = run.truth_series.t[np.isfinite(run.truth_series.t)]
    end = float(known.max()) if known.size else 0.0
    out: dict[int, list[tuple[float, float, str]]] = {i: [] for i in range(run.n)}
    opened: dict[tuple[int, str], float] = {}
    for p in run.process_faults:
        if p.kind in ("pause", "crash"):
            opened[(p.robot, p.kind)] = p.t
        elif p.kind in ("resume", "restart"):
            begun = opened.pop((p.robot, "pause" if p.kind == "resume" else "crash"), None)
            if begun is not None and p.robot in out:
                out[p.robot].append((begun, p.t, "paused" if p.kind == "resume" else "crashed"))
    for (robot, kind), begun in opened.items():
        if robot in out:
            out[robot].append((begun, max(end, begun), "paused" if kind == "pause" else "crashed"))
    s = run.scenario
    if s is not None:
        for part in s.faults.partitions:
            # members are filled in by the world from the start graph; without them, shade everyone
            members = part.members or ((part.robot,) if part.kind == "isolate" else tuple(range(run.n)))
            for i in members:
                if i in out:
                    out[i].append((part.start, min(part.end, s.faults.active_until), "partition"))
    tr = run.truth_series
    for i in range(min(run.n, tr.alive.shape[1])):
        out[i] += [(start, stop, "dead") for start, stop in _runs(~tr.alive[:, i], tr.t, end)]
    return out


def _runs(mask: np.ndarray, t: np.ndarray, end: float) -> list[tuple[float, float]]:
    """(start, stop) of each run of True in ``mask`` (T,) sampled at times ``t`` (T,); the last runs to ``end``."""
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(float(t[a]), float(t[b]) if b < len(t) else end) for a, b in zip(starts, stops)]
