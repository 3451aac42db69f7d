"""``rac inspect`` and ``rac plot``: reading a recorded run. (Filled in by the log-inspection work.)"""

from __future__ import annotations

import argparse


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register this module's subcommands on ``rac``'s parser."""
