"""A lockstep run read like a recorded one: its records go to a ``RunLog`` (for the checkers and the
summaries) and, if asked, to an MCAP file in the same format as a multi-process run's."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from agents.plugins import topics_of
from protocol.config import scenario_to_json, scenario_to_toml
from protocol.recording import LOCKSTEP_EPOCH_NS, LogSink, RunLogWriter, Tee
from protocol.wire import Limits
from world.analysis.runlog import RunLog, RunLogBuilder
from world.nodes.outputs import check_new_file, create_exclusive
from world.sim.lockstep import RunResult, run_lockstep
from world.sim.resolve import resolve_scenario
from world.sim.truth import Truth, run_context

log = logging.getLogger(__name__)


def check_log_path(path: Path) -> None:
    """A lockstep run's ``--log``: a new file in a folder that can be written (ConfigError, else)."""
    check_new_file(path, "--log")


def lockstep_run(
    scenario, truth: Truth, *, log_path: Path | None = None, on_tick: Callable | None = None
) -> tuple[RunResult, RunLog]:
    """Run a scenario in lockstep; the result and its records as a RunLog (and at ``log_path``, an MCAP log)."""
    resolved = resolve_scenario(scenario, truth)
    context = run_context(truth)
    builder = RunLogBuilder(scenario=resolved, context=context)
    sink: LogSink = builder
    stream = writer = None
    if log_path is not None:
        stream = create_exclusive(log_path)
        writer = RunLogWriter(stream, limits=Limits.of(resolved), topics=topics_of(resolved))
        writer.metadata(
            "run", {"run_id": log_path.stem, "recorder_start_unix_ns": str(LOCKSTEP_EPOCH_NS), "runtime": "lockstep"}
        )
        writer.context(
            scenario_to_toml(resolved, with_docs=False), scenario_to_json(resolved), context, unix_ns=LOCKSTEP_EPOCH_NS
        )
        sink = Tee(builder, writer)
    try:
        try:
            result = run_lockstep(scenario, truth, sink=sink, on_tick=on_tick)
        except BaseException:
            if writer is not None:  # what the run wrote before it failed stays readable
                _finish_anyway(writer, log_path)
            raise
        if writer is not None:
            writer.metadata("stop", {"received_unix_ns": str(LOCKSTEP_EPOCH_NS + round(result.end_time * 1e9))})
            writer.finish(path=str(log_path))
    finally:
        if stream is not None:
            stream.close()
    return result, builder.finish()


def _finish_anyway(writer: RunLogWriter, log_path: Path) -> None:
    try:
        writer.finish(path=str(log_path))
    except Exception as exc:  # noqa: BLE001 (the run's own failure is what is said)
        log.warning("%s: could not be finished (%s)", log_path, exc)


def lockstep_to_mcap(scenario, truth: Truth, path: Path, *, on_tick: Callable | None = None) -> RunResult:
    """Run a scenario in lockstep and write its log to ``path``."""
    result, _ = lockstep_run(scenario, truth, log_path=path, on_tick=on_tick)
    return result
