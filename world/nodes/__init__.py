"""The OS processes of a multi-process run: the world process, the recorder, the router, and the launcher
that starts them, watches them and ends them."""

from world.nodes.launcher import Launcher, RunReport, print_report
from world.nodes.recorder import RecorderProcess
from world.nodes.world_process import WorldProcess

__all__ = ["Launcher", "RecorderProcess", "RunReport", "WorldProcess", "print_report"]
