"""An algorithm as the runtimes call it: every call of a plugin's methods guarded, every step's output
checked against the interface's rules (``agents.algorithm``), in both runtimes alike.

A method that raises (anything, ``SystemExit`` too), or a step that returns what the interface does not
allow, is an ``AlgorithmFailure``: one line naming the algorithm, the method, the robot and what went
wrong. The runtimes end the run with it (status 1) and finish its log with what it holds. With ``-v`` the
plugin's traceback is logged too. In a robot's process a call that does not return within
``STEP_HANG_S`` ends the process the same way (``StepWatch``).
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from agents.algorithm import Algorithm
from protocol.errors import RuntimeFailure, one_line
from protocol.lifecycle import ExitStatus
from protocol.records import CommandMsg, EventMsg, Observation
from protocol.wire import Record

log = logging.getLogger(__name__)
STEP_HANG_S = 10.0  # wall seconds one call of a robot process's algorithm may take (a step takes milliseconds)


class AlgorithmFailure(RuntimeFailure):
    """An algorithm broke a rule of the interface, or raised, during a run."""


class StepWatch:
    """A thread that ends its robot's process when one call of the algorithm has not returned within
    ``limit_s``: a hung step would otherwise keep the process's liveliness token (Zenoh's threads hold it),
    and the world would count the robot alive. Time is counted in the thread's own wake-ups, so a process
    stopped by SIGSTOP (a pause fault) is not taken for a hung one when it resumes."""

    def __init__(self, robot: int, algorithm: str, limit_s: float, period_s: float = 0.25) -> None:
        self.robot, self.algorithm, self.limit_s, self.period_s = robot, algorithm, limit_s, period_s
        self._call: tuple[int, str] | None = None  # (number, method) of the call under way
        self._calls = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="step-watch", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def begin(self, method: str) -> None:
        self._calls += 1
        self._call = (self._calls, method)

    def end(self) -> None:
        self._call = None

    def _watch(self) -> None:
        seen, waited = None, 0.0
        while not self._stop.wait(self.period_s):
            call = self._call
            seen, waited = (call, waited + self.period_s) if call is not None and call == seen else (call, 0.0)
            if call is not None and waited >= self.limit_s:
                sys.stderr.write(
                    f"robot {self.robot}: error: algorithm {self.algorithm}: {call[1]} of robot {self.robot} has "
                    f"not returned in {self.limit_s:g} s\n"
                )
                sys.stderr.flush()
                os._exit(ExitStatus.FAILED)  # the loop is stuck in the call: nothing else can end the process


class Guarded:
    """``algorithm`` with its calls guarded; its attributes (name, state, flood, ...) read through. With a
    ``StepWatch``, a call that does not return ends the process (a robot's)."""

    def __init__(self, algorithm: Algorithm, watch: StepWatch | None = None) -> None:
        self.inner = algorithm
        self.watch = watch
        self.basis_size: int | None = None  # m, once a world knows it: basis_parameters must give (m,)
        kinds = (CommandMsg, EventMsg, algorithm.state, getattr(algorithm, "flood", None))
        self._sendable = tuple(t for t in kinds if t)  # what its steps may send

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def _call(self, method: str, robot: int | None, *args: Any) -> Any:
        watch = self.watch
        if watch is not None:
            watch.begin(method)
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
        finally:
            if watch is not None:
                watch.end()

    def _who(self, method: str, robot: int | None) -> str:
        return f"algorithm {self.inner.name}: {method}" + (f" of robot {robot}" if robot is not None else "")

    def _step(self, method: str, robot: int, *args: Any, command: bool = False) -> tuple[Any, list[Record]]:
        got = self._call(method, robot, *args)
        if not (isinstance(got, tuple) and len(got) == 2 and isinstance(got[1], Sequence | list)):
            raise AlgorithmFailure(f"{self._who(method, robot)} returned {_kind(got)}, expected (state, [records])")
        state, out = got
        out = list(out)
        for msg in out:
            if not isinstance(msg, self._sendable):
                raise AlgorithmFailure(f"{self._who(method, robot)} sent {_kind(msg)}, none of its records")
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
        robot = getattr(record, "robot", None)
        grid = self._call("estimate", robot, config, record, xs, ys)
        if grid is not None and not (isinstance(grid, np.ndarray) and grid.shape == (len(ys), len(xs))):
            raise AlgorithmFailure(
                f"{self._who('estimate', robot)} gave {_kind(grid)}, expected ({len(ys)}, {len(xs)})"
            )
        return grid

    def basis_parameters(self, record: Any) -> Any:
        robot = getattr(record, "robot", None)
        a = self._call("basis_parameters", robot, record)
        want = (self.basis_size,) if self.basis_size is not None else None
        if a is not None and not (isinstance(a, np.ndarray) and a.ndim == 1 and (want is None or a.shape == want)):
            raise AlgorithmFailure(f"{self._who('basis_parameters', robot)} gave {_kind(a)}, expected (m,) = {want}")
        return a


def guard(algorithm: Algorithm | Guarded, watch: StepWatch | None = None) -> Guarded:
    if isinstance(algorithm, Guarded):
        return algorithm if watch is None else Guarded(algorithm.inner, watch)
    return Guarded(algorithm, watch)


def _kind(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    text = " ".join(repr(value).split())
    return f"{type(value).__name__} {text[:60]}{'...' if len(text) > 60 else ''}"
