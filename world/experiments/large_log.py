"""A large, valid run log for the log tools' benchmark, written as it is generated (memory stays small).

The log starts as a real lockstep run of a scenario (``real_s`` simulated seconds, written with the
recorder's writer exactly as ``rac lockstep --log`` writes it). When that is shorter than the size asked
for, the run's steady state is continued: the last ``window_s`` seconds of its periodic traffic (robot
states, commands and floods, observations, truth samples, fault batches) are written again and again,
each copy shifted by the window in true time, ticks, robot clocks and sequence numbers, so the result
reads as one long run with no sequence gaps. The copies' truth samples all hold the last real sample's
metrics (a steady state's; the real window still creeps towards convergence, and its metrics jumping
back at every copy would read as rises of the cost). Every record is a typed record of
``protocol.records`` that the strict decoder accepts, and the checkers judge it as they judge any run.
One-off records (events, process faults, the start and the world's status) are not repeated; the
world's final status closes the log at the new end.

The window must lie in the fault-free tail, and be a whole number of ticks, TDMA periods and truth
sampling intervals; clock jumps must come before it (a drifting clock shifts by its own rate). The
scenario the log carries is the real run's (its ``run.duration`` is ``real_s``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from agents.plugins import topics_of
from protocol.clock import clock_models
from protocol.config import replace_in, scenario_to_json, scenario_to_toml
from protocol.errors import ConfigError
from protocol.faults import network_fault_end
from protocol.recording import LOCKSTEP_EPOCH_NS, RunLogWriter
from protocol.records import (
    CommandMsg,
    FaultBatch,
    FloodMsg,
    Observation,
    RobotStateMsg,
    StatusMsg,
    TruthMsg,
)
from protocol.scenario import Scenario
from protocol.wire import Limits
from world.sim.lockstep import run_lockstep
from world.sim.resolve import resolve_scenario
from world.sim.truth import compute_truth, run_context

REPEATED = (RobotStateMsg, CommandMsg, FloodMsg, Observation, TruthMsg, FaultBatch)


@dataclass
class Window:
    """The periodic records of the last ``seconds`` of the real run, and how far each topic's numbers move
    per copy."""

    start_ns: int  # records with log_time > start_ns and <= end_ns
    end_ns: int
    seconds: float
    ticks: int
    rates: list[float]  # each robot's clock rate (a stamp moves by rate * seconds per copy)
    records: list[tuple[str, Any, int, int, int]] = field(default_factory=list)  # topic, record, times, sequence
    first_seq: dict[str, int] = field(default_factory=dict)  # per topic: the record's own seq field
    last_seq: dict[str, int] = field(default_factory=dict)
    first_sequence: dict[str, int] = field(default_factory=dict)  # per topic: the log's sequence number
    last_sequence: dict[str, int] = field(default_factory=dict)
    last_truth: TruthMsg | None = None

    def keep(self, topic: str, record: Any, log_time: int, publish_time: int, sequence: int) -> None:
        self.records.append((topic, record, log_time, publish_time, sequence))
        if isinstance(record, TruthMsg):
            self.last_truth = record
        seq = getattr(record, "seq", None)
        if isinstance(seq, int):
            self.first_seq.setdefault(topic, seq)
            self.last_seq[topic] = seq
        self.first_sequence.setdefault(topic, sequence)
        self.last_sequence[topic] = sequence

    def seq_step(self, topic: str) -> int:
        return self.last_seq.get(topic, -1) - self.first_seq.get(topic, 0) + 1

    def sequence_step(self, topic: str) -> int:
        return self.last_sequence[topic] - self.first_sequence[topic] + 1


class _Tee:
    """The real run's sink: everything to the writer, the window's periodic records kept as well, the
    world's final status held back for the end of the log."""

    def __init__(self, writer: RunLogWriter, window: Window) -> None:
        self.writer = writer
        self.window = window
        self.final: tuple[str, StatusMsg, int, int, int] | None = None

    def add(self, topic: str, record: Any, *, log_time: int, publish_time: int, sequence: int) -> None:
        if isinstance(record, StatusMsg) and record.status in ("done", "failed"):
            self.final = (topic, record, log_time, publish_time, sequence)
            return
        self.writer.add(topic, record, log_time=log_time, publish_time=publish_time, sequence=sequence)
        if isinstance(record, REPEATED) and self.window.start_ns < log_time <= self.window.end_ns:
            self.window.keep(topic, record, log_time, publish_time, sequence)


def _shift_seq_of(window: Window, kind: str, sender: int, k: int) -> int:
    return k * window.seq_step(f"/robot/{sender}/{kind}")


def shifted(window: Window, topic: str, record: Any, k: int) -> Any:
    """``record`` of the window, ``k`` copies later."""
    dt_s, dticks = k * window.seconds, k * window.ticks
    replace = msgspec.structs.replace
    if isinstance(record, TruthMsg):  # the steady state's metrics: the last sample's, at this sample's time
        last = window.last_truth or record
        return replace(last, t=record.t + dt_s, tick=record.tick + dticks)
    if isinstance(record, FaultBatch):
        return replace(
            record,
            decisions=tuple(
                replace(d, t=d.t + dt_s, seq=d.seq + _shift_seq_of(window, d.kind, d.sender, k))
                for d in record.decisions
            ),
        )
    seq = record.seq + k * window.seq_step(topic)
    if isinstance(record, Observation):
        return replace(record, seq=seq, stamp=record.stamp + dt_s, tick=record.tick + dticks)
    stamp = record.stamp + k * window.seconds * window.rates[record.robot]
    if isinstance(record, FloodMsg):
        return replace(record, seq=seq, stamp=stamp)
    return replace(record, seq=seq, stamp=stamp, tick=record.tick + dticks)


