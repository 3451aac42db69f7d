"""Jepsen-style checkers: a verdict (true, false or unknown) for each property of a run, with
counterexamples and statistics. They read a ``Trace`` (world/trace.py), built from an MCAP log or a
lockstep result. Liveness properties are judged in the fault-free tail: a run that ends before its
faults stop, or too soon after, gets "unknown" rather than a guess.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from protocol.flooding import Mode
from world.analysis.legacy_trace import Trace

TRUE, FALSE, UNKNOWN = "true", "false", "unknown"
MIN_TAIL_S = 5.0  # a fault-free tail shorter than this cannot show liveness
COST_RTOL = 1e-3  # relative increase of the true cost between samples tolerated (discretisation)
LYAPUNOV_RTOL = 1e-5  # measured: at most 2.4e-6 per tick from Euler steps (tests/test_lockstep.py)
MAX_EXAMPLES = 10


@dataclass
class Verdict:
    name: str
    property: str
    status: str
    detail: str
    counterexamples: list[dict] = field(default_factory=list)
    stats: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"name": self.name, "property": self.property, "status": self.status, "detail": self.detail,
                "counterexamples": self.counterexamples[:MAX_EXAMPLES], "stats": self.stats}


def _tail(trace: Trace) -> float:
    return trace.end_time - trace.fault_free_from


def _alive_at_end(trace: Trace) -> list[int]:
    dead = trace.dead_robots()
    if len(trace.alive):
        return [i for i in range(trace.n) if trace.alive[-1][i] and i not in dead]
    return [i for i in range(trace.n) if i not in dead]


def check_reach_cover(trace: Trace) -> Verdict:
    prop = "every robot reaches cover"
    robots = _alive_at_end(trace)
    last = {}
    for e in trace.events:
        if e["event"] == "mode" and e["data"].get("mode") == "cover":
            last[e["robot"]] = e["t"]
    if trace.scenario.run.algorithm != "robust":  # the baselines cover from the start
        return Verdict("reach-cover", prop, TRUE, "baseline algorithm: every robot covers from t = 0")
    missing = [i for i in robots if i not in last and not (len(trace.modes) and trace.modes[-1][i] == Mode.COVER)]
    stats = {"robots": len(robots), "latest_cover_s": max(last.values(), default=math.nan)}
    if not missing:
        return Verdict("reach-cover", prop, TRUE, f"all {len(robots)} live robots reached cover by "
                       f"t = {stats['latest_cover_s']:.2f} s", stats=stats)
    if _tail(trace) < MIN_TAIL_S:
        return Verdict("reach-cover", prop, UNKNOWN, f"{len(missing)} robots not in cover, but the fault-free "
                       f"tail is only {max(0.0, _tail(trace)):.1f} s", [{"robot": i} for i in missing], stats)
    return Verdict("reach-cover", prop, FALSE, f"{len(missing)} robots never reached cover in a "
                   f"{_tail(trace):.1f} s fault-free tail", [{"robot": i} for i in missing], stats)


def check_stopped_at_tour(trace: Trace) -> Verdict:
    prop = "when any robot computes its tour, every other robot is stopped"
    tours = [e for e in trace.events if e["event"] == "tour"]
    if not tours:
        return Verdict("stopped-at-tour", prop, UNKNOWN, "no tour was planned")
    bad = []
    checked = 0
    for e in tours:
        k = e["tick"]
        now = trace.positions.get(k) if isinstance(k, int) else None
        nxt = trace.positions.get(k + 1) if isinstance(k, int) else None
        if now is None or nxt is None:
            continue
        checked += 1
        moved = np.hypot(*(nxt - now).T)
        for j in range(trace.n):
            if j != e["robot"] and np.isfinite(moved[j]) and moved[j] > 1e-9:
                bad.append({"planner": e["robot"], "tick": k, "t": e["t"], "moving": j, "step": float(moved[j])})
    stats = {"tours": len(tours), "checked": checked}
    if bad:
        return Verdict("stopped-at-tour", prop, FALSE, f"{len(bad)} robots moved while a tour was planned",
                       bad, stats)
    if not checked:
        return Verdict("stopped-at-tour", prop, UNKNOWN, "no tour plan with positions around it", stats=stats)
    return Verdict("stopped-at-tour", prop, TRUE, f"all others still during each of {len(tours)} tour plans",
                   stats=stats)


def check_tours_cover_centres(trace: Trace) -> Verdict:
    prop = "every basis centre lies in some robot's tour"
    if trace.scenario.run.algorithm != "robust":
        return Verdict("tours-cover-centres", prop, UNKNOWN, "the baselines do not explore")
    toured: defaultdict[int, int] = defaultdict(int)
    for e in trace.events:
        if e["event"] == "tour":
            for c in e["data"].get("centres", []):
                toured[int(c)] += 1
    missing = sorted(trace.centre_ids - set(toured))
    stats = {"centres": trace.centres, "toured": len(set(toured) & trace.centre_ids),
             "toured_twice_or_more": sum(1 for c in toured.values() if c > 1)}
    if not toured:
        return Verdict("tours-cover-centres", prop, UNKNOWN, "no tour was planned", stats=stats)
    if missing:
        return Verdict("tours-cover-centres", prop, FALSE, f"{len(missing)} of {trace.centres} centres in no tour",
                       [{"centre": c} for c in missing], stats)
    return Verdict("tours-cover-centres", prop, TRUE, f"all {trace.centres} centres toured", stats=stats)


def _incarnations(rows: list[dict], key: str) -> list[list[dict]]:
    """Split a robot's messages where its numbering restarts (a restarted process)."""
    out: list[list[dict]] = [[]]
    last = -1
    for r in rows:
        seq = r.get(key)
        if isinstance(seq, int) and seq < last:
            out.append([])
        out[-1].append(r)
        last = seq if isinstance(seq, int) else last
    return out


