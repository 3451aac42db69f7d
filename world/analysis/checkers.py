"""Jepsen-style checkers: a verdict (true, false, unknown; not applicable where the run's algorithm does not
claim it) for each property of a run, with counterexamples and statistics, from a ``RunLog`` of either
runtime. Liveness is judged in the fault-free tail: a run that ends before its faults stop, or too soon
after, gets "unknown" rather than a guess.
Times are true seconds: an event's is its observation's tick times dt; a broadcast's is its stamp mapped
back through the scenario's clock model for its sender (reading noise aside).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from agents.algorithm import PROPERTIES
from agents.geometry import make_geometry
from protocol.faults import network_fault_end
from protocol.flooding import Mode
from protocol.lifecycle import ExitStatus
from protocol.records import ModeEvent, TourEvent
from world.analysis.runlog import RunLog
from world.sim.bound import largest_param_error

TRUE, FALSE, UNKNOWN, NOT_APPLICABLE = "true", "false", "unknown", "not applicable"
MIN_TAIL_S = 5.0  # a fault-free tail shorter than this cannot show liveness
COST_RTOL = 1e-3  # relative increase of the true cost between samples tolerated (discretisation)
LYAPUNOV_RTOL = 1e-5  # measured: at most 2.4e-6 per tick from Euler steps (tests/world/sim/test_lockstep.py)
MAX_EXAMPLES = 10
LATENCY_NOTE = "broadcast true times from each stamp through the scenario's clock model"


@dataclass
class Verdict:
    name: str
    property: str
    status: str
    detail: str
    counterexamples: list[dict] = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    kind: str = "property"  # property: the paper or the runtime promises it; observation: worth seeing, no promise

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "kind": self.kind,
            "property": self.property,
            "status": self.status,
            "detail": self.detail,
            "counterexamples": self.counterexamples[:MAX_EXAMPLES],
            "stats": self.stats,
        }


# ----------------------------------------------------------------------------- what the checks share


def fault_free_from(run: RunLog) -> float:
    """Start of the fault-free tail: no network fault and no process fault acts after it."""
    faults = run.scenario.faults
    end = network_fault_end(faults)
    for f in faults.processes:
        end = max(end, f.at + f.duration)
    return end


def dead_robots(run: RunLog) -> set[int]:
    """Robots crashed and never restarted."""
    dead: set[int] = set()
    for f in sorted(run.process_faults, key=lambda f: f.t):
        if f.kind == "crash":
            dead.add(f.robot)
        elif f.kind == "restart":
            dead.discard(f.robot)
    return dead


def _tail(run: RunLog) -> float:
    return run.end_time - fault_free_from(run)


def _alive_at_end(run: RunLog) -> list[int]:
    dead = dead_robots(run)
    alive = run.truth_series.alive
    if len(alive):
        return [i for i in range(run.n) if alive[-1][i] and i not in dead]
    return [i for i in range(run.n) if i not in dead]


def tour_centres(run: RunLog) -> set[int]:
    """The basis centres a tour can visit: those inside Q."""
    g = make_geometry(run.scenario)
    return {int(i) for i in np.flatnonzero(g.region.contains(g.basis.centres, tol=1e-9))}


def _covers_from_start(run: RunLog) -> bool:
    """Every robot's first state is in cover (an algorithm that does not explore first)."""
    phases = [run.initial_phase(i) for i in range(run.n)]
    return bool(phases) and all(p == "cover" for p in phases)


# ----------------------------------------------------------------------------- the checks


def check_reach_cover(run: RunLog) -> Verdict:
    prop = "every robot reaches cover"
    robots = _alive_at_end(run)
    if _covers_from_start(run):  # the baselines cover from the start
        return Verdict("reach-cover", prop, TRUE, "every robot covers from t = 0 (its first state)")
    last = {e.event.robot: e.t for e in run.event_records if isinstance(e.event, ModeEvent) and e.event.mode == "cover"}
    modes = run.truth_series.modes
    missing = [i for i in robots if i not in last and not (len(modes) and modes[-1][i] == Mode.COVER)]
    stats = {"robots": len(robots), "latest_cover_s": max(last.values(), default=math.nan)}
    if not missing:
        said = f"all {len(robots)} live robots reached cover by t = {stats['latest_cover_s']:.2f} s"
        return Verdict("reach-cover", prop, TRUE, said, stats=stats)
    examples = [{"robot": i} for i in missing]
    if _tail(run) < MIN_TAIL_S:
        said = f"{len(missing)} robots not in cover, but the fault-free tail is only {max(0.0, _tail(run)):.1f} s"
        return Verdict("reach-cover", prop, UNKNOWN, said, examples, stats)
    said = f"{len(missing)} robots never reached cover in a {_tail(run):.1f} s fault-free tail"
    return Verdict("reach-cover", prop, FALSE, said, examples, stats)


