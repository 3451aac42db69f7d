"""A run's records as tidy pandas DataFrames, for notebooks: one row per observation of one thing, columns
named with their unit where they have one (docs/notebook.md lists them all).

Each frame is built from the compact columns a ``RunLog`` already holds (``world.analysis.tables``): the
log is read once, and a frame's columns are made from those arrays, never from the payloads again. Times:
``t_s`` is true (world) time in seconds since the run's start; ``stamp_s`` a robot's own clock;
``log_time_ns`` the recorder's receive time (Unix ns).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from protocol.wire import MODE_NAMES, PHASES

if TYPE_CHECKING:
    from world.analysis.runlog import RunLog

MODES = pd.CategoricalDtype(list(MODE_NAMES), ordered=True)
PHASE_NAMES = pd.CategoricalDtype(list(PHASES), ordered=True)


def _true_time(run: RunLog, tick: np.ndarray) -> np.ndarray:
    return tick * run.dt if run.dt is not None else np.full(tick.shape, np.nan)


def states(run: RunLog) -> pd.DataFrame:
    """One row per robot state message (S rows): robot, tick, t_s, seq, stamp_s, log_time_ns, mode,
    phase, x, y (m), centroid_x, centroid_y (C_hat_i), lam_max, lam_min (eigenvalues of Lambda_i),
    beta_norm (|Lambda_i^-1/2 beta_i|)."""
    s = run.state_table
    return pd.DataFrame(
        {
            "robot": s.robot,
            "tick": s.tick,
            "t_s": _true_time(run, s.tick),
            "seq": s.seq,
            "stamp_s": s.stamp,
            "log_time_ns": s.log_time,
            "mode": pd.Categorical.from_codes(s.mode.astype(np.int8), dtype=MODES),
            "phase": pd.Categorical.from_codes(s.phase.astype(np.int8), dtype=PHASE_NAMES),
            "x": s.position[:, 0],
            "y": s.position[:, 1],
            "centroid_x": s.centroid[:, 0],
            "centroid_y": s.centroid[:, 1],
            "lam_max": s.lam_max,
            "lam_min": s.lam_min,
            "beta_norm": s.beta_norm,
        }
    )


def commands(run: RunLog) -> pd.DataFrame:
    """One row per velocity command (C rows): robot, tick, t_s, seq, stamp_s, log_time_ns, vx, vy (m/s)."""
    c = run.command_table
    return pd.DataFrame(
        {
            "robot": c.robot,
            "tick": c.tick,
            "t_s": _true_time(run, c.tick),
            "seq": c.seq,
            "stamp_s": c.stamp,
            "log_time_ns": c.log_time,
            "vx": c.velocity[:, 0],
            "vy": c.velocity[:, 1],
        }
    )


def truth(run: RunLog) -> pd.DataFrame:
    """One row per ground-truth sample (T rows): t_s, cost (H under the true phi), cost_model (H under
    K^T a), lyapunov (eq 18), consensus (max |a_i - a_j|), bound (the right side of (17)), min_eig_sum,
    missed_ticks, converged. NaN where unknown."""
    tr = run.truth_series
    columns = ("cost", "cost_model", "lyapunov", "consensus", "bound", "min_eig_sum", "missed_ticks", "converged")
    return pd.DataFrame({"t_s": tr.t, **{name: getattr(tr, name) for name in columns}})


def robot_truth(run: RunLog) -> pd.DataFrame:
    """One row per robot per ground-truth sample (T * n rows): t_s, robot, alive, mode (-1 unknown as
    NaN), x, y, centroid_error (|p_i - C_hat_i|), param_error (|a_hat_i - a|), linf, l2 (of phi_hat_i -
    phi), linf_opt, l2_opt (of phi_hat_i - K^T a). NaN where unknown."""
    tr = run.truth_series
    samples, n = tr.alive.shape if tr.alive.ndim == 2 else (0, run.n)
    modes = tr.modes.reshape(-1)
    out: dict[str, Any] = {
        "t_s": np.repeat(tr.t, n),
        "robot": np.tile(np.arange(n), samples),
        "alive": tr.alive.reshape(-1),
        "mode": pd.Categorical.from_codes(np.where(modes < 0, -1, modes).astype(np.int8), dtype=MODES),
        "x": tr.positions[..., 0].reshape(-1),
        "y": tr.positions[..., 1].reshape(-1),
        "centroid_error": tr.centroid_error.reshape(-1),
        "param_error": tr.param_error.reshape(-1),
    }
    out |= {name: tr.errors[name].reshape(-1) for name in ("linf", "l2", "linf_opt", "l2_opt")}
    return pd.DataFrame(out)


_EVENT_FIELDS = (
    "tick", "mode", "phase", "wait_until", "key", "reason", "count", "startup_cpu_s", "run_cpu_s", "steps",
    "step_cpu_s", "step_median_ms", "step_p90_ms", "received", "sent", "peak_rss_mb",
)  # fmt: skip


def events(run: RunLog) -> pd.DataFrame:
    """One row per robot event (E rows): t_s (NaN for events without a tick), log_time_ns, robot, seq,
    stamp_s, kind (mode, phase, tour, rejected, runtime), and each kind's own fields (NaN or None where a
    kind has none): tick, mode, phase, wait_until (s, its clock), waypoints (a tour's count), key, reason,
    count (rejected), and the runtime figures (startup_cpu_s, run_cpu_s, steps, step_cpu_s,
    step_median_ms, step_p90_ms, received, sent, peak_rss_mb)."""
    rows = []
    for e in run.event_records:
        ev = e.event
        row = {"t_s": e.t, "log_time_ns": e.log_time, "robot": ev.robot, "seq": ev.seq, "stamp_s": ev.stamp}
        row["kind"] = type(ev).__struct_config__.tag
        row |= {name: getattr(ev, name, None) for name in _EVENT_FIELDS}
        waypoints = getattr(ev, "waypoints", None)
        row["waypoints"] = None if waypoints is None else len(waypoints)
        rows.append(row)
    columns = ["t_s", "log_time_ns", "robot", "seq", "stamp_s", "kind", *_EVENT_FIELDS, "waypoints"]
    return pd.DataFrame(rows, columns=columns)


def floods(run: RunLog) -> pd.DataFrame:
    """One row per Algorithm 2 broadcast (F rows): robot, seq, stamp_s, t_s (true send time), log_time_ns,
    round (the TDMA period it fell in, from t_s), least (the least mode of its tuple), explore and cover
    (how many entries are at least explore, and cover)."""
    f = run.flood_table
    period = run.scenario.control.tdma_period if run.scenario is not None else np.nan
    known = np.where(f.modes < 0, 2, f.modes)
    return pd.DataFrame(
        {
            "robot": f.robot,
            "seq": f.seq,
            "stamp_s": f.stamp,
            "t_s": f.t,
            "log_time_ns": f.log_time,
            "round": np.floor(f.t / period),
            "least": pd.Categorical.from_codes(known.min(axis=1, initial=2).astype(np.int8), dtype=MODES),
            "explore": (f.modes >= 1).sum(axis=1),
            "cover": (f.modes == 2).sum(axis=1),
        }
    )


def faults(run: RunLog) -> pd.DataFrame:
    """One row per fault decision (D rows): t_s, kind (the message's: flood, state), sender, receiver, seq,
    reason (deliver, delay, duplicate, loss, burst-loss, partition, collision), copies, lost."""
    f = run.fault_table
    return pd.DataFrame(
        {
            "t_s": f.t,
            "kind": pd.Categorical(f.kind),
            "sender": f.sender,
            "receiver": f.receiver,
            "seq": f.seq,
            "reason": pd.Categorical(f.reason),
            "copies": f.copies,
            "lost": f.lost,
        }
    )


# ----------------------------------------------------------------------------- results of many runs


def _document(source: str | Path | Mapping) -> Mapping:
    from protocol.wire import decode

    if isinstance(source, Mapping):
        return source
    return decode(dict[str, Any], Path(source).read_bytes())


def comparison(source: str | Path | Mapping) -> pd.DataFrame:
    """``rac compare``'s runs, one row each: algorithm, variant ("" for the paper's runs), seed, and every
    metric (cost_ratio, l2, l2_over_optimal, ...). ``source``: its metrics.json, or ``rac compare --json``'s
    document."""
    runs = _document(source)["runs"]
    return pd.DataFrame(
        [
            {"algorithm": r["algorithm"], "variant": r.get("variant", ""), "seed": r["seed"], **r["metrics"]}
            for r in runs
        ]
    )


def sweep(source: str | Path | Mapping) -> pd.DataFrame:
    """A sweep's or a study's runs, one row each, with its axes and checkers as columns. ``source``: its
    ``<name>.json``, or ``rac sweep --json``'s document."""
    return pd.DataFrame(list(_document(source)["runs"]))
