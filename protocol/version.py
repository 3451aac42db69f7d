"""The one place the package's version is written (``pyproject.toml`` reads it, ``rac --version`` prints
it, every log's MCAP header names it), and the version of the log format."""

VERSION = "0.2.0"

LOG_FORMAT = 2
"""The format of a run's log: it changes whenever a record's JSON does. 1: rac 0.1 (points as tuples,
nulls, the events a tagged union on ``event``); 2: schemas Foxglove and Lichtblick read (rac 0.2)."""