def check_modes_forward(trace: Trace) -> Verdict:
    prop = "modes and tuple entries only move forward"
    bad = []
    by_robot: defaultdict[int, list[dict]] = defaultdict(list)
    for s in trace.states:
        by_robot[s["robot"]].append(s)
    for i, rows in by_robot.items():
        for life in _incarnations(rows, "seq"):
            modes = [r["mode"] for r in life]
            for k in range(1, len(modes)):
                if modes[k] < modes[k - 1]:
                    bad.append({"robot": i, "tick": life[k]["tick"], "from": modes[k - 1], "to": modes[k]})
    floods: defaultdict[int, list[dict]] = defaultdict(list)
    for f in sorted(trace.floods, key=lambda f: (f["robot"], f["t"])):  # in time: numbering restarts
        floods[f["robot"]].append(f)
    tuples = 0
    for i, rows in floods.items():
        for life in _incarnations(rows, "seq"):
            for k in range(1, len(life)):
                tuples += 1
                a, b = life[k - 1]["modes"], life[k]["modes"]
                back = [j for j in range(min(len(a), len(b))) if b[j] < a[j]]
                if back:
                    bad.append({"robot": i, "flood_seq": life[k]["seq"], "entries": back})
    stats = {"states": len(trace.states), "tuples": tuples}
    if bad:
        return Verdict("modes-forward", prop, FALSE, f"{len(bad)} backward steps", bad, stats)
    return Verdict("modes-forward", prop, TRUE, f"{len(trace.states)} modes and {tuples} tuples, none backward",
                   stats=stats)


def check_own_slot(trace: Trace) -> Verdict:
    prop = "each robot broadcasts only in its own TDMA slot, by true time"
    T, n = trace.period, trace.n
    allow = 3.0 * trace.scenario.clocks.jitter  # true send times ignore a reading's noise
    slot = T / n
    bad, dev = [], []
    for f in trace.floods:
        t = f["t"]
        ok = False
        for guess in (t, t - allow):
            k = math.floor(guess / T + 1e-9)
            if min(n - 1, max(0, math.floor((guess / T - k) * n + 1e-9))) == f["robot"]:
                ok = True
        start = math.floor(t / T) * T + f["robot"] * slot
        offsets = [t - (start + d * T) for d in (-1, 0, 1)]
        off = min(offsets, key=abs)
        dev.append(off)
        if not ok:
            bad.append({"robot": f["robot"], "seq": f["seq"], "t": t, "from_slot_start_s": off})
    stats = {"broadcasts": len(trace.floods), "out_of_slot": len(bad),
             "max_abs_offset_s": float(max(map(abs, dev), default=0.0)), "slot_s": slot}
    if not trace.floods:
        return Verdict("own-slot", prop, UNKNOWN, "no broadcasts", stats=stats)
    note = f" ({trace.latency_note})" if trace.latency_note else ""
    if bad:
        return Verdict("own-slot", prop, FALSE, f"{len(bad)} of {len(trace.floods)} broadcasts outside their slot"
                       + note, bad, stats)
    return Verdict("own-slot", prop, TRUE, f"all {len(trace.floods)} broadcasts in their slots" + note, stats=stats)


def latencies_from_events(events: list[dict]) -> tuple[float | None, dict[int, float], int]:
    """The flood latency, one definition for the checker and the figure: the true time the last robot
    entered explore, each robot's delay from then to its (first) tour plan, and how many robots explored.
    ``events`` hold robot, t (true time), event and data."""
    explore: dict[int, float] = {}
    tours: dict[int, float] = {}
    for e in events:
        if e["event"] == "mode" and (e.get("data") or {}).get("mode") == "explore":
            explore.setdefault(e["robot"], e["t"])
        elif e["event"] == "tour":
            tours.setdefault(e["robot"], e["t"])
    if not explore:
        return None, {}, 0
    last = max(explore.values())
    return last, {i: t - last for i, t in sorted(tours.items())}, len(explore)


