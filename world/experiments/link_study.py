"""``rac bench links``: kernel-level loss on the links between hosts, beside the receiver-side model.

Three network-namespace hosts (``world.experiments.hosts``), one router each, linked over TCP (or UDP);
10 robots spread 4/3/3, the world and the recorder on host 0. Each loss rate gets fresh hosts and runs
once as real processes with the kernel dropping that share of the packets leaving every host's link
(``tc netem loss``, or, on a kernel without netem, an nftables ``numgen random`` drop rule); the same
scenario then runs in lockstep with the same rate injected by the receiver-side model
(``faults.loss = "bernoulli"``, ``faults.scope = "robots"``). The table compares the flood latency (from
the last robot entering explore to each robot's tour plan, ``checkers.flood_latencies``), what was lost,
how late messages from the other hosts reached the recorder, and the outcome. Needs root, ``ip`` and
netem or ``nft``; not part of the tests.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from protocol.config import load_scenario, replace_in
from world.experiments.hosts import Hosts, cannot_make_hosts
from world.experiments.multihost import MultiHost, spread
from world.nodes.processes import ProcessGroup

LOSSES = (0.0, 0.05, 0.1, 0.2)
# the multi-host test's scenario (10 robots, a 6 x 6 basis, the dead zone off), at real time
LINK_SCENARIO = [
    "robots.count=10",
    "basis.per_side=6",
    "integration.resolution=60",
    "truth.lp_resolution=30",
    "truth.verify_resolution=90",
    "truth.kmeans_restarts=5",
    "truth.metrics_interval=0.25",
    "run.duration=40.0",
    "control.tdma_period=0.4",
    "network.speedup=1",
    "estimator.dead_zone=off",
    "estimator.zeta=15",
    "run.convergence.consensus_tol=0.02",
    "run.convergence.position_tol=0.01",
]


def kernel_loss(hosts: Hosts, k: int, rate: float) -> str:
    """Drop ``rate`` of the packets leaving host k's link, in the kernel; which mechanism did it."""
    if rate <= 0:
        return "none"
    try:
        hosts.netem(k, ["loss", f"{100 * rate:g}%"])
        return "netem"
    except OSError as exc:
        if "unknown" not in str(exc) or shutil.which("nft") is None:
            raise
    rules = (
        f"add table inet rac\nadd chain inet rac out {{ type filter hook output priority 0; }}\n"
        f'add rule inet rac out oifname "eth0" numgen random mod 10000 < {round(rate * 10000)} counter drop\n'
    )
    proc = subprocess.run(
        ["ip", "netns", "exec", hosts.names[k], "nft", "-f", "-"],
        input=rules,
        text=True,
        capture_output=True,
        timeout=30,
    )
    if proc.returncode != 0:
        raise OSError(f"nft on {hosts.names[k]}: {proc.stderr.strip()}")
    return "nftables"


