"""The Zenoh router of a host: ``python -m world.nodes.router --listen tcp/127.0.0.1:PORT`` (``rac router``).

Every robot, the world and the recorder on this host connect to it as clients, on loopback. Routers on
several hosts link to each other only when told to, explicitly, on this command line: ``--link-listen
tls/10.0.0.1:7448`` makes this router accept other routers on that named address, ``--link-connect
tls/10.0.0.1:7448`` links it to the router there (its start then fails, saying why, unless the link comes
up within ``--link-timeout``). Never 0.0.0.0; scouting stays off. TLS, user/password authentication and
access control go into ``--extra`` (see docs/deployment.md).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from protocol.lifecycle import ExitStatus, configure_logging


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rac router", description="The Zenoh router of a host, for runs.")
    p.add_argument(
        "--listen", required=True, help="for this host's clients: tcp/127.0.0.1:PORT or unixsock-stream/PATH"
    )
    p.add_argument(
        "--link-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="accept other hosts' routers on this named address, e.g. tls/10.0.0.1:7448 (repeatable; never 0.0.0.0)",
    )
    p.add_argument(
        "--link-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="link to the router listening there, e.g. tls/10.0.0.1:7448 (repeatable)",
    )
    p.add_argument(
        "--link-timeout",
        type=float,
        default=30.0,
        help="seconds for --link-connect links to come up before the router gives up (default 30)",
    )
    p.add_argument("--extra", help="JSON file with extra router configuration (tls, auth, access_control)")
    p.add_argument("--parent-pid", type=int, help="stop when this process (the launcher) dies")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging("router")
    from protocol.errors import ConfigError, RuntimeFailure
    from protocol.zenoh_transport import load_extra_config, open_router

    try:
        extra = load_extra_config(args.extra) if args.extra else None
        session = open_router(
            args.listen,
            link_listen=tuple(args.link_listen),
            link_connect=tuple(args.link_connect),
            link_timeout_s=args.link_timeout,
            extra=extra,
        )
    except ConfigError as exc:
        print(f"rac router: error: {exc}", file=sys.stderr)
        return ExitStatus.USAGE
    except RuntimeFailure as exc:
        print(f"rac router: error: {exc}", file=sys.stderr)
        return ExitStatus.FAILED
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    links = "".join(f"; routers on {e}" for e in args.link_listen) + "".join(
        f"; linked to {e}" for e in args.link_connect
    )
    print(f"router listening on {args.listen}{links}", flush=True)
    try:
        while not stop.wait(0.5):
            if args.parent_pid is not None and os.getppid() != args.parent_pid:
                break  # the launcher is gone
    finally:
        session.close()
    return ExitStatus.OK


if __name__ == "__main__":
    sys.exit(main())