def check_stopped_at_tour(run: RunLog) -> Verdict:
    prop = "when any robot computes its tour, every other robot is stopped"
    tours = [e for e in run.event_records if isinstance(e.event, TourEvent)]
    if not tours:
        return Verdict("stopped-at-tour", prop, UNKNOWN, "no tour was planned")
    traj = run.trajectories
    row = {int(k): j for j, k in enumerate(traj.tick)}
    bad, checked = [], 0
    for e in tours:
        k = e.event.tick
        if k not in row or k + 1 not in row:
            continue
        checked += 1
        moved = np.hypot(*(traj.positions[row[k + 1]] - traj.positions[row[k]]).T)
        for j in range(run.n):
            if j != e.event.robot and np.isfinite(moved[j]) and moved[j] > 1e-9:
                bad.append({"planner": e.event.robot, "tick": k, "t": e.t, "moving": j, "step": float(moved[j])})
    stats = {"tours": len(tours), "checked": checked}
    if bad:
        return Verdict("stopped-at-tour", prop, FALSE, f"{len(bad)} robots moved while a tour was planned", bad, stats)
    if not checked:
        return Verdict("stopped-at-tour", prop, UNKNOWN, "no tour plan with positions around it", stats=stats)
    return Verdict(
        "stopped-at-tour", prop, TRUE, f"all others still during each of {len(tours)} tour plans", stats=stats
    )


def check_tours_cover_centres(run: RunLog) -> Verdict:
    prop = "every basis centre lies in some robot's tour"
    toured: defaultdict[int, int] = defaultdict(int)
    for e in run.event_records:
        if isinstance(e.event, TourEvent):
            for c in e.event.centres:
                toured[int(c)] += 1
    centres = tour_centres(run)
    missing = sorted(centres - set(toured))
    stats = {
        "centres": len(centres),
        "toured": len(set(toured) & centres),
        "toured_twice_or_more": sum(1 for c in toured.values() if c > 1),
    }
    if not toured:
        return Verdict("tours-cover-centres", prop, UNKNOWN, "no tour was planned", stats=stats)
    if missing:
        said, examples = f"{len(missing)} of {len(centres)} centres in no tour", [{"centre": c} for c in missing]
        return Verdict("tours-cover-centres", prop, FALSE, said, examples, stats)
    return Verdict("tours-cover-centres", prop, TRUE, f"all {len(centres)} centres toured", stats=stats)


def _lives(seq: np.ndarray) -> np.ndarray:
    """Incarnation number of each row of one sender's messages (seq (k,) in log order): a restarted
    process numbers from zero again."""
    return np.concatenate([[0], np.cumsum(np.diff(seq) < 0)]) if seq.size else np.zeros(0, dtype=int)


def check_modes_forward(run: RunLog) -> Verdict:
    prop = "modes and tuple entries only move forward"
    bad = []
    s = run.state_table
    for i in range(run.n):
        on = s.of(i)
        modes, seq, tick = s.mode[on].astype(int), s.seq[on], s.tick[on]
        order = np.lexsort((seq, _lives(seq)))
        modes, seq, tick, lives = modes[order], seq[order], tick[order], _lives(seq)[order]
        back = np.flatnonzero((np.diff(modes) < 0) & (np.diff(lives) == 0)) + 1
        bad += [{"robot": i, "tick": int(tick[k]), "from": int(modes[k - 1]), "to": int(modes[k])} for k in back]
    f = run.flood_table
    tuples = 0
    for i in range(run.n):
        on = np.flatnonzero(f.robot == i)
        on = on[np.argsort(f.t[on], kind="stable")]  # in time: numbering restarts
        seq = f.seq[on]
        lives = _lives(seq)
        for a, b in zip(range(len(on) - 1), range(1, len(on))):
            if lives[a] != lives[b]:
                continue
            tuples += 1
            back = np.flatnonzero(f.modes[on[b]] < f.modes[on[a]])
            if back.size:
                bad.append({"robot": i, "flood_seq": int(seq[b]), "entries": back.tolist()})
    stats = {"states": int(s.robot.size), "tuples": tuples}
    if bad:
        return Verdict("modes-forward", prop, FALSE, f"{len(bad)} backward steps", bad, stats)
    return Verdict("modes-forward", prop, TRUE, f"{s.robot.size} modes and {tuples} tuples, none backward", stats=stats)


