"""The figures of a sweep: P(valid) per property with Wilson intervals, the flood against n T, and the
figures of merit, drawn on figures of their own (no pyplot: nobody's backend is switched)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from scipy.stats import binom


def flood_miss_probability(p: float, n_periods: int, hops: int) -> float:
    """Independent loss p per broadcast: the chance a flood has not crossed ``hops`` hops after ``n_periods``
    periods, each period advancing it one hop when its broadcast gets through: P(Bin(k, 1 - p) < D)."""
    return float(binom.cdf(hops - 1, n_periods, 1 - p))


def sweep_figures(
    out: Path, name: str, rows: list[dict], summary: list[dict], keys: list[str], *, n_periods: int | None
) -> dict[str, Path]:
    """A heat map of P(valid) per property over two axes, or curves over one."""
    paths: dict[str, Path] = {}
    checks = sorted({k for s in summary for k in s if k.startswith("check:")})
    if not keys or not checks:
        return paths
    numeric = [k for k in keys if all(isinstance(s[k], (int, float)) and not isinstance(s[k], bool) for s in summary)]
    if len(keys) == 2:  # a heat map per property
        xs = sorted({s[keys[0]] for s in summary})
        ys = sorted({s[keys[1]] for s in summary})
        cols = 4
        rows_n = math.ceil(len(checks) / cols)
        fig = Figure(figsize=(3.4 * cols, 2.9 * rows_n), layout="constrained")
        axes = fig.subplots(rows_n, cols)
        for ax, c in zip(np.atleast_1d(axes).ravel(), checks):
            img = np.full((len(ys), len(xs)), np.nan)
            for s in summary:
                img[ys.index(s[keys[1]]), xs.index(s[keys[0]])] = s[c]["p"]
            im = ax.imshow(img, origin="lower", vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
            ax.set_xticks(range(len(xs)), [str(x) for x in xs], fontsize=7)
            ax.set_yticks(range(len(ys)), [str(y) for y in ys], fontsize=7)
            ax.set_title(c.removeprefix("check:"), fontsize=9)
        for ax in np.atleast_1d(axes).ravel()[len(checks) :]:
            ax.axis("off")
        fig.colorbar(im, ax=np.atleast_1d(axes).ravel().tolist(), shrink=0.6, label="P(valid)")
        fig.suptitle(f"{name}: P(valid) over {keys[0]} (x) and {keys[1]} (y)", fontsize=10)
        paths["heatmap"] = out / f"{name}_pvalid.png"
        fig.savefig(paths["heatmap"], dpi=100)
    elif len(numeric) == 1:  # one axis: P(valid) with intervals, the flood against n T, and the figures
        key = numeric[0]
        order = sorted(summary, key=lambda s: s[key])
        x = np.array([s[key] for s in order], dtype=float)
        fig = Figure(figsize=(18, 3.8), layout="constrained")
        a1, a2, a3, a4 = fig.subplots(1, 4)
        for c in checks:
            p = np.array([s[c]["p"] for s in order])
            if np.all(p == 1) or np.all(np.isnan(p)):
                continue
            a1.plot(x, p, marker="o", label=c.removeprefix("check:"))
            a1.fill_between(x, [s[c]["lo"] for s in order], [s[c]["hi"] for s in order], alpha=0.15)
        a1.set_title("properties that did not always hold", fontsize=9)
        a1.set_xlabel(key)
        a1.set_ylabel("P(valid), Wilson 95%")
        a1.set_ylim(-0.02, 1.02)
        if a1.lines:
            a1.legend(fontsize=7)
        flood = "check:flood-latency"
        if flood in order[0]:
            a2.plot(x, [1 - s[flood]["p"] for s in order], marker="o", label="measured P(flood misses n T)")
            a2.fill_between(x, [1 - s[flood]["hi"] for s in order], [1 - s[flood]["lo"] for s in order], alpha=0.15)
            hops = [r["diameter"] for r in rows if r.get("diameter")]
            if key == "faults.loss_rate" and n_periods is not None and hops:
                d = int(np.median(hops))
                gx = np.linspace(0.0, max(float(x.max()), 0.01), 100)
                a2.plot(
                    gx,
                    [flood_miss_probability(p, n_periods, d) for p in gx],
                    "k--",
                    label=f"analytic, independent loss: P(Bin({n_periods}, 1-p) < D = {d})",
                )
            a2.set_ylim(-0.02, 1.02)
            a2.set_xlabel(key)
            a2.set_ylabel("P(miss)")
            a2.legend(fontsize=7, loc="upper left")
            twin = a2.twinx()
            twin.plot(x, [s["max_flood_latency"] for s in order], color="tab:red", marker="s", lw=0.8)
            twin.set_ylabel("largest flood latency, mean of runs (s)", color="tab:red", fontsize=8)
            a2.set_title(f"the flood against the n T = {order[0].get('n_T')} s wait", fontsize=9)
        a3.plot(x, [s["cost_ratio_kmeans"] for s in order], marker="o")
        a3.set_xlabel(key)
        a3.set_ylabel("final cost / k-means optimum")
        a4.plot(x, [s["l2"] for s in order], marker="o")
        a4.set_xlabel(key)
        a4.set_ylabel("L2(phi_hat - phi)")
        fig.suptitle(name, fontsize=10)
        paths["curves"] = out / f"{name}_curves.png"
        fig.savefig(paths["curves"], dpi=100)
    return paths
