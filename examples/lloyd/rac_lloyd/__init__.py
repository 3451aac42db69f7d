# file: examples/lloyd/rac_lloyd/__init__.py
"""Lloyd descent on a fixed guess of phi: each robot drives to the centroid of its Voronoi cell under a
guess it never revises (a bump over a floor). The smallest useful algorithm: it learns nothing."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from agents.algorithm import Algorithm, Heard, RobotSetup, Sequences, command, neighbours_of, take_states
from agents.geometry import Geometry, field_moments, voronoi_cell
from protocol.records import CoverageStateMsg
from protocol.scenario import Section, doc


class LloydParams(Section):
    centre: doc(tuple[float, float], "where the guess of phi peaks") = (0.5, 0.5)
    width: doc(float, "the width of its bump (a standard deviation)", gt=0) = 0.25
    floor: doc(float, "its value far from the bump, as a fraction of the peak", ge=0, le=1) = 0.1


def guess(params: LloydParams, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """The guess of phi on the tensor grid xs (Nx,) x ys (Ny,): (Ny, Nx), peak 1."""
    cx, cy = params.centre
    bump = np.exp(-((ys[:, None] - cy) ** 2 + (xs[None, :] - cx) ** 2) / (2 * params.width**2))
    return params.floor + (1 - params.floor) * bump


@dataclass(frozen=True, eq=False)
class LloydConfig:
    robot: int
    geometry: Geometry
    params: LloydParams
    gain: float
    phi: np.ndarray  # (Ny, Nx) the guess on the integration grid


@dataclass(frozen=True)
class LloydState:
    heard: Mapping[int, Heard] = field(default_factory=dict)  # each neighbour's latest position
    neighbours: tuple[int, ...] = ()
    seqs: Sequences = field(default_factory=Sequences)


class Lloyd(Algorithm):
    name = "lloyd"
    summary = "Lloyd descent on a fixed guess of phi (the tutorial's plugin)"
    Params = LloydParams
    state = CoverageStateMsg  # it has nothing to tell its neighbours but where it is
    properties = frozenset({"reach-cover", "modes-forward", "centroids", "neighbours-only"})

    def configure(self, setup: RobotSetup, params: LloydParams) -> LloydConfig:
        grid = setup.geometry.grid
        phi = guess(params, grid.xs, grid.ys)
        return LloydConfig(setup.robot, setup.geometry, params, setup.scenario.control.gain, phi)

    def initial(self, config: LloydConfig) -> LloydState:
        return LloydState()

    def on_messages(self, config, state, msgs):
        heard, verdicts = take_states(config.robot, state.neighbours, state.heard, msgs)
        return replace(state, heard=heard), verdicts

    def on_observation(self, config, state, obs, now):
        neighbours = neighbours_of(obs)
        heard = {j: h for j, h in state.heard.items() if j in neighbours}
        position = np.asarray(obs.position, dtype=float)
        cell = voronoi_cell(config.geometry.region, position, {j: h.position for j, h in heard.items()})
        _, centroid = field_moments(config.geometry.grid.window(cell), config.phi, position)
        seq, seqs = state.seqs.take("state")
        report = CoverageStateMsg(
            robot=config.robot, seq=seq, stamp=now, tick=obs.tick, position=position, mode=2,
            phase="cover", used=tuple(sorted(heard)), centroid=centroid,
        )  # fmt: skip
        seq, seqs = seqs.take("command")
        cmd = command(config.robot, seq, obs, now, config.gain * (centroid - position))
        return LloydState(heard=heard, neighbours=neighbours, seqs=seqs), [report, cmd]

    def event_seq(self, state):
        seq, seqs = state.seqs.take("event")
        return replace(state, seqs=seqs), seq

    def estimate(self, config, record, xs, ys):
        return guess(config.params, xs, ys)  # what it takes phi to be, whatever it measures


ALGORITHM = Lloyd()