def dropped_packets(hosts: Hosts) -> int | None:
    """Packets the nftables rules dropped on every host (None where netem or nothing dropped them)."""
    total, found = 0, False
    for ns in hosts.names:
        proc = subprocess.run(
            ["ip", "netns", "exec", ns, "nft", "list", "table", "inet", "rac"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        for part in proc.stdout.split("counter packets ")[1:] if proc.returncode == 0 else ():
            total += int(part.split()[0])
            found = True
    return total if found else None


def _latency_ms(run, robots: tuple[int, ...]) -> tuple[float, float, float]:
    """Median, 99th percentile and largest delay (ms) from robots' clocks to the recorder, for ``robots``."""
    st = run.state_table
    mask = np.isin(st.robot, robots)
    delay = (st.log_time[mask] - st.publish_time[mask]) / 1e6
    if delay.size == 0:
        return math.nan, math.nan, math.nan
    return float(np.median(delay)), float(np.percentile(delay, 99)), float(delay.max())


def _figures(run, blocks: list[tuple[int, ...]]) -> dict:
    from world.analysis.checkers import flood_latencies

    _, latencies, _ = flood_latencies(run)
    p50, p99, worst = _latency_ms(run, tuple(i for b in blocks[1:] for i in b))
    return {
        "flood_latency_s": max(latencies.values()) if latencies else math.nan,
        "cost": float(run.truth_series.cost[-1]) if len(run.truth_series.cost) else math.nan,
        "end_time": run.end_time,
        "delay_p50_ms": p50,
        "delay_p99_ms": p99,
        "delay_max_ms": worst,
        "model_lost": int(run.fault_table.lost.sum()),
    }


def process_run(out: Path, rate: float, *, link: str, overrides: list[str]) -> dict:
    """One run over three fresh hosts with kernel loss ``rate`` on their links."""
    from world.analysis.runlog import read_run

    n = load_scenario(None, overrides).robots.count
    blocks = spread(n, 3)
    name = f"{link}-loss{rate:g}"
    group = ProcessGroup(out / f"{name}.d")
    with Hosts(3) as hosts:
        try:
            spawn = lambda proc, args, ns, env: group.spawn(proc, args, netns=ns, env=env).proc  # noqa: E731
            mh = MultiHost(hosts, spawn, group.run_dir, link=link)
            mh.start_routers()
            how = {kernel_loss(hosts, k, rate) for k in range(3)}
            launcher = mh.start_run(name.replace(".", "_"), overrides, logs=out, blocks=blocks)
            code = launcher.wait(timeout=600)
            dropped = dropped_packets(hosts) if shutil.which("nft") else None
        finally:
            group.stop([c.name for c in group.children if not c.name.startswith("router")], grace=10.0)
            group.stop(grace=0.0)  # routers stop on SIGTERM
    row = {"link": link, "loss": rate, "kernel": "/".join(sorted(how)), "exit": code, "kernel_dropped": dropped}
    log = out / f"{name.replace('.', '_')}.mcap"
    if log.exists():
        run = read_run(log)
        row.update(_figures(run, blocks))
        status = run.final_status
        row["missed_ticks"] = status.summary.missed_ticks if status is not None and status.summary else None
        row["recorder_gaps"] = run.sequences.total_gaps
    return row


def model_run(rate: float, *, overrides: list[str]) -> dict:
    """The same scenario in lockstep, with ``rate`` injected by the receiver-side model."""
    from world.experiments.runs import lockstep_run
    from world.sim.truth import compute_truth

    scenario = load_scenario(None, overrides)
    if rate > 0:
        scenario = replace_in(
            scenario, **{"faults.loss": "bernoulli", "faults.loss_rate": rate, "faults.scope": "robots"}
        )
    _, run = lockstep_run(scenario, compute_truth(scenario))
    return {"loss": rate, **_figures(run, spread(scenario.robots.count, 3))}


def run_link_study(
    out: Path, *, losses: tuple[float, ...] = LOSSES, link: str = "tcp", overrides: list[str] | None = None
) -> dict:
    """Every loss rate as processes over kernel-lossy links and in lockstep with the model: rows, a
    markdown table and a figure."""
    why = cannot_make_hosts()
    if why is not None:
        raise RuntimeError(f"rac bench links: {why}")
    overrides = overrides or LINK_SCENARIO
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for rate in losses:
        kernel = process_run(out, rate, link=link, overrides=overrides)
        model = model_run(rate, overrides=overrides)
        rows.append({"kernel": kernel, "model": model})
        print(markdown_row(kernel, model), file=sys.stderr, flush=True)
    table = "\n".join([MARKDOWN_HEAD, *[markdown_row(r["kernel"], r["model"]) for r in rows]])
    (out / "links.md").write_text(
        f"# Kernel loss on the host links ({link}) against the receiver-side model\n\n{table}\n"
    )
    figure = plot_links(out / "links.png", rows)
    return {"rows": rows, "table": table, "figure": figure}


MARKDOWN_HEAD = (
    "| loss | kernel: flood latency (s) | kernel: delay p50 / p99 / max (ms) | kernel: outcome | "
    "model: flood latency (s) | model: messages lost | cost kernel / model |\n" + "|---" * 7 + "|"
)


def markdown_row(kernel: dict, model: dict) -> str:
    fmt = lambda v, spec: "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)  # noqa: E731
    outcome = {0: "converged", 3: "time limit"}.get(kernel.get("exit"), f"exit {kernel.get('exit')}")
    if kernel.get("end_time") is not None:
        outcome += f" at {kernel['end_time']:.1f} s"
    delays = " / ".join(fmt(kernel.get(k), ".0f") for k in ("delay_p50_ms", "delay_p99_ms", "delay_max_ms"))
    dropped = kernel.get("kernel_dropped")
    how = kernel.get("kernel", "?") + (f", {dropped} packets dropped" if dropped is not None else "")
    return (
        f"| {kernel['loss']:g} ({how}) | {fmt(kernel.get('flood_latency_s'), '.2f')} | "
        f"{delays} | {outcome} | {fmt(model.get('flood_latency_s'), '.2f')} | {model.get('model_lost', 0)} | "
        f"{fmt(kernel.get('cost'), '.5f')} / {fmt(model.get('cost'), '.5f')} |"
    )


def plot_links(path: Path, rows: list[dict]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loss = [r["kernel"]["loss"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(loss, [r["kernel"].get("flood_latency_s", math.nan) for r in rows], "o-", label="kernel loss on the links")
    a.plot(loss, [r["model"].get("flood_latency_s", math.nan) for r in rows], "s--", label="receiver-side model")
    a.set_xlabel("loss rate")
    a.set_ylabel("largest flood latency (s)")
    a.legend()
    a.set_title("Algorithm 2's flood")
    for key, style in (("delay_p50_ms", "o-"), ("delay_p99_ms", "s-"), ("delay_max_ms", "^-")):
        b.plot(loss, [r["kernel"].get(key, math.nan) for r in rows], style, label=key.removeprefix("delay_")[:-3])
    b.set_yscale("log")
    b.set_xlabel("loss rate")
    b.set_ylabel("robot state to recorder, other hosts (ms)")
    b.legend()
    b.set_title("what TCP makes of the loss")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
