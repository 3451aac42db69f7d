"""``rac plot``: the figures of a recorded run, from its MCAP log alone.

Each figure is drawn from a :class:`world.analysis.runlog.RunLog`; a figure whose data the log lacks is skipped
with the reason, never guessed. The numbers behind the figures are pure functions of the log, in
``world.analysis.series``, so a notebook can use them without drawing anything.

Times: "true time" is the world's simulated time (tick * dt); "run time" of a recorder receive time
is (log_time - start) * speed-up, which includes the delivery latency of the message.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from agents.geometry import make_region
from world.analysis.decimate import by_travel, envelope
from world.analysis.figures import field_panels, trajectory_panels
from world.analysis.runlog import RunLog
from world.analysis.series import (
    clock_offsets,
    fault_periods,
    finite_max,
    flood_latency,
    link_losses,
    sender_losses,
)
from world.sim.topology import voronoi_graph

PHASE_COLOURS = {
    "partition": (0.55, 0.55, 0.55),
    "stopped": (0.99, 0.85, 0.55),
    "wait": (0.97, 0.72, 0.3),
    "tour": (0.93, 0.55, 0.1),
    "cover": (0.15, 0.7, 0.3),
}
DPI = 110


class Skip(Exception):
    """The log lacks what a figure needs; the message says what."""


@dataclass(frozen=True)
class Plotted:
    """One figure of ``plot_all``: where it went, or why it was skipped."""

    name: str
    path: Path | None
    skipped: str | None = None


# ----------------------------------------------------------------------------- figures


def _figure(figsize: tuple[float, float], ncols: int = 1) -> tuple[Figure, object]:
    """A figure of its own (no pyplot: nobody's interactive backend is touched) and its axes."""
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.subplots(1, ncols)


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    return path


def _region(run: RunLog):
    """Q from basis.json, else from the scenario (a log whose recorder had no run context has only that)."""
    if run.basis is not None:
        return make_region(np.asarray(run.basis.region))
    if run.scenario is not None:
        return make_region(np.asarray(run.scenario.region.vertices, dtype=float))
    raise Skip("no basis.json attachment and no scenario (the region)")


def _robot_for_fig3(run: RunLog, robot: int | None) -> int:
    """The robot whose final estimate Fig. 3 shows: ``robot``, else the first whose last state has one."""
    if robot is not None:
        if not run.has_estimate(robot):
            raise Skip(f"robot {robot} has no state message with an estimate of phi in the log")
        return robot
    have = next((i for i in range(run.n) if run.has_estimate(i)), None)
    if have is None:
        raise Skip("no robot state message with an estimate of phi in the log")
    return have


def plot_weighting(run: RunLog, path: Path, *, robot: int | None = None) -> Path:
    """Fig. 3: the true phi, the optimal reconstruction K^T a* and a robot's final phi_hat."""
    region = _region(run)
    panels = []
    for name, title in (("phi", "true phi"), ("phi_optimal", "optimal reconstruction K^T a")):
        grid = run.grid(name)
        if grid is not None:
            panels.append((title, grid))
    i = _robot_for_fig3(run, robot)
    phi_hat = run.phi_hat(i)
    if phi_hat is not None:
        panels.append((f"robot {i}'s final phi_hat", phi_hat))
    if not panels:
        raise Skip("no phi grid attachments and no robot estimate")
    return field_panels(path, panels, region, title=f"{run.run_id}: weighting functions (Fig. 3)")


def _filled(traj: np.ndarray) -> np.ndarray:
    """(T, n, 2) with each robot's gaps held at its last known position (and its start at its first)."""
    out = traj.copy()
    for i in range(out.shape[1]):
        known = np.flatnonzero(np.isfinite(out[:, i, 0]))
        if not known.size:
            continue
        index = np.maximum.accumulate(np.where(np.isfinite(out[:, i, 0]), np.arange(len(out)), 0))
        index = np.where(np.arange(len(out)) < known[0], known[0], index)
        out[:, i] = out[index, i]
    return out


def plot_trajectories(run: RunLog, path: Path) -> Path:
    """Fig. 4: trajectories from the observations, start circles, end crosses, the final Voronoi cells."""
    region = _region(run)
    tr = run.trajectories
    if not tr.tick.size:
        raise Skip("no observation messages in the log")
    traj = _filled(tr.positions)
    final = traj[-1]
    traj = traj[by_travel(traj)]  # the picture needs no more points than it has pixels
    alive = np.isfinite(final[:, 0])
    last_alive = run.truth_series.alive[-1] if run.truth_series.alive.size else None
    if last_alive is not None and last_alive.shape == alive.shape:
        alive &= last_alive
    centre = region.vertices.mean(axis=0)
    _neighbours, cells = voronoi_graph(region, np.where(np.isfinite(final), final, centre), alive)
    cells = [c for i, c in enumerate(cells) if alive[i]]
    basis = run.basis_functions
    return trajectory_panels(
        path,
        [(f"{run.run_id}: {tr.tick.size} ticks, t = {np.nanmax(tr.t):.1f} s", traj, cells)],
        region,
        centres=None if basis is None else basis.centres,
        title="trajectories (Fig. 4): start o, end x, final Voronoi cells",
    )


def plot_cost(run: RunLog, path: Path) -> Path:
    """H(t) under the true phi and under K^T a, against the clairvoyant (k-means) reference."""
    tr = run.truth_series
    if not tr.t.size:
        raise Skip("no ground-truth samples (/world/truth)")
    fig, ax = _figure((6.4, 3.8))
    ax.plot(tr.t, tr.cost, label="H (true phi)", color="C0")
    if np.isfinite(tr.cost_model).any():
        ax.plot(tr.t, tr.cost_model, label="H under K^T a_hat", color="C1", lw=0.9, ls="--")
    kmeans = run.kmeans_cost
    if kmeans is not None:
        ax.axhline(kmeans, color="k", lw=0.9, ls=":", label=f"k-means reference {kmeans:.4g}")
        last = tr.cost[np.isfinite(tr.cost)]
        if last.size:
            ax.set_title(f"final H = {last[-1] / kmeans:.3f} x the k-means reference", fontsize=10)
    else:
        ax.text(
            0.98,
            0.95,
            "no clairvoyant / k-means reference in the log",
            transform=ax.transAxes,
            ha="right",
            va="top",
            fontsize=9,
            color="0.3",
        )
    ax.set_xlabel("true time (s)")
    ax.set_ylabel("coverage cost H")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _positive(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return np.where(np.isfinite(a) & (a > 0), a, np.nan)


def plot_convergence(run: RunLog, path: Path) -> Path:
    """Consensus spread, max |p_i - C_hat_i| and max |a_hat_i - a| against bound (17), on a log scale."""
    tr = run.truth_series
    if not tr.t.size:
        raise Skip("no ground-truth samples (/world/truth)")
    alive = tr.alive if tr.alive.shape == tr.centroid_error.shape else np.ones_like(tr.centroid_error, bool)
    series = [
        ("consensus spread max |a_i - a_j|", tr.consensus, "C0", "-"),
        ("max |p_i - C_hat_i|", finite_max(np.where(alive, tr.centroid_error, np.nan), 1), "C1", "-"),
        ("max |a_hat_i - a|", finite_max(np.where(alive, tr.param_error, np.nan), 1), "C2", "-"),
        ("bound (17)", tr.bound, "k", "--"),
    ]
    fig, ax = _figure((6.4, 3.8))
    drawn = 0
    for label, values, colour, style in series:
        v = _positive(values)
        if np.isfinite(v).any():
            ax.plot(tr.t, v, label=label, color=colour, ls=style)
            drawn += 1
    if not drawn:
        raise Skip("the truth samples hold no positive consensus, centroid or parameter errors")
    ax.set_yscale("log")
    ax.set_xlabel("true time (s)")
    ax.legend(fontsize=8)
    ax.set_title("convergence against the bound (17)", fontsize=10)
    return _save(fig, path)


def plot_modes(run: RunLog, path: Path) -> Path:
    """A Gantt chart of each robot's phases, with fault periods shaded and lost messages as ticks."""
    rows = {i: run.phase_intervals(i) for i in range(run.n)}
    if not any(rows.values()):
        raise Skip("no robot state messages in the log")
    periods = fault_periods(run)
    table = run.fault_table
    n = run.n
    fig, ax = _figure((7.5, max(2.5, 0.28 * n + 1.4)))
    for i, intervals in rows.items():
        for start, end, phase in intervals:
            ax.barh(
                i,
                end - start,
                left=start,
                height=0.7,
                color=PHASE_COLOURS.get(phase, (0.3, 0.3, 0.9)),
                edgecolor="none",
            )
        for start, end, _what in periods.get(i, []):
            ax.barh(
                i,
                end - start,
                left=start,
                height=0.9,
                color=(0.85, 0.1, 0.1, 0.25),
                hatch="//",
                edgecolor=(0.7, 0.0, 0.0, 0.6),
                lw=0,
            )
        if len(table):
            lost = table.t[table.lost & (table.receiver == i)]
            ax.plot(lost, np.full(lost.shape, i - 0.42), "|", color="k", ms=3, mew=0.5)
    handles = [Patch(color=c, label=p) for p, c in PHASE_COLOURS.items()]
    handles.append(
        Patch(
            facecolor=(0.85, 0.1, 0.1, 0.25),
            edgecolor=(0.7, 0.0, 0.0, 0.6),
            hatch="//",
            label="fault (pause, crash, partition, dead)",
        )
    )
    note = "lost messages: ticks under the row" if len(table) else "no network fault records"
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), title=note, title_fontsize=7)
    ax.set_yticks(range(n))
    ax.set_yticklabels([f"robot {i}" for i in range(n)], fontsize=7 if n > 20 else 9)
    ax.invert_yaxis()
    ax.set_xlabel("true time (s)")
    ax.set_title("phases per robot", fontsize=10)
    return _save(fig, path)