def _whole(value: float, unit: float) -> bool:
    return abs(value / unit - round(value / unit)) < 1e-6


def check_continuable(s: Scenario, real_s: float, window_s: float) -> None:
    """Raise ConfigError unless the last ``window_s`` of a ``real_s`` run can be repeated faithfully."""
    for unit, what in (
        (s.run.dt, "run.dt"),
        (s.control.tdma_period, "control.tdma_period"),
        (s.truth.metrics_interval, "truth.metrics_interval"),
    ):
        if not _whole(window_s, unit):
            raise ConfigError("the window", f"a whole number of {what} ({unit:g} s)", window_s)
    if not 0 < window_s <= real_s / 2:
        raise ConfigError("the window", f"positive and at most half the real run ({real_s:g} s)", window_s)
    start = real_s - window_s
    faults_end = max([network_fault_end(s.faults)] + [p.at + p.duration for p in s.faults.processes])
    if faults_end > start:
        raise ConfigError("the window", f"after the last fault (t = {faults_end:g} s)", f"from t = {start:g} s")
    if any(st.at > start for st in s.clocks.steps):
        raise ConfigError("the window", "after every clock jump", f"from t = {start:g} s")


def _write_copy(writer: RunLogWriter, window: Window, k: int) -> None:
    """The window once more, ``k`` copies later. A robot's publish time is its clock, as its stamp is."""
    shift = int(round(k * window.seconds * 1e9))
    for topic, record, log_time, publish_time, sequence in window.records:
        new = shifted(window, topic, record, k)
        own_clock = isinstance(record, (RobotStateMsg, CommandMsg, FloodMsg))
        moved = int(round((new.stamp - record.stamp) * 1e9)) if own_clock else shift
        writer.add(
            topic,
            new,
            log_time=log_time + shift,
            publish_time=publish_time + moved,
            sequence=sequence + k * window.sequence_step(topic),
        )


def _ns(seconds: float) -> int:
    return LOCKSTEP_EPOCH_NS + int(round(seconds * 1e9))


def _close(writer: RunLogWriter, final: tuple | None, window: Window, copies: int, end_s: float, path: Path) -> None:
    """The world's final status at the new end, the stop record, the summary and the footer."""
    if final is not None:
        topic, status, log_time, publish_time, sequence = final
        dt_s = copies * window.seconds
        summary = status.summary
        if summary is not None:
            summary = msgspec.structs.replace(summary, t=summary.t + dt_s, ticks=summary.ticks + copies * window.ticks)
        status = msgspec.structs.replace(status, t=status.t + dt_s, summary=summary)
        shift = int(round(dt_s * 1e9))
        writer.add(topic, status, log_time=log_time + shift, publish_time=publish_time + shift, sequence=sequence)
    writer.metadata("stop", {"received_unix_ns": str(_ns(end_s))})
    writer.finish(path=str(path))


def write_large_log(
    scenario: Scenario,
    path: Path,
    *,
    target_bytes: int,
    real_s: float | None = None,
    window_s: float = 10.0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Write a log of at least ``target_bytes`` at ``path`` (see the module's docstring); its figures."""
    real_s = real_s or scenario.run.duration
    s = replace_in(scenario, **{"run.duration": real_s, "run.stop_on_convergence": False})
    started = time.perf_counter()
    truth = compute_truth(s)
    resolved = resolve_scenario(s, truth)
    rates = [c.rate for c in clock_models(resolved.clocks, resolved.robots.count, resolved.run.seed)]
    window = Window(
        start_ns=_ns(real_s - window_s),
        end_ns=_ns(real_s),
        seconds=window_s,
        ticks=round(window_s / s.run.dt),
        rates=rates,
    )
    check_continuable(resolved, real_s, window_s)  # before the run, which may take minutes
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as stream:
        writer = RunLogWriter(stream, limits=Limits.of(resolved), topics=topics_of(resolved))
        writer.metadata(
            "run",
            {
                "run_id": path.stem,
                "recorder_start_unix_ns": str(LOCKSTEP_EPOCH_NS),
                "runtime": "lockstep, continued (world.experiments.large_log)",
            },
        )
        writer.context(
            scenario_to_toml(resolved, with_docs=False),
            scenario_to_json(resolved),
            run_context(truth),
            unix_ns=LOCKSTEP_EPOCH_NS,
        )
        tee = _Tee(writer, window)
        result = run_lockstep(s, truth, sink=tee)
        real_wall = time.perf_counter() - started
        real_bytes = stream.tell()
        copies = 0
        while stream.tell() < target_bytes:
            copies += 1
            _write_copy(writer, window, copies)
            if progress is not None and copies % 20 == 0:
                progress(f"{stream.tell() / 1e9:.2f} GB, t = {real_s + copies * window_s:.0f} s")
        end_s = result.end_time + copies * window_s
        _close(writer, tee.final, window, copies, end_s, path)
    last = result.samples[-1] if result.samples else None
    return {
        "path": str(path),
        "file_bytes": path.stat().st_size,
        "messages": sum(writer.counts.values()),
        "robots": resolved.robots.count,
        "real_s": real_s,
        "real_bytes": real_bytes,
        "real_wall_s": real_wall,
        "real_final_consensus": None if last is None else last.consensus,
        "real_final_max_centroid_error": None if last is None else float(np.nanmax(last.centroid_error)),
        "window_s": window_s,
        "copies": copies,
        "simulated_s": end_s,
        "generate_wall_s": time.perf_counter() - started,
    }
