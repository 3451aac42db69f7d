"""Reading a recorded run: the RunLog and its tables, the checkers, the summary of ``rac inspect``, and
the figures of ``rac plot``."""

from world.analysis.checkers import CHECKS, Verdict, run_checks
from world.analysis.runlog import RunLog, RunLogBuilder, read_run
from world.analysis.summary import summarize
from world.analysis.summary_text import render

__all__ = ["CHECKS", "RunLog", "RunLogBuilder", "Verdict", "read_run", "render", "run_checks", "summarize"]
