"""An algorithm as the runtimes call it: every call of a plugin's methods guarded, every step's output
checked against the interface's rules (``agents.algorithm``), in both runtimes alike.

A method that raises (anything, ``SystemExit`` too), or a step that returns what the interface does not
allow, is an ``AlgorithmFailure``: one line naming the algorithm, the method, the robot and what went
wrong. The runtimes end the run with it (status 1) and finish its log with what it holds. With ``-v`` the
plugin's traceback is logged too.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

from agents.algorithm import Algorithm
from protocol.errors import RuntimeFailure, one_line
from protocol.records import CommandMsg, Observation
from protocol.wire import Record

log = logging.getLogger(__name__)


class AlgorithmFailure(RuntimeFailure):
    """An algorithm broke a rule of the interface, or raised, during a run."""


class Guarded:
    """``algorithm`` with its calls guarded; its attributes (name, state, flood, ...) read through."""

    def __init__(self, algorithm: Algorithm) -> None:
        self.inner = algorithm

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def _call(self, method: str, robot: int | None, *args: Any) -> Any:
        try:
            return getattr(self.inner, method)(*args)
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # noqa: BLE001 (a plugin may raise anything; it ends the run in one line)
            log.debug("algorithm %s: %s raised", self.inner.name, method, exc_info=True)
            said = one_line(str(exc))
            raise AlgorithmFailure(
                f"{self._who(method, robot)} raised {type(exc).__name__}{': ' + said if said else ''}"
            ) from None

    def _who(self, method: str, robot: int | None) -> str:
        return f"algorithm {self.inner.name}: {method}" + (f" of robot {robot}" if robot is not None else "")

    def _step(self, method: str, robot: int, *args: Any, command: bool = False) -> tuple[Any, list[Record]]:
        got = self._call(method, robot, *args)
        if not (isinstance(got, tuple) and len(got) == 2 and isinstance(got[1], Sequence | list)):
            raise AlgorithmFailure(f"{self._who(method, robot)} returned {_kind(got)}, expected (state, [records])")
        state, out = got
        out = list(out)
        for msg in out:
            if not isinstance(msg, Record):
                raise AlgorithmFailure(f"{self._who(method, robot)} sent {_kind(msg)}, expected records")
            if getattr(msg, "robot", robot) != robot:
                raise AlgorithmFailure(f"{self._who(method, robot)} sent a record as robot {msg.robot}")
        commands = [m for m in out if isinstance(m, CommandMsg)]
        if command:
            states = [m for m in out if type(m) is self.inner.state]
            if len(commands) != 1 or len(states) != 1:
                raise AlgorithmFailure(
                    f"{self._who(method, robot)} sent {len(commands)} commands and {len(states)} "
                    f"{self.inner.state.__name__} records, expected one of each"
                )
            if not all(math.isfinite(v) for v in commands[0].velocity):
                raise AlgorithmFailure(f"{self._who(method, robot)} commanded velocity {commands[0].velocity}")
        elif commands:
            raise AlgorithmFailure(f"{self._who(method, robot)} sent a command outside a control step")
        return state, out

    # -- the interface, as the runtimes call it

    def configure(self, setup: Any, params: Any) -> Any:
        return self._call("configure", setup.robot, setup, params)

    def initial(self, config: Any, robot: int) -> Any:
        return self._call("initial", robot, config)

    def on_observation(self, config: Any, state: Any, obs: Observation, now: float) -> tuple[Any, list[Record]]:
        return self._step("on_observation", obs.robot, config, state, obs, now, command=True)

    def on_timer(self, config: Any, state: Any, now: float, robot: int) -> tuple[Any, list[Record]]:
        return self._step("on_timer", robot, config, state, now)

    def on_messages(self, config: Any, state: Any, msgs: Sequence[Record], robot: int) -> tuple[Any, list[str]]:
        got = self._call("on_messages", robot, config, state, msgs)
        if not (isinstance(got, tuple) and len(got) == 2) or len(got[1]) != len(msgs):
            raise AlgorithmFailure(
                f"{self._who('on_messages', robot)} returned {_kind(got)}, expected (state, one verdict a message)"
            )
        return got

    def next_deadline(self, config: Any, state: Any, now: float, robot: int) -> float:
        due = self._call("next_deadline", robot, config, state, now)
        if not isinstance(due, int | float) or math.isnan(due):
            raise AlgorithmFailure(f"{self._who('next_deadline', robot)} returned {due!r}, expected a time")
        return float(due)

    def event_seq(self, state: Any, robot: int) -> tuple[Any, int]:
        return self._call("event_seq", robot, state)

    def estimate(self, config: Any, record: Any, xs: Any, ys: Any) -> Any:
        return self._call("estimate", getattr(record, "robot", None), config, record, xs, ys)

    def basis_parameters(self, record: Any) -> Any:
        return self._call("basis_parameters", getattr(record, "robot", None), record)


def guard(algorithm: Algorithm | Guarded) -> Guarded:
    return algorithm if isinstance(algorithm, Guarded) else Guarded(algorithm)


def _kind(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text[:60]}{'...' if len(text) > 60 else ''}"
