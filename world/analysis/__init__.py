"""Reading a recorded run: the RunLog and its tables, the checkers, the summary of ``rac inspect``, and
the figures of ``rac plot``."""
