"""Key expressions of a run, and the record each one carries. Everything lives under ``rac/<run-id>/``,
so two runs never cross; a log's topic is the key without that prefix (``/robot/3/state``).

    robot/<i>/state     RobotStateMsg      robot i's position, parameters and diagnostics (to neighbours, world);
                                           an algorithm of its own sends its own state record (topics_for)
    robot/<i>/flood     FloodMsg           robot i's Algorithm 2 tuple, in its TDMA slot (to neighbours); a
                                           plugin's timer-driven record, or nothing
    robot/<i>/cmd       CommandMsg         robot i's velocity command (to the world)
    robot/<i>/event     RobotEvent         robot i's mode changes, tours, rejected messages (to the log)
    world/obs/<i>       Observation        the world's observation for robot i
    world/truth         TruthMsg           ground-truth samples (cost, errors, bound)
    world/status        StatusMsg          the world's lifecycle: waiting, running, done, failed
    world/log           foxglove.Log       warnings: missed ticks, lost robots, bad messages
    viz/scene           foxglove.SceneUpdate
    viz/phi, phi_hat    foxglove.Grid
    control/start       StartMsg           the start time and speed-up (from the world)
    control/stop        StopMsg            everyone shuts down
    faults/<i>          FaultBatch         robot i's receiver-side fault decisions
    faults/processes    ProcessFaultMsg    the launcher's pauses and crashes of robot processes
    recorder/status     RecorderSummary    the recorder's counts, or why it failed
    scenario            (queryable)        the resolved scenario as TOML, served by the world
    context             (queryable)        RunContext: the true field and the basis, for the log's attachments
    alive/<role>[/<i>]  liveliness tokens
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from protocol import foxglove
from protocol.errors import ConfigError, WireError
from protocol.log_records import (
    RecorderSummary,
    RejectedPayload,
)
from protocol.records import (
    CommandMsg,
    FaultBatch,
    FloodMsg,
    Observation,
    ProcessFaultMsg,
    RobotEvent,
    RobotStateMsg,
    StartMsg,
    StatusMsg,
    StopMsg,
    TruthMsg,
)
from protocol.wire import Limits, decode

ROOT = "rac"
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_ID = re.compile(r"[0-9]{1,5}")  # ASCII digits only: '²'.isdigit() is True, int('²') fails
ROBOT_KINDS = ("state", "flood", "cmd", "event")
REJECTED_TOPIC = "/_recorder/rejected"


def valid_run_id(run_id: str) -> bool:
    """Run ids are one key chunk: letters, digits, '-' and '_' only."""
    return bool(_RUN_ID.fullmatch(run_id))  # match would take "abc\n": $ matches before a final newline


def parse_id(chunk: str) -> int | None:
    """A robot id written in ASCII digits, else None."""
    return int(chunk) if _ID.fullmatch(chunk) else None


@dataclass(frozen=True)
class Keys:
    run_id: str

    def __post_init__(self) -> None:
        if not isinstance(self.run_id, str) or not valid_run_id(self.run_id):
            raise ConfigError("run id", "1-64 letters, digits, '-' or '_'", self.run_id)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run_id}"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def robot(self, i: int, kind: str) -> str:
        return f"{self.prefix}/robot/{i}/{kind}"

    def robots(self, kind: str) -> str:
        return f"{self.prefix}/robot/*/{kind}"

    def observation(self, i: int) -> str:
        return f"{self.prefix}/world/obs/{i}"

    def world(self, name: str) -> str:
        return f"{self.prefix}/world/{name}"

    def viz(self, name: str) -> str:
        return f"{self.prefix}/viz/{name}"

    def control(self, name: str) -> str:
        return f"{self.prefix}/control/{name}"

    def faults(self, receiver: int | str) -> str:
        return f"{self.prefix}/faults/{receiver}"

    @property
    def recorder_status(self) -> str:
        return f"{self.prefix}/recorder/status"

    @property
    def scenario(self) -> str:
        return f"{self.prefix}/scenario"

    @property
    def context(self) -> str:
        return f"{self.prefix}/context"

    def alive(self, role: str, i: int | None = None) -> str:
        return f"{self.prefix}/alive/{role}" + ("" if i is None else f"/{i}")

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def topic(self, key: str) -> str | None:
        """The log topic of a key of this run (``/robot/3/state``), else None."""
        prefix = self.prefix + "/"
        return "/" + key[len(prefix) :] if key.startswith(prefix) else None

    def parse_robot(self, key: str) -> tuple[int, str] | None:
        """(robot id, kind) of a robot key of this run, or None."""
        parts = key.split("/")
        if len(parts) != 5 or parts[0] != ROOT or parts[1] != self.run_id or parts[2] != "robot":
            return None
        robot = parse_id(parts[3])
        if robot is None or parts[4] not in ROBOT_KINDS:
            return None
        return robot, parts[4]

    def parse_alive(self, key: str) -> tuple[str, int | None] | None:
        parts = key.split("/")
        if len(parts) < 4 or parts[:3] != [ROOT, self.run_id, "alive"]:
            return None
        if len(parts) == 4:
            return parts[3], None
        robot = parse_id(parts[4]) if len(parts) == 5 else None
        return None if robot is None else (parts[3], robot)


# ----------------------------------------------------------------------------- topics and their records


@dataclass(frozen=True)
class Topic:
    """A family of log topics, ``/robot/{id}/state``, and the record each carries. Where the topic names
    an id, the record's ``id_field`` must be that id (a robot may not speak for another)."""

    pattern: tuple[str, ...]
    kind: Any
    id_field: str | None = None

    def match(self, chunks: list[str]) -> int | None | bool:
        """The id in ``chunks`` (None if the pattern has none), or False when they do not match."""
        if len(chunks) != len(self.pattern):
            return False
        found: int | None = None
        for want, got in zip(self.pattern, chunks):
            if want == "{id}":
                found = parse_id(got)
                if found is None:
                    return False
            elif want != got:
                return False
        return found


