"""Figures in the style of the paper's Fig. 3 (weighting functions) and Fig. 4 (trajectories)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from agents.geometry import Cell, Region


def panels_figure(count: int, size: float) -> tuple[Figure, np.ndarray]:
    """A row of ``count`` square panels, on a figure of its own (no pyplot: no backend is switched)."""
    fig = Figure(figsize=(size * count, size), layout="constrained")
    return fig, np.atleast_1d(fig.subplots(1, count))


def _outline(ax: Axes, region: Region) -> None:
    v = np.vstack([region.vertices, region.vertices[:1]])
    ax.plot(v[:, 0], v[:, 1], color="black", lw=1)


def field_panels(path: Path, panels: Sequence[tuple[str, np.ndarray]], region: Region, *, title: str = "") -> Path:
    """Fig. 3: heat maps on a shared colour scale, one per (title, grid (Ny, Nx)) panel."""
    xmin, xmax, ymin, ymax = region.bounds
    vmax = max(float(np.nanmax(g)) for _, g in panels)
    vmin = min(0.0, min(float(np.nanmin(g)) for _, g in panels))
    fig, axes = panels_figure(len(panels), 3.6)
    image = None
    for ax, (name, grid) in zip(axes, panels):
        image = ax.imshow(
            grid,
            origin="lower",
            extent=(xmin, xmax, ymin, ymax),
            vmin=vmin,
            vmax=vmax,
            cmap="viridis",
            interpolation="nearest",
        )
        _outline(ax, region)
        ax.set_title(name, fontsize=10)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(image, ax=list(axes), shrink=0.8, label="phi")
    if title:
        fig.suptitle(title, fontsize=11)
    fig.savefig(path, dpi=110)
    return path


def trajectory_panels(
    path: Path,
    panels: Sequence[tuple[str, np.ndarray, Sequence[Cell]]],
    region: Region,
    *,
    centres: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Fig. 4: each robot's path (ticks, n, 2), start circles, end crosses, and the final Voronoi cells."""
    fig, axes = panels_figure(len(panels), 4.2)
    colours = matplotlib.colormaps["tab10"]
    for ax, (name, traj, cells) in zip(axes, panels):
        _outline(ax, region)
        for cell in cells:
            if not cell.is_empty:
                v = np.vstack([cell.vertices, cell.vertices[:1]])
                ax.plot(v[:, 0], v[:, 1], color="0.75", lw=0.7)
        if centres is not None:
            ax.scatter(centres[:, 0], centres[:, 1], s=3, color="0.6", zorder=1)
        for i in range(traj.shape[1]):
            c = colours(i % 10)
            ax.plot(traj[:, i, 0], traj[:, i, 1], color=c, lw=0.9)
            ax.plot(*traj[0, i], "o", mfc="none", mec=c, ms=7)
            ax.plot(*traj[-1, i], "x", color=c, ms=7, mew=1.8)
        ax.set_title(name, fontsize=10)
        ax.set_aspect("equal")
        xmin, xmax, ymin, ymax = region.bounds
        pad = 0.03 * (xmax - xmin)
        ax.set_xlim(xmin - pad, xmax + pad)
        ax.set_ylim(ymin - pad, ymax + pad)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.savefig(path, dpi=110)
    return path


def spectrum_plot(path: Path, series: Sequence[tuple[str, np.ndarray]], *, title: str = "") -> Path:
    """Sorted eigenvalues (m,) of sum_i Lambda_i, one line per (label, eigenvalues), on a log scale: bound
    (17) divides by the smallest, so a long tail of weak directions makes the bound large."""
    fig = Figure(figsize=(6.4, 4.0), layout="constrained")
    ax = fig.subplots()
    for label, values in series:
        v = np.sort(np.asarray(values, dtype=float))[::-1]
        (line,) = ax.semilogy(
            np.arange(1, len(v) + 1), np.maximum(v, 1e-300), lw=1.4, label=f"{label}: min {v[-1]:.2g}, max {v[0]:.2g}"
        )
        ax.plot([len(v)], [max(v[-1], 1e-300)], "o", color=line.get_color())
    ax.set_xlabel("eigenvalue rank")
    ax.set_ylabel("eigenvalue of sum_i Lambda_i")
    ax.set_title(title or "the spectrum behind bound (17): it divides by the smallest eigenvalue", fontsize=10)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    return path
