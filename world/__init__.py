"""Everything outside the robots: ``sim`` (the world, ground truth, the lockstep runner), ``nodes`` (the
processes of a run), ``analysis`` (reading logs) and ``experiments`` (many runs); ``cli`` is ``rac``."""
