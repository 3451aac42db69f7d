"""A robot process: ``python -m agents --connect tcp/127.0.0.1:PORT --run-id ID --robot I`` (or ``rac robot``).

It asks the world for the resolved scenario (or reads ``--scenario``), then runs the asyncio agent
around the same sans-IO core the lockstep runner uses. Exit status: 0 stopped, 1 a failure (no router,
no scenario served, an unusable scenario on the wire), 2 bad arguments.
"""

from __future__ import annotations

import sys

from protocol.lifecycle import pin_blas

pin_blas()  # before numpy is imported

import argparse  # noqa: E402  (BLAS threads are set before numpy loads)
import asyncio  # noqa: E402
import logging  # noqa: E402

log = logging.getLogger("agents")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rac robot", description="One robot of a run.")
    p.add_argument("--connect", required=True, help="router endpoint (tcp/127.0.0.1:PORT or unixsock-stream/PATH)")
    p.add_argument("--run-id", required=True)
    p.add_argument("--robot", type=int, required=True, help="this robot's id, 0 .. n-1")
    p.add_argument("--scenario", help="resolved scenario TOML (default: ask the world)")
    p.add_argument("--scenario-timeout", type=float, default=60.0)
    p.add_argument("--parent-pid", type=int, help="stop when this process (the launcher) dies")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    from protocol.lifecycle import ExitStatus, configure_logging

    configure_logging(f"robot{args.robot}")
    from agents.algorithm import RobotSetup
    from agents.geometry import make_geometry
    from agents.guard import STEP_HANG_S, AlgorithmFailure, guard
    from agents.plugins import params_of
    from agents.runtime import RobotAgent
    from protocol.clock import clock_models
    from protocol.config import decode_scenario, load_scenario
    from protocol.errors import ConfigError, RuntimeFailure, WireError
    from protocol.faults import FaultModel
    from protocol.keys import Keys
    from protocol.transport import fetch_when_served
    from protocol.wire import Limits
    from protocol.zenoh_transport import ZenohTransport, check_endpoint

    name = f"robot {args.robot}"
    try:
        check_endpoint(args.connect, what="--connect")
        keys = Keys(args.run_id)
    except ConfigError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return ExitStatus.USAGE
    try:
        transport = ZenohTransport(args.connect)
    except RuntimeFailure as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return ExitStatus.FAILED
    try:
        if args.scenario:
            scenario = load_scenario(args.scenario)
        else:
            reply = fetch_when_served(transport, keys.scenario, keys.alive("world"), args.scenario_timeout)
            if reply is None:
                print(
                    f"{name}: error: no scenario on {keys.scenario} within {args.scenario_timeout} s", file=sys.stderr
                )
                return ExitStatus.FAILED
            scenario = decode_scenario(reply)
        if not 0 <= args.robot < scenario.robots.count:
            raise ConfigError("--robot", f"an id in [0, {scenario.robots.count})", args.robot)
        algorithm = _robot_algorithm(scenario)
        config = guard(algorithm).configure(
            RobotSetup(args.robot, scenario, make_geometry(scenario)), params_of(scenario)
        )
        clock = clock_models(scenario.clocks, scenario.robots.count, scenario.run.seed)[args.robot]
        agent = RobotAgent(
            algorithm,
            config,
            args.robot,
            transport,
            keys,
            limits=Limits.of(scenario),
            clock_model=clock,
            parent_pid=args.parent_pid,
            faults=FaultModel(scenario.faults, scenario.run.seed),
            step_limit_s=STEP_HANG_S,
        )
        _run(agent)
    except AlgorithmFailure as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return ExitStatus.FAILED
    except ConfigError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return ExitStatus.USAGE
    except WireError as exc:
        print(f"{name}: error: the world served an unusable scenario ({exc})", file=sys.stderr)
        return ExitStatus.FAILED
    finally:
        transport.close()
    return ExitStatus.OK


def _robot_algorithm(scenario):
    """The scenario's algorithm, as a robot process can run it (ConfigError, else)."""
    from agents.plugins import algorithm_of
    from protocol.errors import ConfigError

    eps = scenario.estimator.phi_eps_max
    if not isinstance(eps, float):
        raise ConfigError("estimator.phi_eps_max", "a number (the world resolves 'auto')", eps)
    algorithm = algorithm_of(scenario)
    if algorithm.needs_truth:
        what = "an algorithm that does not need the true field (a robot cannot see it)"
        raise ConfigError("run.algorithm", what, algorithm.name)
    return algorithm


def _run(agent) -> None:
    """The agent until it stops; its algorithm's failure in one of its tasks raised as itself."""
    from agents.guard import AlgorithmFailure

    try:
        asyncio.run(agent.run())
    except BaseExceptionGroup as group:
        failure = group.subgroup(AlgorithmFailure)
        if failure is None:
            raise
        raise failure.exceptions[0] from None


if __name__ == "__main__":
    from protocol.lifecycle import run_main

    sys.exit(run_main(main, "robot"))