def check_own_slot(run: RunLog) -> Verdict:
    prop = "each robot broadcasts only in its own TDMA slot, by true time"
    T, n = run.scenario.control.tdma_period, run.n
    allow = 3.0 * run.scenario.clocks.jitter  # true send times ignore a reading's noise
    slot = T / n
    f = run.flood_table
    bad, dev = [], []
    for robot, seq, t in zip(f.robot.tolist(), f.seq.tolist(), f.t.tolist()):
        ok = False
        for guess in (t, t - allow):
            k = math.floor(guess / T + 1e-9)
            if min(n - 1, max(0, math.floor((guess / T - k) * n + 1e-9))) == robot:
                ok = True
        start = math.floor(t / T) * T + robot * slot
        off = min((t - (start + d * T) for d in (-1, 0, 1)), key=abs)
        dev.append(off)
        if not ok:
            bad.append({"robot": robot, "seq": seq, "t": t, "from_slot_start_s": off})
    count = int(f.robot.size)
    stats = {
        "broadcasts": count,
        "out_of_slot": len(bad),
        "max_abs_offset_s": float(max(map(abs, dev), default=0.0)),
        "slot_s": slot,
    }
    if not count:
        return Verdict("own-slot", prop, UNKNOWN, "no broadcasts", stats=stats)
    if bad:
        return Verdict(
            "own-slot", prop, FALSE, f"{len(bad)} of {count} broadcasts outside their slot ({LATENCY_NOTE})", bad, stats
        )
    return Verdict("own-slot", prop, TRUE, f"all {count} broadcasts in their slots ({LATENCY_NOTE})", stats=stats)


def flood_latencies(run: RunLog) -> tuple[float | None, dict[int, float], int]:
    """The flood latency, one definition for the checker and the figures: the true time the last robot
    entered explore, each robot's delay from then to its (first) tour plan, and how many robots explored."""
    explore: dict[int, float] = {}
    tours: dict[int, float] = {}
    for e in run.event_records:
        if isinstance(e.event, ModeEvent) and e.event.mode == "explore":
            explore.setdefault(e.event.robot, e.t)
        elif isinstance(e.event, TourEvent):
            tours.setdefault(e.event.robot, e.t)
    if not explore:
        return None, {}, 0
    last = max(explore.values())
    return last, {i: t - last for i, t in sorted(tours.items())}, len(explore)


def check_flood_latency(run: RunLog) -> Verdict:
    prop = "every robot learns all-explore within n T of the last switch (flood latency against n T)"
    last, lat, explored = flood_latencies(run)
    n_T = run.n * run.scenario.control.tdma_period
    limit = n_T + run.scenario.run.dt  # a robot notices at its next control step
    if last is None or explored < run.n - len(dead_robots(run)) or not lat:
        return Verdict("flood-latency", prop, UNKNOWN, "not every robot entered explore and planned a tour")
    values = np.array(list(lat.values()))
    stats = {
        "n_T_s": n_T,
        "max_s": float(values.max()),
        "mean_s": float(values.mean()),
        "latencies_s": {int(i): float(v) for i, v in lat.items()},
        "last_explore_s": last,
    }
    bad = [{"robot": i, "latency_s": v} for i, v in lat.items() if v > limit + 1e-9]
    if bad:
        return Verdict(
            "flood-latency",
            prop,
            FALSE,
            f"{len(bad)} robots learnt after n T = {n_T:.2f} s (max {values.max():.2f} s)",
            bad,
            stats,
        )
    return Verdict("flood-latency", prop, TRUE, f"max {values.max():.2f} s within n T = {n_T:.2f} s", stats=stats)


def _final(run: RunLog, values: np.ndarray) -> np.ndarray:
    robots = _alive_at_end(run)
    return values[-1][robots] if len(values) else np.array([])


def check_consensus(run: RunLog) -> Verdict:
    prop = "parameter consensus: final spread, and bias against the optimal parameters"
    tol = run.scenario.run.convergence.consensus_tol
    spreads = run.truth_series.consensus
    if not len(spreads) or not math.isfinite(spreads[-1]):
        return Verdict("consensus", prop, UNKNOWN, "no parameter samples (or a non-finite spread)")
    spread = float(spreads[-1])
    bias = _final(run, run.truth_series.param_error)
    finite = bias[np.isfinite(bias)]
    stats = {
        "final_spread": spread,
        "tolerance": tol,
        "mean_abs_a_minus_a_opt": float(finite.mean()) if finite.size else math.nan,
    }
    if spread <= tol:
        said = f"final spread {spread:.4f} <= {tol}; mean |a_i - a| {stats['mean_abs_a_minus_a_opt']:.3f}"
        return Verdict("consensus", prop, TRUE, said, stats=stats)
    if _tail(run) < MIN_TAIL_S:
        return Verdict(
            "consensus", prop, UNKNOWN, f"spread {spread:.4f} > {tol}, but the fault-free tail is short", stats=stats
        )
    return Verdict("consensus", prop, FALSE, f"final spread {spread:.4f} > {tol}", stats=stats)