def flood_latencies(trace: Trace) -> tuple[float | None, dict[int, float]]:
    """``latencies_from_events``, when every live robot explored and some planned a tour."""
    last, lat, explored = latencies_from_events(trace.events)
    if explored < trace.n - len(trace.dead_robots()) or not lat:
        return None, {}
    return last, lat


def check_flood_latency(trace: Trace) -> Verdict:
    prop = "every robot learns all-explore within n T of the last switch (flood latency against n T)"
    if trace.scenario.run.algorithm != "robust":
        return Verdict("flood-latency", prop, UNKNOWN, "the baselines do not flood a mode change")
    last, lat = flood_latencies(trace)
    limit = trace.n * trace.period + trace.dt  # a robot notices at its next control step
    if last is None:
        return Verdict("flood-latency", prop, UNKNOWN, "not every robot entered explore and planned a tour")
    values = np.array(list(lat.values()))
    stats = {"n_T_s": trace.n * trace.period, "max_s": float(values.max()), "mean_s": float(values.mean()),
             "latencies_s": {int(i): float(v) for i, v in lat.items()}, "last_explore_s": last}
    bad = [{"robot": i, "latency_s": v} for i, v in lat.items() if v > limit + 1e-9]
    if bad:
        return Verdict("flood-latency", prop, FALSE, f"{len(bad)} robots learnt after n T = "
                       f"{trace.n * trace.period:.2f} s (max {values.max():.2f} s)", bad, stats)
    return Verdict("flood-latency", prop, TRUE, f"max {values.max():.2f} s within n T = "
                   f"{trace.n * trace.period:.2f} s", stats=stats)


def _final(trace: Trace, values: np.ndarray) -> np.ndarray:
    robots = _alive_at_end(trace)
    return values[-1][robots] if len(values) else np.array([])


def check_consensus(trace: Trace) -> Verdict:
    prop = "parameter consensus: final spread, and bias against the optimal parameters"
    tol = trace.scenario.run.convergence.consensus_tol
    if not len(trace.consensus) or not math.isfinite(trace.consensus[-1]):
        return Verdict("consensus", prop, UNKNOWN, "no parameter samples")
    spread = float(trace.consensus[-1])
    bias = _final(trace, trace.param_error)
    stats = {"final_spread": spread, "tolerance": tol, "mean_abs_a_minus_a_opt": float(np.nanmean(bias))}
    if spread <= tol:
        return Verdict("consensus", prop, TRUE, f"final spread {spread:.4f} <= {tol}; mean |a_i - a| "
                       f"{stats['mean_abs_a_minus_a_opt']:.3f}", stats=stats)
    if _tail(trace) < MIN_TAIL_S:
        return Verdict("consensus", prop, UNKNOWN, f"spread {spread:.4f} > {tol}, but the fault-free tail is short",
                       stats=stats)
    return Verdict("consensus", prop, FALSE, f"final spread {spread:.4f} > {tol}", stats=stats)


def check_centroids(trace: Trace) -> Verdict:
    prop = "every robot converges to its estimated centroid"
    tol = trace.scenario.run.convergence.position_tol
    final = _final(trace, trace.centroid_error)
    if not len(final) or not np.isfinite(final).any():
        return Verdict("centroids", prop, UNKNOWN, "no centroid samples")
    worst = float(np.nanmax(final))
    stats = {"max_abs_p_minus_c_hat": worst, "tolerance": tol}
    if worst <= tol:
        return Verdict("centroids", prop, TRUE, f"max |p_i - C_hat_i| = {worst:.4f} <= {tol}", stats=stats)
    if _tail(trace) < MIN_TAIL_S:
        return Verdict("centroids", prop, UNKNOWN, f"max {worst:.4f} > {tol}, but the fault-free tail is short",
                       stats=stats)
    bad = [{"robot": int(i), "error": float(e)} for i, e in zip(_alive_at_end(trace), final) if e > tol]
    return Verdict("centroids", prop, FALSE, f"max |p_i - C_hat_i| = {worst:.4f} > {tol}", bad, stats)


