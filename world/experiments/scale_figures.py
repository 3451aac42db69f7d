"""The scale study's tables and figure, drawn on a figure of its own (no pyplot: nobody's backend is
switched): times against n per variant, where the time goes, cost and L2, the flood against n T, and the
consensus spread over time."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.ticker
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

STYLE = {"default": ("tab:blue", "-", "o"), "perimeter": ("tab:red", "--", "s"), "zeta": ("tab:green", ":", "^")}
SEGMENT_COLOURS = {
    "partition": "tab:gray",
    "flood": "tab:purple",
    "wait": "tab:orange",
    "tours": "tab:olive",
    "settle": "tab:cyan",
}


def _fmt(v: Any, digits: int = 1) -> str:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return "n/a" if not math.isfinite(v) else f"{v:.{digits}f}"
    return str(v)


def converge_cell(s: dict[str, Any]) -> str:
    """'145.5 s (2/2)', or what is known when some runs did not converge within the cap."""
    head = f"{s['converged']}/{s['runs']}"
    if s["converged"] == s["runs"]:
        return f"{_fmt(s['t_converge'])} s ({head})"
    guess = s["t_converge_extrapolated"]
    known = f"; those that did: {_fmt(s['t_converge'])} s" if s["converged"] else ""
    return (
        f"> {_fmt(s['duration'], 0)} s cap ({head}{known}); spread {_fmt(s['spread_end'], 3)}, "
        f"extrapolated {_fmt(guess, 0)} s"
    )


def tables(summary: list[dict[str, Any]]) -> str:
    variants = list(dict.fromkeys(s["variant"] for s in summary))
    by = {(s["variant"], s["n"]): s for s in summary}
    ns = sorted({s["n"] for s in summary})
    lines = [
        "## Time to converge",
        "",
        "| n | n T (s) | " + " | ".join(variants) + " |",
        "|---|---|" + "---|" * len(variants),
    ]
    for n in ns:
        cells = [converge_cell(by[(v, n)]) if (v, n) in by else "" for v in variants]
        nT = next(by[(v, n)]["n_T"] for v in variants if (v, n) in by)
        lines.append(f"| {n} | {_fmt(nT)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Where the time goes (means over seeds, simulated s)",
        "",
        "| variant | n | partition | flood | wait (n T) | tours | all cover at | settle | positions settled at "
        "| consensus reached at | converged at |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        lines.append(
            f"| {s['variant']} | {s['n']} | "
            + " | ".join(
                _fmt(s[k])
                for k in (
                    "partition",
                    "flood",
                    "wait",
                    "tours",
                    "t_all_cover",
                    "settle",
                    "t_positions",
                    "t_consensus",
                    "t_converge",
                )
            )
            + " |"
        )
    checks = sorted({k for s in summary for k in s if k.startswith("check:")})
    lines += [
        "",
        "## Quality, flood and verdicts (true/false/unknown counts over seeds)",
        "",
        "| variant | n | cost / k-means | L2 | flood latency max (s) | n T (s) | final spread | "
        + " | ".join(c.removeprefix("check:") for c in checks)
        + " | CPU per run (s) |",
        "|---|---|---|---|---|---|---|" + "---|" * len(checks) + "---|",
    ]
    for s in summary:
        lines.append(
            f"| {s['variant']} | {s['n']} | {_fmt(s['cost_ratio_kmeans'], 3)} | {_fmt(s['l2'], 4)} | "
            f"{_fmt(s['flood_latency_max'], 2)} | {_fmt(s['n_T'])} | {_fmt(s['spread_end'], 4)} | "
            + " | ".join(str(s.get(c, "")) for c in checks)
            + f" | {_fmt(s['cpu_s'], 0)} |"
        )
    return "\n".join(lines)


def _log_n(ax: Axes, ns: np.ndarray) -> None:
    """A log axis of n labelled at the team sizes of the study."""
    ax.set_xscale("log")
    ax.set_xticks(ns, [str(int(n)) for n in ns])
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())


def _series(summary: list[dict[str, Any]], variant: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    rows = sorted((s for s in summary if s["variant"] == variant), key=lambda s: s["n"])
    return np.array([s["n"] for s in rows], dtype=float), np.array([s[key] for s in rows], dtype=float)


def _times(ax: Axes, summary: list[dict[str, Any]], variants: list[str]) -> None:
    for v in variants:
        colour, line, marker = STYLE.get(v, ("black", "-", "x"))
        n, cover = _series(summary, v, "t_all_cover")
        ax.plot(n, cover, color=colour, ls=line, marker=marker, mfc="none", lw=0.8, label=f"{v}: all cover")
        rows = sorted((s for s in summary if s["variant"] == v), key=lambda s: s["n"])
        done = [s for s in rows if s["converged"] == s["runs"]]
        ax.plot(
            [s["n"] for s in done],
            [s["t_converge"] for s in done],
            color=colour,
            ls=line,
            marker=marker,
            label=f"{v}: converged",
        )
        open_ = [s for s in rows if s["converged"] < s["runs"]]
        if open_:
            ax.plot(
                [s["n"] for s in open_],
                [s["t_converge_extrapolated"] for s in open_],
                color=colour,
                ls="none",
                marker="*",
                ms=10,
                label=f"{v}: not by the cap (extrapolated)",
            )
            ax.plot([s["n"] for s in open_], [s["duration"] for s in open_], color=colour, ls="none", marker="_", ms=14)
    n = np.array(sorted({s["n"] for s in summary}), dtype=float)
    nT = [next(s["n_T"] for s in summary if s["n"] == k) for k in n]
    ax.plot(n, nT, "k:", lw=1, label="n T")
    _log_n(ax, n)
    ax.set_yscale("log")
    ax.set_xlabel("robots n")
    ax.set_ylabel("simulated s")
    ax.set_title("time to all-cover and to converge (bar: the cap)", fontsize=9)
    ax.legend(fontsize=6)


def _segments(ax: Axes, summary: list[dict[str, Any]], variants: list[str]) -> None:
    ns = sorted({s["n"] for s in summary})
    width = 0.8 / max(1, len(variants))
    by = {(s["variant"], s["n"]): s for s in summary}
    for k, v in enumerate(variants):
        x = np.arange(len(ns)) + (k - (len(variants) - 1) / 2) * width
        bottom = np.zeros(len(ns))
        for seg, colour in SEGMENT_COLOURS.items():
            h = np.array([by[(v, n)][seg] if (v, n) in by else 0.0 for n in ns], dtype=float)
            h = np.nan_to_num(h)
            ax.bar(
                x,
                h,
                width * 0.95,
                bottom=bottom,
                color=colour,
                label=seg if k == 0 else None,
                edgecolor="black" if v != "default" else None,
                lw=0.4,
            )
            bottom += h
        for xi, top in zip(x, bottom):
            ax.text(xi, top, v[0], ha="center", va="bottom", fontsize=6)
    ax.set_xticks(range(len(ns)), [str(n) for n in ns])
    ax.set_xlabel("robots n (bars: d = default, p = perimeter, z = zeta)")
    ax.set_ylabel("simulated s (to convergence or the cap)")
    ax.set_title("where the time goes: the critical path", fontsize=9)
    ax.legend(fontsize=6)


def _curves(ax: Axes, summary: list[dict[str, Any]], variants: list[str], key: str, label: str) -> None:
    for v in variants:
        colour, line, marker = STYLE.get(v, ("black", "-", "x"))
        n, y = _series(summary, v, key)
        ax.plot(n, y, color=colour, ls=line, marker=marker, label=v)
    _log_n(ax, np.array(sorted({s["n"] for s in summary}), dtype=float))
    ax.set_xlabel("robots n")
    ax.set_ylabel(label)
    ax.legend(fontsize=7)


def _flood(ax: Axes, rows: list[dict[str, Any]], summary: list[dict[str, Any]]) -> None:
    n = np.array([r["n"] for r in rows], dtype=float)
    ax.scatter(
        n, [r["flood_latency_max"] for r in rows], s=12, color="tab:purple", label="largest flood latency, each run"
    )
    ns = np.array(sorted({s["n"] for s in summary}), dtype=float)
    T = next(r["n_T"] / r["n"] for r in rows)
    ax.scatter(
        n,
        [r["hops"] * T for r in rows],
        s=18,
        marker="_",
        color="black",
        label="D T: hop diameter at the last switch, times T",
    )
    ax.plot(ns, ns * T, "k:", label="n T (the wait)")
    _log_n(ax, ns)
    ax.set_yscale("log")
    ax.set_xlabel("robots n")
    ax.set_ylabel("s")
    ax.set_title("flood latency against n T", fontsize=9)
    ax.legend(fontsize=6)


def _spread(ax: Axes, rows: list[dict[str, Any]]) -> None:
    ns = sorted({r["n"] for r in rows})
    colours = matplotlib.colormaps["viridis"]
    for r in rows:
        if r["seed"] != min(q["seed"] for q in rows):
            continue
        colour = colours(ns.index(r["n"]) / max(1, len(ns) - 1))
        _, line, _ = STYLE.get(r["variant"], ("black", "-", "x"))
        t, s = np.array(r["spread_t"]), np.array(r["spread"])
        keep = np.isfinite(s) & (s > 0)
        ax.plot(t[keep], s[keep], color=colour, ls=line, lw=0.9, label=f"n = {r['n']}, {r['variant']}")
    ax.set_yscale("log")
    ax.set_xlabel("simulated s")
    ax.set_ylabel("consensus spread max |a_i - a_j|")
    ax.set_title("consensus spread over time (first seed)", fontsize=9)
    ax.legend(fontsize=5, ncol=2)


def scale_figure(path: Path, rows: list[dict[str, Any]], summary: list[dict[str, Any]]) -> Path:
    variants = list(dict.fromkeys(s["variant"] for s in summary))
    fig = Figure(figsize=(16, 9), layout="constrained")
    (a1, a2, a3), (a4, a5, a6) = fig.subplots(2, 3)
    _times(a1, summary, variants)
    _segments(a2, summary, variants)
    _spread(a3, rows)
    _curves(a4, summary, variants, "cost_ratio_kmeans", "final cost / weighted k-means optimum")
    a4.set_title("cost against k-means", fontsize=9)
    _curves(a5, summary, variants, "l2", "L2(phi_hat - phi), mean over robots")
    a5.set_title("L2 of the learned function", fontsize=9)
    _flood(a6, rows, summary)
    fig.suptitle("How Algorithm 1 scales with n (lockstep, default scenario)", fontsize=11)
    fig.savefig(path, dpi=100)
    return path
