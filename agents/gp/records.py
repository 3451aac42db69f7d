"""The Gaussian-process baseline's state message (``rac.gp.State`` in the log): the common state fields, the
posterior mean's weights (so the world, Foxglove and the log tools can draw phi_hat) and the samples it
relays to its neighbours, as parallel columns (each sample named by the robot that took it and that
robot's serial number, so a receiver takes it once however many paths bring it)."""

from __future__ import annotations

from typing import Annotated, ClassVar

import msgspec
import numpy as np

from protocol.errors import WireError
from protocol.records import StateReport
from protocol.wire import F64, Finite, Limits, Magnitude, RobotId, Vec2

SAMPLES_MAX = 64  # samples in one message
WEIGHTS_MAX = 3600  # inducing points (60 per side)
Serial = Annotated[int, msgspec.Meta(ge=0, lt=2**40)]


class RelayedSamples(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Samples of phi as columns of one length: where (x, y), the reading, who took it and its serial."""

    x: tuple[Finite, ...] = ()
    y: tuple[Finite, ...] = ()
    phi: tuple[Finite, ...] = ()
    origin: tuple[RobotId, ...] = ()
    serial: tuple[Serial, ...] = ()

    def __len__(self) -> int:
        return len(self.x)

    def points(self) -> np.ndarray:
        """(k, 2)."""
        return np.column_stack([np.asarray(self.x, dtype=float), np.asarray(self.y, dtype=float)]).reshape(-1, 2)


class GPStateMsg(StateReport):
    """Robot -> its neighbours and the world, every control step."""

    SCHEMA: ClassVar[str] = "rac.gp.State"
    target: Vec2  # where it drives: the centroid, or while it explores, the cell's highest UCB
    weights: F64  # (M,) u = B^-1 b, whitened: phi_hat(q) = prior_mean + phi_z(q)^T u (agents.gp.kernel)
    samples: RelayedSamples  # at most SAMPLES_MAX, to be taken in by the neighbours
    held: Annotated[int, msgspec.Meta(ge=0)]  # samples in its posterior
    max_std: Magnitude = None  # exploring: the largest posterior standard deviation in its cell

    def check(self, limits: Limits) -> None:
        super().check(limits)
        limits.point(self.target, "state.target")
        if self.weights.size > WEIGHTS_MAX:
            raise WireError(f"state.weights: expected at most {WEIGHTS_MAX} weights, got {self.weights.size}")
        s = self.samples
        k = len(s.x)
        if not (len(s.y) == len(s.phi) == len(s.origin) == len(s.serial) == k) or k > SAMPLES_MAX:
            lengths = [len(c) for c in (s.x, s.y, s.phi, s.origin, s.serial)]
            raise WireError(f"state.samples: expected columns of one length up to {SAMPLES_MAX}, got {lengths}")
        if k:
            limits.points(s.points(), "state.samples")
            for origin in set(s.origin):
                limits.robot(origin, "state.samples.origin")
            if max(abs(v) for v in s.phi) > 1e6:
                raise WireError("state.samples.phi: expected readings of at most 1e6 in size")