def check_centroids(run: RunLog) -> Verdict:
    prop = "every robot converges to its estimated centroid"
    tol = run.scenario.run.convergence.position_tol
    final = _final(run, run.truth_series.centroid_error)
    if not len(final) or not np.isfinite(final).all():
        return Verdict("centroids", prop, UNKNOWN, "no centroid samples for every live robot")
    worst = float(final.max())
    stats = {"max_abs_p_minus_c_hat": worst, "tolerance": tol}
    if worst <= tol:
        return Verdict("centroids", prop, TRUE, f"max |p_i - C_hat_i| = {worst:.4f} <= {tol}", stats=stats)
    if _tail(run) < MIN_TAIL_S:
        return Verdict(
            "centroids", prop, UNKNOWN, f"max {worst:.4f} > {tol}, but the fault-free tail is short", stats=stats
        )
    bad = [{"robot": int(i), "error": float(e)} for i, e in zip(_alive_at_end(run), final) if e > tol]
    return Verdict("centroids", prop, FALSE, f"max |p_i - C_hat_i| = {worst:.4f} > {tol}", bad, stats)


def _rises_while_covering(run: RunLog, values: np.ndarray, rtol: float) -> tuple[int, list[dict], float]:
    """Relative rises of ``values`` (T,) between consecutive samples in the fault-free tail where every live
    robot covers and no robot came or went: (samples considered, rises above rtol, largest rise)."""
    tr, start = run.truth_series, fault_free_from(run)
    rows = [
        k
        for k in range(len(tr.t))
        if tr.t[k] >= start
        and tr.alive[k].any()
        and np.all(tr.modes[k][tr.alive[k]] == Mode.COVER)
        and math.isfinite(values[k])
    ]
    bad, worst = [], 0.0
    for a, b in zip(rows, rows[1:]):
        if b != a + 1 or not np.array_equal(tr.alive[a], tr.alive[b]):
            continue
        rise = (values[b] - values[a]) / values[a]
        worst = max(worst, float(rise))
        if rise > rtol:
            bad.append({"t": float(tr.t[b]), "relative_increase": float(rise)})
    return len(rows), bad, worst


def _monotone(name: str, prop: str, run: RunLog, values: np.ndarray, rtol: float) -> Verdict:
    if not len(values):
        return Verdict(name, prop, UNKNOWN, "no samples")
    count, bad, worst = _rises_while_covering(run, values, rtol)
    stats = {"samples": count, "max_relative_increase": worst, "tolerance": rtol}
    if count < 2:
        return Verdict(name, prop, UNKNOWN, "fewer than two samples with every robot covering", stats=stats)
    if bad:
        return Verdict(name, prop, FALSE, f"{len(bad)} increases above {rtol:g}", bad, stats)
    return Verdict(name, prop, TRUE, f"{count} samples, largest relative rise {worst:.1e}", stats=stats)


def check_cost_monotone(run: RunLog) -> Verdict:
    """An observation, not a property: the paper promises V (eq 18) non-increasing, with H under K^T a
    (``lyapunov``), not the true cost under phi. As the robots settle on centroids of their phi_hat, not of
    phi, the true cost may rise by a few 1e-3 in a run that converges as Theorem 1 says. It is reported,
    with its rises, and never fails ``rac check``."""
    verdict = _monotone(
        "cost-monotone",
        "the true cost does not increase once all robots cover (in the fault-free tail)",
        run,
        run.truth_series.cost,
        COST_RTOL,
    )
    return replace(verdict, kind="observation")


def check_lyapunov(run: RunLog) -> Verdict:
    return _monotone(
        "lyapunov",
        "the Lyapunov function (18), with H under K^T a, does not increase once all robots cover",
        run,
        run.truth_series.lyapunov,
        LYAPUNOV_RTOL,
    )


def check_neighbours_only(run: RunLog) -> Verdict:
    prop = "only neighbours talked: no robot used a non-neighbour's message"
    c = run.neighbour_check
    stats = {"states": c.checked}
    if not c.checked:
        return Verdict("neighbours-only", prop, UNKNOWN, "no states with their observations")
    if c.count:
        return Verdict("neighbours-only", prop, FALSE, f"{c.count} steps used non-neighbours", c.violations, stats)
    return Verdict("neighbours-only", prop, TRUE, f"{c.checked} steps, all within their neighbours", stats=stats)


