"""The plugin interface: one robot's algorithm as a sans-IO object (docs/algorithms.md).

An algorithm takes in what the world observes for its robot (position, the sensor's readings along the
last tick's path, who its Voronoi neighbours are), its neighbours' messages and the time by its own clock,
and gives out records: the command to the world, its state message (to its neighbours and the world),
optionally a timer-driven message (``flood``, Algorithm 2's channel for the paper's algorithms), and events
for the log. It reads no clock, opens no socket and draws no random number it was not given, so the
lockstep runner and the robot process drive the same object and one seed gives one run in both.

One ``Algorithm`` object serves every robot of a run: it holds no robot's data. ``configure`` makes a
robot's constants (its ``config``) from a ``RobotSetup`` and the algorithm's own parameters, ``initial``
its first state, and each step returns the next state: ``(config, state, input) -> (state, records)``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from agents.geometry import Geometry
from protocol.records import CommandMsg, CoverageStateMsg, EventMsg, Observation, StateReport
from protocol.scenario import Scenario, Section
from protocol.wire import Record

PROPERTIES: dict[str, str] = {
    "reach-cover": "every robot reaches cover",
    "stopped-at-tour": "when any robot computes its tour, every other robot is stopped",
    "tours-cover-centres": "every basis centre lies in some robot's tour",
    "modes-forward": "modes and tuple entries only move forward",
    "own-slot": "each robot broadcasts only in its own TDMA slot, by true time",
    "flood-latency": "every robot learns all-explore within n T of the last switch (flood latency against n T)",
    "consensus": "parameter consensus: final spread, and bias against the optimal parameters",
    "centroids": "every robot converges to its estimated centroid",
    "cost-monotone": "the true cost does not increase once all robots cover (in the fault-free tail)",
    "lyapunov": "the Lyapunov function (18), with H under K^T a, does not increase once all robots cover",
    "neighbours-only": "only neighbours talked: no robot used a non-neighbour's message",
    "bound-17": "the parameter error stays within bound (17) at the end",
}
"""The paper's properties that ``rac check`` judges, by checker name. An algorithm names those that apply
to it; the others are reported "not applicable"."""

GENERIC_PROPERTIES = frozenset({"reach-cover", "modes-forward", "centroids", "neighbours-only"})
"""Those any algorithm's log can be judged on (they read only the common state fields and the events)."""

NEEDS_BASIS_PARAMETERS = frozenset({"consensus", "lyapunov", "bound-17"})
"""Those that read parameters in the paper's basis (``Algorithm.basis_parameters``)."""

BOUND_FIELDS = ("lam_max", "lam_min", "beta_norm")
"""What bound (17) reads of a state record."""


class NoParams(Section):
    """The parameters of an algorithm that takes none in ``algorithm.params``."""


@dataclass(frozen=True, eq=False)
class RobotSetup:
    """What an algorithm is given to set up one robot, the same in every runtime."""

    robot: int
    scenario: Scenario  # resolved: basis.per_side and estimator.phi_eps_max are numbers
    geometry: Geometry  # Q, the paper's basis and the integration grid
    known_field: np.ndarray | None = None  # the true phi on the grid; given only to an algorithm that needs_truth

    @property
    def n(self) -> int:
        return self.scenario.robots.count

    @property
    def phi_eps_max(self) -> float:
        return float(self.scenario.estimator.phi_eps_max)


