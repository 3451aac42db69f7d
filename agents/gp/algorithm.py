"""The decentralized Gaussian-process coverage baseline (docs/algorithms.md): each robot keeps a sparse GP
posterior over phi from its own samples and those its Delaunay neighbours relay. While it explores, it drives
to the point of its Voronoi cell where mu + beta sigma is highest (a UCB trade-off: where the posterior is
unsure, towards high phi between equally unsure points); once sigma is small everywhere in its cell, or its
exploration time is up, it descends on the posterior mean to its cell's centroid, as Lloyd's algorithm does.

A step: take in the samples that are new and informative (predictive variance above ``novelty`` of the
prior's: the rest add little, and leaving them out bounds the traffic), update the posterior (one M x M
Cholesky factorisation), find the centroid under mu on the integration grid (and while exploring, sigma on
a coarser subgrid), command u = k (target - p) at most v_max, and send the common state fields, the
posterior mean's weights and up to ``message_samples`` samples to relay.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Annotated, Any, Literal

import msgspec
import numpy as np

from agents.algorithm import (
    GENERIC_PROPERTIES,
    Algorithm,
    Heard,
    RobotSetup,
    Sequences,
    command,
    neighbours_of,
    saturate,
    take_states,
)
from agents.geometry import CellWindow, Geometry, voronoi_cell
from agents.gp import kernel as gp
from agents.gp import relay
from agents.gp.records import GPStateMsg, RelayedSamples
from protocol.records import ModeEvent, Observation
from protocol.scenario import Section, doc
from protocol.wire import Record

RHO_MIN = 1e-3  # the density's floor (phi > 0; a mean below it is an artefact of the prior)
NOISE_FLOOR = 0.05  # noise_std = auto: the sensor's noise, at least this (a nugget for what l cannot resolve)
INDUCING_MOST = 30


class GPParams(Section):
    length_scale: doc(
        float,
        "the squared-exponential kernel's length scale, as a fraction of Q's width (its box's larger side)",
        gt=0,
        le=1,
    ) = 0.1
    signal_std: doc(
        float, "prior standard deviation of phi about prior_mean (phi is normalised into (0, 1])", gt=0, le=10
    ) = 0.3
    prior_mean: doc(float, "prior mean of phi", ge=-10, le=10) = 0.5
    noise_std: doc(
        Annotated[float, msgspec.Meta(gt=0, le=10)] | Literal["auto"],
        f"sensor noise the posterior assumes; auto = sensor.noise_std, at least {NOISE_FLOOR}",
    ) = "auto"
    inducing_per_side: doc(
        Annotated[int, msgspec.Meta(ge=2, le=INDUCING_MOST)] | Literal["auto"],
        f"inducing points per side, a regular grid over Q's box (2 to {INDUCING_MOST}); auto = spaced at most 3/4 "
        "of a length scale apart",
    ) = "auto"
    beta: doc(
        float, "exploring, a robot drives to the point of its cell where mu + beta sigma is highest", ge=0, le=1000
    ) = 10.0
    explore_s: doc(float, "a robot explores for at most this many seconds from its first step (0: never)", ge=0) = 30.0
    done_std: doc(
        float,
        "... and stops sooner once sigma is below this fraction of signal_std everywhere in its cell",
        ge=0,
        le=1,
    ) = 0.2
    novelty: doc(
        float,
        "a sample enters the posterior if its predictive variance is above this fraction of the prior's",
        ge=0,
        lt=1,
    ) = 0.02
    message_samples: doc(int, "samples relayed in one message, at most", ge=0, le=64) = 32
    relay_repeats: doc(int, "how many messages relay each sample (a message may be lost)", ge=1, le=10) = 2


@dataclass(frozen=True, eq=False)
class GPConfig:
    robot: int
    geometry: Geometry
    kernel: gp.Kernel
    mean: float
    noise: float
    beta: float
    explore_s: float
    done_std: float
    novelty: float
    per_message: int
    repeats: int
    gain: float
    v_max: float
    wx: np.ndarray  # (Nx, Mx) the kernel's whitened factors on the integration grid
    wy: np.ndarray  # (Ny, My)
    stride: int  # the standard deviation is computed every ``stride`` grid points
    prior: gp.Posterior


@dataclass(frozen=True, eq=False)
class GPState:
    posterior: gp.Posterior
    seqs: Sequences = field(default_factory=Sequences)
    seen: relay.Seen = field(default_factory=relay.Seen)
    outbox: relay.Outbox = field(default_factory=relay.Outbox)
    pending: tuple[relay.Sample, ...] = ()  # relayed to it, not yet tested
    serial: int = 0  # the next serial of its own samples
    heard: Mapping[int, Heard] = field(default_factory=dict)
    neighbours: tuple[int, ...] = ()
    started: float | None = None  # its clock at its first step
    phase: str = "tour"  # tour (mode explore) while it explores, then cover


def _width(geometry: Geometry) -> float:
    xmin, xmax, ymin, ymax = geometry.region.bounds
    return max(xmax - xmin, ymax - ymin)


class GaussianProcess(Algorithm):
    name = "gp"
    summary = "decentralized sparse Gaussian-process coverage: UCB exploration, then Lloyd descent on the mean"
    Params = GPParams
    state = GPStateMsg
    properties = GENERIC_PROPERTIES

    def configure(self, setup: RobotSetup, params: GPParams) -> GPConfig:
        g, s = setup.geometry, setup.scenario
        width = _width(g)
        length = params.length_scale * width
        per_side = params.inducing_per_side
        if per_side == "auto":
            per_side = gp.inducing_per_side(length, width, most=INDUCING_MOST)
        kernel = gp.grid_kernel(g.region.bounds, per_side=per_side, length=length, variance=params.signal_std**2)
        noise = max(s.sensor.noise_std, NOISE_FLOOR) if params.noise_std == "auto" else float(params.noise_std)
        grid = g.grid
        stride = max(1, round(length / 3 / grid.dx))
        return GPConfig(
            robot=setup.robot,
            geometry=g,
            kernel=kernel,
            mean=params.prior_mean,
            noise=noise,
            beta=params.beta,
            explore_s=params.explore_s,
            done_std=params.done_std,
            novelty=params.novelty,
            per_message=params.message_samples,
            repeats=params.relay_repeats,
            gain=s.control.gain,
            v_max=s.control.v_max,
            wx=kernel.wx(grid.xs),
            wy=kernel.wy(grid.ys),
            stride=stride,
            prior=gp.prior(kernel),
        )

    def initial(self, config: GPConfig) -> GPState:
        return GPState(posterior=config.prior, phase="tour" if config.explore_s > 0 else "cover")

    def on_messages(self, config: GPConfig, state: GPState, msgs: Sequence[Record]) -> tuple[GPState, list[str]]:
        heard, verdicts = take_states(config.robot, state.neighbours, state.heard, msgs)  # type: ignore[arg-type]
        relayed = [
            relay.Sample(x, y, phi, origin, serial)
            for msg, verdict in zip(msgs, verdicts)
            if verdict in ("used", "stale")
            for x, y, phi, origin, serial in zip(*_columns(msg.samples))  # type: ignore[attr-defined]
        ]
        new = relay.fresh(state.seen, relayed, config.robot)
        pending = (state.pending + tuple(new))[-relay.QUEUE_MAX :]
        return replace(state, heard=heard, seen=relay.mark(state.seen, new), pending=pending), verdicts

    def on_observation(
        self, config: GPConfig, state: GPState, obs: Observation, now: float
    ) -> tuple[GPState, list[Record]]:
        started = now if state.started is None else state.started
        neighbours = neighbours_of(obs)
        heard = {j: h for j, h in state.heard.items() if j in neighbours}
        state = _take_in(config, replace(state, neighbours=neighbours, heard=heard, started=started), obs)
        position = np.asarray(obs.position, dtype=float)
        used = tuple(sorted(heard))
        cell = voronoi_cell(config.geometry.region, position, {j: heard[j].position for j in used})
        window = config.geometry.grid.window(cell)
        post, k = state.posterior, config.kernel
        mu = gp.mean_on_grid(k, post.weights, config.wx[window.ix], config.wy[window.iy], mean=config.mean)
        centroid = _centroid(window, mu, position)
        out: list[Record] = []
        seqs, target, max_std = state.seqs, centroid, None
        if state.phase == "tour":
            sigma = _sigma(config, post, window)
            inside = window.weights > 0
            max_std = float(sigma[inside].max()) if inside.any() else 0.0
            if now - started < config.explore_s and max_std > config.done_std * math.sqrt(k.variance):
                target = _ucb_point(window, mu + config.beta * sigma, inside, position)
            else:  # its cell is known well enough, or its time is up: Lloyd descent on the posterior mean
                seq, seqs = seqs.take("event")
                out.append(
                    ModeEvent(robot=config.robot, seq=seq, stamp=now, tick=obs.tick, mode="cover", phase="cover")
                )
                state = replace(state, phase="cover")
        velocity = saturate(config.gain * (target - position), config.v_max)
        sent, outbox = relay.take(state.outbox, config.per_message)
        seq, seqs = seqs.take("state")
        out.append(
            GPStateMsg(
                robot=config.robot, seq=seq, stamp=now, tick=obs.tick, position=position,
                mode=2 if state.phase == "cover" else 1, phase=state.phase, used=used, centroid=centroid,
                target=target, weights=post.weights, samples=_relayed(sent), held=post.count, max_std=max_std,
            )
        )  # fmt: skip
        seq, seqs = seqs.take("command")
        out.append(command(config.robot, seq, obs, now, velocity))
        return replace(state, outbox=outbox, seqs=seqs), out

    def event_seq(self, state: GPState) -> tuple[GPState, int]:
        seq, seqs = state.seqs.take("event")
        return replace(state, seqs=seqs), seq

    def estimate(self, config: GPConfig, record: Any, xs: np.ndarray, ys: np.ndarray) -> np.ndarray | None:
        weights = getattr(record, "weights", None)
        if weights is None or weights.size != config.kernel.m:
            return None
        k = config.kernel
        return gp.mean_on_grid(k, np.asarray(weights, dtype=float), k.wx(xs), k.wy(ys), mean=config.mean)


def _columns(samples: RelayedSamples) -> tuple[tuple, ...]:
    return samples.x, samples.y, samples.phi, samples.origin, samples.serial


def _relayed(samples: list[relay.Sample]) -> RelayedSamples:
    return RelayedSamples(
        x=tuple(s.x for s in samples),
        y=tuple(s.y for s in samples),
        phi=tuple(s.phi for s in samples),
        origin=tuple(s.origin for s in samples),
        serial=tuple(s.serial for s in samples),
    )


def _take_in(config: GPConfig, state: GPState, obs: Observation) -> GPState:
    """The robot's own readings and the samples relayed to it since its last step: those the posterior is
    still unsure of (variance above ``novelty`` of the prior's) join it and the outbox; own ones get serials."""
    readings = np.asarray(obs.samples, dtype=float)
    own = [relay.Sample(float(x), float(y), float(v), config.robot, -1) for x, y, v in readings]
    candidates = own + list(state.pending)
    if not candidates:
        return state
    points = np.array([(s.x, s.y) for s in candidates])
    variance = gp.variance_at(config.kernel, state.posterior, points)
    keep = variance > config.novelty * config.kernel.variance
    accepted, serial = [], state.serial
    for sample, novel in zip(candidates, keep.tolist()):
        if not novel:
            continue
        if sample.serial < 0:
            sample = replace(sample, serial=serial)
            serial += 1
        accepted.append(sample)
    if not accepted:
        return replace(state, pending=())
    posterior = gp.add(
        config.kernel,
        state.posterior,
        points[keep],
        np.array([s.phi for s in accepted]),
        mean=config.mean,
        noise=config.noise,
    )
    outbox = relay.queue(state.outbox, accepted, repeats=config.repeats) if config.per_message else state.outbox
    own_new = [s for s in accepted if s.origin == config.robot]
    return replace(
        state, posterior=posterior, outbox=outbox, pending=(), serial=serial, seen=relay.mark(state.seen, own_new)
    )


def _centroid(window: CellWindow, mu: np.ndarray, position: np.ndarray) -> np.ndarray:
    """The cell's centroid under the density max(mu, RHO_MIN), mu given on its window (by, bx)."""
    w = window.weights * np.maximum(mu, RHO_MIN)
    mass = float(w.sum())
    if mass <= 0.0:
        return position.copy()
    return np.array([float(w.sum(axis=0) @ window.x), float(w.sum(axis=1) @ window.y)]) / mass


def _ucb_point(window: CellWindow, ucb: np.ndarray, inside: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Where in the cell the upper confidence bound ``ucb`` (by, bx) is highest (the position, if nowhere)."""
    if not inside.any():
        return position.copy()
    r, c = np.unravel_index(int(np.argmax(np.where(inside, ucb, -np.inf))), ucb.shape)
    return np.array([window.x[c], window.y[r]])


def _sigma(config: GPConfig, post: gp.Posterior, window: CellWindow) -> np.ndarray:
    """The posterior standard deviation over the window (by, bx), from a subgrid every ``stride`` points
    (on the whole grid's lattice, so that neighbours and later steps use the same points)."""
    grid, stride = config.geometry.grid, config.stride
    rows = _coarse(window.iy, stride, grid.ys.size)
    cols = _coarse(window.ix, stride, grid.xs.size)
    ry, iy = np.unique(rows, return_inverse=True)
    rx, ix = np.unique(cols, return_inverse=True)
    v = gp.variance_on_grid(config.kernel, post, grid.xs[rx], grid.ys[ry])
    return np.sqrt(v)[np.ix_(iy, ix)]


def _coarse(span: slice, stride: int, size: int) -> np.ndarray:
    """For each grid index in ``span``, the subgrid index that stands for it."""
    index = np.arange(span.start, span.stop)
    return np.minimum((index // stride) * stride + stride // 2, size - 1)


ALGORITHM = GaussianProcess()