COMMON_TOPICS: tuple[Topic, ...] = (
    Topic(("robot", "{id}", "cmd"), CommandMsg, "robot"),
    Topic(("robot", "{id}", "event"), RobotEvent, "robot"),
    Topic(("world", "obs", "{id}"), Observation, "robot"),
    Topic(("world", "truth"), TruthMsg),
    Topic(("world", "status"), StatusMsg),
    Topic(("world", "log"), foxglove.LogLine),
    Topic(("viz", "scene"), foxglove.SceneUpdate),
    Topic(("viz", "phi"), foxglove.Grid),
    Topic(("viz", "phi_hat"), foxglove.Grid),
    Topic(("control", "start"), StartMsg),
    Topic(("control", "stop"), StopMsg),
    Topic(("faults", "processes"), ProcessFaultMsg),
    Topic(("faults", "{id}"), FaultBatch, "receiver"),
    Topic(("recorder", "status"), RecorderSummary),
    Topic(("_recorder", "rejected"), RejectedPayload),
)


def topics_for(state: Any = RobotStateMsg, flood: Any = FloodMsg) -> tuple[Topic, ...]:
    """The topics of a run whose algorithm sends ``state`` on robot/<i>/state and ``flood`` (None: nothing)
    on robot/<i>/flood; the rest are every run's (``agents.plugins.topics`` gives an algorithm's)."""
    robot = [Topic(("robot", "{id}", "state"), state, "robot")]
    if flood is not None:
        robot.append(Topic(("robot", "{id}", "flood"), flood, "robot"))
    return (*robot, *COMMON_TOPICS)


TOPICS: tuple[Topic, ...] = topics_for()
"""The topics of a run of the paper's algorithms."""


def topic_of(topic: str, topics: tuple[Topic, ...] = TOPICS) -> tuple[Topic, int | None] | None:
    """The topic family of a log topic and the id it names, or None for a topic that is not ours."""
    chunks = topic.strip("/").split("/")
    for t in topics:
        found = t.match(chunks)
        if found is not False:
            return t, found
    return None


def schema_name(kind: Any) -> str:
    """The schema name a log gives a record kind (``rac.RobotState``, ``foxglove.Grid``)."""
    if kind is RobotEvent:
        return "rac.Event"
    return kind.SCHEMA


def decode_topic(topic: str, payload: bytes, limits: Limits, topics: tuple[Topic, ...] = TOPICS) -> Any:
    """The record a log topic carries, decoded and checked, with the id in the topic matching the
    record's own. Raises WireError."""
    found = topic_of(topic, topics)
    if found is None:
        raise WireError(f"{topic}: not a topic of a run")
    t, ident = found
    record = decode(t.kind, payload, limits)
    if t.id_field is not None and getattr(record, t.id_field) != ident:
        raise WireError(f"{topic}: the message claims {t.id_field} {getattr(record, t.id_field)}")
    return record


def key_matches(expr: str, key: str) -> bool:
    """Zenoh's wildcard rules for the subset we use: ``*`` is one chunk, ``**`` any number of chunks."""
    return _match(expr.split("/"), key.split("/"))


def _match(pattern: list[str], chunks: list[str]) -> bool:
    if not pattern:
        return not chunks
    head = pattern[0]
    if head == "**":
        return any(_match(pattern[1:], chunks[k:]) for k in range(len(chunks) + 1))
    if not chunks:
        return False
    if head == "*" or head == chunks[0]:
        return _match(pattern[1:], chunks[1:])
    return False