def plot_flood_latency(run: RunLog, path: Path) -> Path:
    """The distribution of flood latencies (see ``flood_latencies``) against n T."""
    fl = flood_latency(run)
    if not fl.latencies:
        raise Skip("no robot entered explore and planned a tour in the log (no flood to measure)")
    values = np.array(list(fl.latencies.values()))
    fig, ax = _figure((6.4, 3.6))
    bins = int(np.clip(len(values) // 2, 5, 30))
    ax.hist(values, bins=bins, color="C0", alpha=0.8, label=f"{len(values)} robots")
    ax.plot(values, np.zeros_like(values), "|", color="k", ms=12)
    if np.isfinite(fl.n_T):
        ax.axvline(fl.n_T, color="C3", ls="--", label=f"n T = {fl.n_T:.2f} s")
    ax.set_xlabel("latency (s): tour planned - last robot entered explore")
    ax.set_ylabel("robots")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(f"flood latency (last robot entered explore at t = {fl.last_explore:.2f} s)", fontsize=10)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_clock_offsets(run: RunLog, path: Path) -> Path:
    """Each robot's clock against the recorder's, over time (from its state messages)."""
    if run.start_unix_ns is None:
        raise Skip("no /control/start message (the run's start time)")
    curves = {i: clock_offsets(run, i) for i in range(run.n)}
    curves = {i: c for i, c in curves.items() if c[0].size}
    if not curves:
        raise Skip("no robot state messages in the log")
    fig, ax = _figure((6.4, 3.8))
    cmap = matplotlib.colormaps["tab10" if len(curves) <= 10 else "viridis"]
    for k, (i, (t, offset)) in enumerate(curves.items()):
        colour = cmap(k % 10) if len(curves) <= 10 else cmap(k / max(1, len(curves) - 1))
        started = np.flatnonzero(t >= 0)  # before the start, robots have no run clock to stamp with
        started = started[envelope(offset[started])]
        ax.plot(
            t[started], 1e3 * offset[started], lw=0.8, color=colour, label=f"robot {i}" if len(curves) <= 10 else None
        )
    s = run.scenario
    if s is not None and s.clocks.offsets:
        for k, off in enumerate(s.clocks.offsets):
            ax.axhline(1e3 * off, color="0.4", lw=0.7, ls=":", label="configured offsets" if k == 0 else None)
    ax.set_xlabel("run time of the recorder's receive time (s)")
    ax.set_ylabel("publish time - receive time (ms)")
    ax.set_title("clock offset per robot (delivery latency included)", fontsize=10)
    if len(curves) <= 10 or (s is not None and s.clocks.offsets):
        ax.legend(fontsize=7, ncol=2)
    return _save(fig, path)


def plot_loss(run: RunLog, path: Path) -> Path:
    """Configured against measured loss per link (fault records), and loss per sender at the recorder."""
    links = link_losses(run)
    senders = sender_losses(run)
    if not links and not senders:
        raise Skip("no messages in the log")
    fig, axes = _figure((10.5 if links else 6.4, 3.8), 2 if links else 1)
    axes = np.atleast_1d(axes)
    if links:
        ax = axes[0]
        conf = np.array([link.configured for link in links])
        meas = np.array([link.measured for link in links])
        count = np.array([link.decisions for link in links])
        sd = np.sqrt(np.maximum(conf * (1 - conf), 0) / np.maximum(count, 1))
        ax.errorbar(
            conf,
            meas,
            yerr=2 * sd,
            fmt="o",
            ms=3,
            alpha=0.7,
            label="link, with 2 sd of a binomial (bursty loss spreads wider)",
        )
        top = max(0.05, float(np.nanmax(np.concatenate([conf, meas]))) * 1.15)
        ax.plot([0, top], [0, top], color="k", lw=0.8, ls=":")
        ax.set_xlim(-0.01, top)
        ax.set_ylim(-0.01, top)
        ax.set_xlabel("configured mean loss")
        ax.set_ylabel("measured loss (loss model only)")
        other = sum(sum(link.other_lost.values()) for link in links)
        ax.set_title(f"{len(links)} links; {other} more lost to partitions and collisions", fontsize=9)
        ax.legend(fontsize=7)
    ax = axes[-1]
    names = sorted(
        senders,
        key=lambda k: (
            not k.startswith("robot"),
            int(k.split()[1]) if k.startswith("robot") and k.split()[1].isdigit() else 0,
            k,
        ),
    )
    fraction = np.array([senders[k][0] / max(1, senders[k][0] + senders[k][1]) for k in names])
    ax.bar(range(len(names)), fraction, color="C1")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=90, fontsize=6 if len(names) > 20 else 8)
    ax.set_ylim(0, max(0.01, 1.15 * float(fraction.max(initial=0.0))))
    ax.set_ylabel("missing at the recorder (sequence gaps)")
    if not fraction.any():
        ax.text(0.5, 0.5, "no sequence gaps", transform=ax.transAxes, ha="center", va="center", color="0.3")
    if not links:
        ax.set_title(
            "no fault injection: configured loss = 0 on every link;\nmeasured: sequence gaps per sender", fontsize=9
        )
    else:
        ax.set_title("sequence gaps per sender, at the recorder", fontsize=9)
    return _save(fig, path)


FIGURES: dict[str, tuple[str, Callable[[RunLog, Path], Path]]] = {
    "fig3_weighting_functions": ("the paper's Fig. 3: phi, optimal reconstruction, a robot's phi_hat", plot_weighting),
    "fig4_trajectories": ("the paper's Fig. 4: trajectories and final cells", plot_trajectories),
    "cost": ("H(t) against the k-means reference", plot_cost),
    "convergence": ("consensus, centroid and parameter errors against bound (17)", plot_convergence),
    "modes": ("mode Gantt chart with fault periods", plot_modes),
    "flood_latency": ("flood latency distribution against n T", plot_flood_latency),
    "clock_offset": ("each robot's clock offset over time", plot_clock_offsets),
    "loss": ("configured against measured loss per link", plot_loss),
}


def plot_all(run: RunLog, out: str | Path, *, robot: int | None = None) -> list[Plotted]:
    """Every figure as ``out/<name>.png``; ``robot`` picks Fig. 3's estimate (default: the first)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done = []
    for name, (_what, draw) in FIGURES.items():
        path = out / f"{name}.png"
        try:
            if draw is plot_weighting:
                plot_weighting(run, path, robot=robot)
            else:
                draw(run, path)
        except Skip as why:
            done.append(Plotted(name, None, str(why)))
            continue
        done.append(Plotted(name, path))
    return done
