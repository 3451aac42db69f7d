"""The paper's algorithms as plugins: robust (with its dead-zone variants, ``estimator.dead_zone``), the
standard baseline of Schwager et al. 2009 and the clairvoyant one, each an ``Algorithm`` over the sans-IO
core of ``agents.core``. Their parameters are the scenario's estimator and control tables, as they always
were, so ``algorithm.params`` takes none."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from agents import core
from agents.algorithm import PROPERTIES, Algorithm, RobotSetup
from protocol.records import FloodMsg, Observation, RobotStateMsg
from protocol.wire import Record

EXPLORATION = frozenset({"stopped-at-tour", "tours-cover-centres", "flood-latency"})
"""What only an algorithm that partitions, floods and tours has (Algorithm 1 and 2)."""


class PaperAlgorithm(Algorithm):
    """One of the paper's three, by name."""

    state = RobotStateMsg
    flood = FloodMsg

    def __init__(self, name: str, summary: str, properties: frozenset[str], *, needs_truth: bool = False) -> None:
        self.name = name  # type: ignore[misc]
        self.summary = summary  # type: ignore[misc]
        self.properties = properties  # type: ignore[misc]
        self.needs_truth = needs_truth  # type: ignore[misc]

    def configure(self, setup: RobotSetup, params: Any) -> core.RobotParams:
        return core.make_params(
            setup.scenario,
            setup.robot,
            setup.phi_eps_max,
            geometry=setup.geometry,
            known_field=setup.known_field,
            algorithm=self.name,  # type: ignore[arg-type]
        )

    def initial(self, config: core.RobotParams) -> core.RobotState:
        return core.initial_state(config)

    def on_observation(
        self, config: core.RobotParams, state: core.RobotState, obs: Observation, now: float
    ) -> tuple[core.RobotState, list[Record]]:
        return core.on_observation(config, state, obs, now)  # type: ignore[return-value]

    def on_messages(
        self, config: core.RobotParams, state: core.RobotState, msgs: Sequence[Record]
    ) -> tuple[core.RobotState, list[str]]:
        return core.on_messages(config, state, msgs)  # type: ignore[arg-type]

    def on_timer(self, config: core.RobotParams, state: core.RobotState, now: float) -> tuple[Any, list[Record]]:
        return core.on_timer(config, state, now)  # type: ignore[return-value]

    def next_deadline(self, config: core.RobotParams, state: core.RobotState, now: float) -> float:
        return core.next_deadline(config, state, now)

    def event_seq(self, state: core.RobotState) -> tuple[core.RobotState, int]:
        return core.take_event_seq(state)

    def estimate(self, config: core.RobotParams, record: Any, xs: np.ndarray, ys: np.ndarray) -> np.ndarray | None:
        basis = config.geometry.basis
        a = self.basis_parameters(record)
        if a is None or a.size != basis.m:
            return None
        return basis.on_grid(a, basis.factor_x(xs), basis.factor_y(ys))

    def basis_parameters(self, record: Any) -> np.ndarray | None:
        return record.a_hat if isinstance(record, RobotStateMsg) else None


ALL = frozenset(PROPERTIES)
ROBUST = PaperAlgorithm(
    "robust", "this paper: dead-zone adaptation, partition, TSP exploration, then coverage (eqs 7-14)", ALL
)
STANDARD = PaperAlgorithm(
    "standard",
    "Schwager et al. 2009: the same law without dead zone or exploration, cover from t = 0",
    ALL - EXPLORATION,
)
CLAIRVOYANT = PaperAlgorithm(
    "clairvoyant", "Lloyd descent on the true phi: the reference no learner beats", ALL - EXPLORATION, needs_truth=True
)