class Algorithm(ABC):
    """A robot's algorithm. Subclass it, set the class attributes, write the five abstract methods.

    - ``name``: what ``algorithm.kind`` calls it (its entry point's name in ``rac.algorithms``).
    - ``Params``: its parameter table (a ``protocol.scenario.Section``: typed fields made with ``doc``),
      given in ``algorithm.params``; checked on load, unknown keys refused.
    - ``state``: the record it sends on robot/<i>/state each control step, to its neighbours and the world:
      a ``protocol.records.StateReport`` or one with the same fields (``CoverageStateMsg`` if it has nothing
      to add). Its JSON Schema goes into the log, so it must be one Foxglove reads (``protocol.schema``).
    - ``flood``: the record ``on_timer`` sends on robot/<i>/flood, or None.
    - ``properties``: the names in ``PROPERTIES`` that apply to it; ``rac check`` says the others are not
      applicable.
    - ``needs_truth``: it is given the true field (the clairvoyant baseline); it cannot run as a process.
    """

    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    Params: ClassVar[type[Section]] = NoParams
    state: ClassVar[type[Record]] = CoverageStateMsg
    flood: ClassVar[type[Record] | None] = None
    properties: ClassVar[frozenset[str]] = GENERIC_PROPERTIES
    needs_truth: ClassVar[bool] = False

    @abstractmethod
    def configure(self, setup: RobotSetup, params: Any) -> Any:
        """One robot's constants, from its setup and the checked ``params`` (an instance of ``Params``)."""

    @abstractmethod
    def initial(self, config: Any) -> Any:
        """The robot's state before its first observation (and after a restart)."""

    @abstractmethod
    def on_observation(self, config: Any, state: Any, obs: Observation, now: float) -> tuple[Any, list[Record]]:
        """The control step, at ``now`` by the robot's clock: the new state and what to send, which must
        hold exactly one ``CommandMsg`` (the velocity to hold) and one ``state`` record answering ``obs``."""

    @abstractmethod
    def on_messages(self, config: Any, state: Any, msgs: Sequence[Record]) -> tuple[Any, list[str]]:
        """Neighbours' ``state`` and ``flood`` records (decoded and checked), in arrival order: the new state
        and one verdict per message, ``"used"`` or why it was not (``"stale"``, ``"not-neighbour"``...)."""

    @abstractmethod
    def event_seq(self, state: Any) -> tuple[Any, int]:
        """The next number of the robot's event sequence, for an event the runtime writes itself."""

    def on_timer(self, config: Any, state: Any, now: float) -> tuple[Any, list[Record]]:
        """A timer the robot asked for (``next_deadline``) is due: the new state and what to send."""
        return state, []

    def next_deadline(self, config: Any, state: Any, now: float) -> float:
        """The robot-clock time at which ``on_timer`` next has something to do (infinity: never)."""
        return math.inf

    def estimate(self, config: Any, record: Any, xs: np.ndarray, ys: np.ndarray) -> np.ndarray | None:
        """The robot's estimate of phi that a ``state`` record describes, on the tensor grid xs (Nx,) x ys
        (Ny,): (Ny, Nx), or None if it describes none. The world's ground truth and the log tools use it."""
        return None

    def basis_parameters(self, record: Any) -> np.ndarray | None:
        """The record's parameters in the paper's basis (eq 4), a_hat (m,), if the algorithm has them."""
        return None


# ----------------------------------------------------------------------------- what a plugin may reuse


@dataclass(frozen=True)
class Sequences:
    """Next sequence number per message kind (``state``, ``command``, ``event``...), as an immutable value."""

    next: Mapping[str, int] = field(default_factory=dict)

    def take(self, kind: str) -> tuple[int, Sequences]:
        seq = self.next.get(kind, 0)
        return seq, Sequences({**self.next, kind: seq + 1})


@dataclass(frozen=True, eq=False)
class Heard:
    """The latest state a neighbour sent: its position and sequence number."""

    position: np.ndarray
    seq: int


def take_states(
    robot: int, neighbours: tuple[int, ...], heard: Mapping[int, Heard], msgs: Sequence[StateReport]
) -> tuple[dict[int, Heard], list[str]]:
    """The latest position of each current neighbour, from ``msgs`` in arrival order: the new table and a
    verdict per message (``used``, ``self``, ``not-neighbour`` or ``stale``: not newer than one already had)."""
    table = dict(heard)
    verdicts = []
    for msg in msgs:
        if msg.robot == robot:
            verdicts.append("self")
        elif msg.robot not in neighbours:
            verdicts.append("not-neighbour")
        elif msg.robot in table and msg.seq <= table[msg.robot].seq:
            verdicts.append("stale")
        else:
            table[msg.robot] = Heard(position=np.asarray(msg.position, dtype=float), seq=msg.seq)
            verdicts.append("used")
    return table, verdicts


def neighbours_of(obs: Observation) -> tuple[int, ...]:
    """The robot's Voronoi neighbours, as the world told them in ``obs`` (sorted, itself left out)."""
    return tuple(sorted(set(obs.neighbours) - {obs.robot}))


def saturate(u: np.ndarray, v_max: float) -> np.ndarray:
    """``u`` (2,) scaled down to speed ``v_max`` if it is faster."""
    speed = float(np.hypot(u[0], u[1]))
    return u * (v_max / speed) if speed > v_max else u


def command(robot: int, seq: int, obs: Observation, now: float, velocity: np.ndarray) -> CommandMsg:
    return CommandMsg(robot=robot, seq=seq, stamp=now, tick=obs.tick, velocity=velocity)


def key_kind(algorithm: Algorithm, msg: Record) -> str:
    """The last chunk of the key robot i sends ``msg`` on: state, flood, cmd or event."""
    if isinstance(msg, EventMsg):
        return "event"
    if isinstance(msg, CommandMsg):
        return "cmd"
    if isinstance(msg, algorithm.state):
        return "state"
    if algorithm.flood is not None and isinstance(msg, algorithm.flood):
        return "flood"
    raise TypeError(f"{algorithm.name} sent a {type(msg).__name__}, which is none of its records")