def check_bound(run: RunLog) -> Verdict:
    prop = "the parameter error stays within bound (17) at the end"
    bounds = run.truth_series.bound
    if not len(bounds) or not math.isfinite(bounds[-1]):
        return Verdict("bound-17", prop, UNKNOWN, "no bound samples")
    bound = float(bounds[-1])
    errors = _final(run, run.truth_series.param_error)
    if not errors.size or not np.isfinite(errors).all():
        return Verdict("bound-17", prop, UNKNOWN, "no parameter error for every live robot")
    worst = float(errors.max())
    e = run.scenario.estimator
    largest = None if run.basis is None else largest_param_error(run.basis.a_optimal, a_min=e.a_min, a_max=e.a_max)
    vacuous = None if largest is None else bound >= largest
    stats = {"bound": bound, "max_abs_a_minus_a_opt": worst, "largest_possible": largest, "vacuous": vacuous}
    if worst <= bound:
        if largest is None:
            note = " (whether it is vacuous is unknown: the log has no basis.json)"
        elif vacuous:
            note = f" (vacuous: the bound is above {largest:.3f}, the largest error any a_hat in the box can have)"
        else:
            note = ""
        return Verdict("bound-17", prop, TRUE, f"max |a_i - a| = {worst:.3f} <= {bound:.3f}{note}", stats=stats)
    examples = [{"robot": int(i), "error": float(e)} for i, e in zip(_alive_at_end(run), errors) if e > bound]
    return Verdict("bound-17", prop, FALSE, f"max |a_i - a| = {worst:.3f} > {bound:.3f}", examples, stats)


CHECKS: dict[str, Callable[[RunLog], Verdict]] = {
    "reach-cover": check_reach_cover,
    "stopped-at-tour": check_stopped_at_tour,
    "tours-cover-centres": check_tours_cover_centres,
    "modes-forward": check_modes_forward,
    "own-slot": check_own_slot,
    "flood-latency": check_flood_latency,
    "consensus": check_consensus,
    "centroids": check_centroids,
    "cost-monotone": check_cost_monotone,
    "lyapunov": check_lyapunov,
    "neighbours-only": check_neighbours_only,
    "bound-17": check_bound,
}


LIVENESS = ("reach-cover", "tours-cover-centres", "consensus", "centroids", "bound-17")  # what the end shows


def cut_short(run: RunLog) -> str | None:
    """Why the log does not show its run's end, or None: a cut file, or a run stopped before it ended."""
    if run.damage.truncated:
        return f"the log is cut at t = {run.end_time:.2f} s"
    final = run.final_status
    if final is None:
        return "the log has no final status (the run was stopped, or its world died)"
    if final.status == "failed" or final.reason == "stopped":
        return f"the run was stopped at t = {final.t:.2f} s ({final.reason})"
    return None


def run_checks(run: RunLog, *, only: list[str] | None = None) -> list[Verdict]:
    """Every property of a run (or the ones named); one its algorithm does not claim is "not applicable".
    A liveness property the log cannot show to its end (``cut_short``) is unknown, never false."""
    if run.scenario is None or run.algorithm is None:
        raise ValueError("the checkers need the run's scenario")
    claimed, why = run.algorithm.properties, cut_short(run)
    verdicts = [
        CHECKS[name](run) if name in claimed else not_applicable(name, run.algorithm.name)
        for name in (only or list(CHECKS))
    ]
    return [
        replace(v, status=UNKNOWN, detail=f"{v.detail}, but {why}") if why and v.name in LIVENESS and v.status == FALSE
        else v
        for v in verdicts
    ]  # fmt: skip


def not_applicable(name: str, algorithm: str) -> Verdict:
    """The verdict on a property that ``algorithm`` does not claim (``Algorithm.properties``)."""
    return Verdict(name, PROPERTIES[name], NOT_APPLICABLE, f"not a property of {algorithm}")


def exit_status(verdicts: list[Verdict]) -> int:
    """0 every property that applies holds, 1 some property is false, 4 undecided (some unknown, none false). An
    observation (``kind``) says what was seen and decides nothing."""
    properties = [v for v in verdicts if v.kind == "property"]
    if any(v.status == FALSE for v in properties):
        return ExitStatus.FAILED
    if any(v.status == UNKNOWN for v in properties):
        return ExitStatus.UNDECIDED
    return ExitStatus.OK
