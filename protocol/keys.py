"""Key expressions of a run. Everything lives under ``rac/<run-id>/``, so two runs never cross.

    rac/<run>/robot/<i>/state     robot i's position, parameters and diagnostics (to neighbours, world)
    rac/<run>/robot/<i>/flood     robot i's Algorithm 2 tuple, in its TDMA slot (to neighbours)
    rac/<run>/robot/<i>/cmd       robot i's velocity command (to the world)
    rac/<run>/robot/<i>/event     robot i's events: mode changes, tours, rejected messages (to the log)
    rac/<run>/world/obs/<i>       the world's observation for robot i
    rac/<run>/world/truth         ground-truth samples (cost, errors, bound)
    rac/<run>/world/status        the world's lifecycle: waiting, running, done
    rac/<run>/world/log           foxglove.Log lines (warnings: missed ticks, lost robots, bad messages)
    rac/<run>/viz/...             foxglove.SceneUpdate and foxglove.Grid for Foxglove
    rac/<run>/control/start       the start time and speed-up (from the world)
    rac/<run>/control/stop        everyone shuts down
    rac/<run>/scenario            queryable: the resolved scenario, served by the world
    rac/<run>/alive/<role>[/<i>]  liveliness tokens
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.errors import ConfigError

ROOT = "rac"
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
ROBOT_KINDS = ("state", "flood", "cmd", "event")


def valid_run_id(run_id: str) -> bool:
    """Run ids are one key chunk: letters, digits, '-' and '_' only."""
    return bool(_RUN_ID.match(run_id))


@dataclass(frozen=True)
class Keys:
    run_id: str

    def __post_init__(self) -> None:
        if not valid_run_id(self.run_id):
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

    @property
    def scenario(self) -> str:
        return f"{self.prefix}/scenario"

    def alive(self, role: str, i: int | None = None) -> str:
        return f"{self.prefix}/alive/{role}" + ("" if i is None else f"/{i}")

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def parse_robot(self, key: str) -> tuple[int, str] | None:
        """(robot id, kind) of a robot key of this run, or None."""
        parts = key.split("/")
        if len(parts) != 5 or parts[0] != ROOT or parts[1] != self.run_id or parts[2] != "robot":
            return None
        if not parts[3].isdigit() or parts[4] not in ROBOT_KINDS:
            return None
        return int(parts[3]), parts[4]

    def parse_alive(self, key: str) -> tuple[str, int | None] | None:
        parts = key.split("/")
        if len(parts) < 4 or parts[:3] != [ROOT, self.run_id, "alive"]:
            return None
        if len(parts) == 4:
            return parts[3], None
        if len(parts) == 5 and parts[4].isdigit():
            return parts[3], int(parts[4])
        return None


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
