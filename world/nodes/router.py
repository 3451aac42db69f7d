"""The Zenoh router of a run: ``python -m world.nodes.router --listen tcp/127.0.0.1:PORT``.

Every robot, the world and the recorder connect to it as clients. It listens on loopback only; to
join robots on other hosts, forward this port (for example over SSH), and put TLS and access control
into ``--extra`` (see the README).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from protocol.lifecycle import ExitStatus, configure_logging


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rac router", description="A loopback Zenoh router for runs.")
    p.add_argument("--listen", required=True, help="tcp/127.0.0.1:PORT or unixsock-stream/PATH")
    p.add_argument("--extra", help="JSON file with extra router configuration (tls, access_control)")
    p.add_argument("--parent-pid", type=int, help="stop when this process (the launcher) dies")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging("router")
    from protocol.errors import ConfigError, RuntimeFailure
    from protocol.zenoh_transport import load_extra_config, open_router

    try:
        extra = load_extra_config(args.extra) if args.extra else None
        session = open_router(args.listen, extra=extra)
    except (ConfigError, RuntimeFailure) as exc:
        print(f"rac router: error: {exc}", file=sys.stderr)
        return ExitStatus.USAGE
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"router listening on {args.listen}", flush=True)
    try:
        while not stop.wait(0.5):
            if args.parent_pid is not None and os.getppid() != args.parent_pid:
                break  # the launcher is gone
    finally:
        session.close()
    return ExitStatus.OK


if __name__ == "__main__":
    sys.exit(main())
