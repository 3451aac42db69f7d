"""Reading a log takes memory for what the analysis keeps, not for the log's bytes: two logs of one run,
one four times longer than the other, read under tracemalloc; what the longer one costs more, per
record, is a few dozen bytes, against the hundreds a record's payload holds."""

from __future__ import annotations

import tracemalloc

import pytest
from conftest import small_scenario

from world.analysis.runlog import read_run
from world.experiments.large_log import write_large_log

# Measured: about 52 bytes a record, 16% of the payload (a 6 x 6 basis: a state's a_hat is 36 float64; at
# the default 15 x 15 it is 7%); the columns as they were before, Python tuples and dicts, cost 293 bytes
# a record, 67% of the payload.
BYTES_PER_RECORD = 80  # what reading may keep per record read (states, observations, commands...)
SHARE_OF_PAYLOAD = 0.25  # ... and at most this share of the payload bytes read


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> tuple:
    folder = tmp_path_factory.mktemp("memory")
    scenario = small_scenario("run.duration=20.0")
    out = []
    for name, size in (("short", 1_500_000), ("long", 6_000_000)):
        path = folder / f"{name}.mcap"
        write_large_log(scenario, path, target_bytes=size, window_s=4.0)
        out.append(path)
    return tuple(out)


def traced_read(path) -> tuple[int, int, int]:
    """(peak bytes allocated while reading and holding the RunLog, records, payload bytes)."""
    tracemalloc.start()
    try:
        run = read_run(path)
        _now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert run.damage.ok, run.damage.describe()
    return peak, run.records, sum(c.bytes for c in run.channels.values())


def test_memory_per_record_is_bounded_and_a_small_share_of_the_payload(logs):
    short, long = traced_read(logs[0]), traced_read(logs[1])
    records = long[1] - short[1]
    payload = long[2] - short[2]
    grown = long[0] - short[0]
    assert records > 3 * short[1] > 0  # the long log is mostly records the short one lacks
    per_record = grown / records
    assert per_record < BYTES_PER_RECORD, f"{per_record:.0f} bytes per record"
    assert grown < SHARE_OF_PAYLOAD * payload, f"{grown / payload:.1%} of the payload bytes"