def _rises_while_covering(trace: Trace, values: np.ndarray, rtol: float) -> tuple[int, list[dict], float]:
    """Relative rises of ``values`` (T,) between consecutive samples in the fault-free tail where every live
    robot covers and no robot came or went: (samples considered, rises above rtol, largest rise)."""
    rows = [k for k in range(len(trace.truth_t)) if trace.truth_t[k] >= trace.fault_free_from
            and trace.alive[k].any() and np.all(trace.modes[k][trace.alive[k]] == Mode.COVER)
            and math.isfinite(values[k])]
    bad, worst = [], 0.0
    for a, b in zip(rows, rows[1:]):
        if b != a + 1 or not np.array_equal(trace.alive[a], trace.alive[b]):
            continue
        rise = (values[b] - values[a]) / values[a]
        worst = max(worst, float(rise))
        if rise > rtol:
            bad.append({"t": float(trace.truth_t[b]), "relative_increase": float(rise)})
    return len(rows), bad, worst


def _monotone(name: str, prop: str, trace: Trace, values: np.ndarray | None, rtol: float) -> Verdict:
    if values is None or not len(values):
        return Verdict(name, prop, UNKNOWN, "no samples")
    count, bad, worst = _rises_while_covering(trace, values, rtol)
    stats = {"samples": count, "max_relative_increase": worst, "tolerance": rtol}
    if count < 2:
        return Verdict(name, prop, UNKNOWN, "fewer than two samples with every robot covering", stats=stats)
    if bad:
        return Verdict(name, prop, FALSE, f"{len(bad)} increases above {rtol:g}", bad, stats)
    return Verdict(name, prop, TRUE, f"{count} samples, largest relative rise {worst:.1e}", stats=stats)


def check_cost_monotone(trace: Trace) -> Verdict:
    return _monotone("cost-monotone", "the true cost does not increase once all robots cover (in the fault-free "
                     "tail)", trace, trace.cost, COST_RTOL)


def check_lyapunov(trace: Trace) -> Verdict:
    return _monotone("lyapunov", "the Lyapunov function (18), with H under K^T a, does not increase once all "
                     "robots cover", trace, trace.lyapunov, LYAPUNOV_RTOL)


def check_neighbours_only(trace: Trace) -> Verdict:
    prop = "only neighbours talked: no robot used a non-neighbour's message"
    bad = []
    for s in trace.states:
        told = trace.neighbours.get((s["robot"], s["tick"]))
        if told is None:
            continue
        extra = set(s["used"]) - set(told)
        if extra:
            bad.append({"robot": s["robot"], "tick": s["tick"], "used": sorted(extra)})
    stats = {"states": len(trace.states)}
    if not trace.states:
        return Verdict("neighbours-only", prop, UNKNOWN, "no states")
    if bad:
        return Verdict("neighbours-only", prop, FALSE, f"{len(bad)} steps used non-neighbours", bad, stats)
    return Verdict("neighbours-only", prop, TRUE, f"{len(trace.states)} steps, all within their neighbours",
                   stats=stats)


def check_bound(trace: Trace) -> Verdict:
    prop = "the parameter error stays within bound (17) at the end"
    if not len(trace.bound) or not math.isfinite(trace.bound[-1]):
        return Verdict("bound-17", prop, UNKNOWN, "no bound samples")
    bound = float(trace.bound[-1])
    errors = _final(trace, trace.param_error)
    worst = float(np.nanmax(errors)) if len(errors) else math.nan
    stats = {"bound": bound, "max_abs_a_minus_a_opt": worst}
    if worst <= bound:
        return Verdict("bound-17", prop, TRUE, f"max |a_i - a| = {worst:.3f} <= {bound:.3f}", stats=stats)
    return Verdict("bound-17", prop, FALSE, f"max |a_i - a| = {worst:.3f} > {bound:.3f}",
                   [{"robot": int(i), "error": float(e)} for i, e in zip(_alive_at_end(trace), errors)
                    if e > bound], stats)


CHECKS: dict[str, Callable[[Trace], Verdict]] = {
    "reach-cover": check_reach_cover, "stopped-at-tour": check_stopped_at_tour,
    "tours-cover-centres": check_tours_cover_centres, "modes-forward": check_modes_forward,
    "own-slot": check_own_slot, "flood-latency": check_flood_latency, "consensus": check_consensus,
    "centroids": check_centroids, "cost-monotone": check_cost_monotone, "lyapunov": check_lyapunov,
    "neighbours-only": check_neighbours_only,
    "bound-17": check_bound,
}


def check_trace(trace: Trace, *, only: list[str] | None = None) -> list[Verdict]:
    return [CHECKS[name](trace) for name in (only or list(CHECKS))]


def run_checks(run, *, only: list[str] | None = None) -> list[Verdict]:
    """Every property of a recorded run (a ``world.analysis.runlog.RunLog``)."""
    from world.analysis.legacy_trace import trace_from_log

    return check_trace(trace_from_log(run), only=only)


def exit_status(verdicts: list[Verdict]) -> int:
    """0 every property holds, 1 some property is false, 2 undecided (some unknown, none false)."""
    if any(v.status == FALSE for v in verdicts):
        return 1
    if any(v.status == UNKNOWN for v in verdicts):
        return 2
    return 0
