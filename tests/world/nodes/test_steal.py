"""CPU steal: psutil's reading of /proc/stat against the parser the project had of its own (kept here as the
reference), on the same snapshots, and the stolen share between readings."""

from __future__ import annotations

from pathlib import Path

import psutil
import pytest
from hypothesis import given
from hypothesis import strategies as st

from world.nodes.steal import MIN_JIFFIES, CpuTimes, read_cpu_times, steal_share, steal_while_busy

PROC_STAT = Path("/proc/stat")
LINE = "cpu  205771 41924 26222 189301 772 10 2184 13846 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\nintr 1 2\n"


def reference_parse(text: str) -> CpuTimes | None:
    """The hand-written parser of /proc/stat's aggregate line that psutil replaced (world/nodes/steal.py)."""
    for line in text.splitlines():
        fields = line.split()
        if not fields or fields[0] != "cpu":
            continue
        if len(fields) < 9:
            return None
        try:
            user, nice, system, _idle, _iowait, irq, softirq, steal = (int(f) for f in fields[1:9])
        except ValueError:
            return None
        if min(user, nice, system, irq, softirq, steal) < 0:
            return None
        return CpuTimes(busy=user + nice + system + irq + softirq, steal=steal)
    return None


def read_snapshot(tmp_path: Path, text: str) -> CpuTimes | None:
    """psutil's reading, through read_cpu_times, of ``text`` as the stat file (psutil.PROCFS_PATH moved)."""
    (tmp_path / "stat").write_text(text)
    before = psutil.PROCFS_PATH
    psutil.PROCFS_PATH = str(tmp_path)
    try:
        return read_cpu_times()
    finally:
        psutil.PROCFS_PATH = before


@pytest.mark.skipif(not PROC_STAT.exists(), reason="no /proc/stat: not Linux")
def test_psutil_reads_this_machines_stat_as_the_former_parser_did(tmp_path):
    for _ in range(3):
        text = PROC_STAT.read_text()  # one snapshot, read by both
        assert read_snapshot(tmp_path, text) == reference_parse(text) is not None


def test_psutil_reads_the_aggregate_line_as_the_former_parser_did(tmp_path):
    assert (
        read_snapshot(tmp_path, LINE)
        == reference_parse(LINE)
        == CpuTimes(busy=205771 + 41924 + 26222 + 10 + 2184, steal=13846)
    )


@given(counts=st.lists(st.integers(0, 2**40), min_size=10, max_size=10))
def test_psutil_and_the_former_parser_agree_on_any_counts(tmp_path_factory, counts):
    text = "cpu  " + " ".join(map(str, counts)) + "\ncpu0 " + " ".join(map(str, counts)) + "\n"
    assert read_snapshot(tmp_path_factory.mktemp("stat"), text) == reference_parse(text)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "cpu  1 2 3 4 5 6 7\n",  # a kernel without the steal column
        "cpu  1 2 3 x 5 6 7 8\n",
        "cpu  1 2 3 4 5 6 7 -8\n",
    ],
)
def test_a_stat_file_without_the_counts_reads_as_none(tmp_path, text):
    assert read_snapshot(tmp_path, text) is None


def test_no_stat_file_reads_as_none(tmp_path):
    before = psutil.PROCFS_PATH
    psutil.PROCFS_PATH = str(tmp_path / "absent")
    try:
        assert read_cpu_times() is None
    finally:
        psutil.PROCFS_PATH = before


def test_the_stolen_share_is_of_the_time_wanted_between_readings():
    before = CpuTimes(busy=1000, steal=100)
    assert steal_share(before, CpuTimes(busy=1200, steal=200)) == pytest.approx(100 / 300)
    assert steal_share(before, CpuTimes(busy=1300, steal=100)) == 0.0


@pytest.mark.parametrize(
    "after",
    [
        None,
        CpuTimes(busy=900, steal=150),
        CpuTimes(busy=1100, steal=90),
        CpuTimes(busy=1000 + MIN_JIFFIES - 2, steal=101),
    ],
)
def test_no_share_is_said_without_two_readings_going_forwards_over_enough_time(after):
    before = CpuTimes(busy=1000, steal=100)
    assert steal_share(before, after) is None
    assert steal_share(None, before) is None


@pytest.mark.skipif(not PROC_STAT.exists(), reason="no /proc/stat: not Linux")
def test_this_machine_counts_forwards():
    first = read_cpu_times()
    assert first is not None
    sum(i * i for i in range(3_000_000))  # some busy time
    second = read_cpu_times()
    assert second is not None and second.busy >= first.busy and second.steal >= first.steal
    share = steal_share(first, second)
    assert share is None or 0.0 <= share <= 1.0
    share = steal_while_busy(first, lambda: sum(i * i for i in range(300_000)), jiffies=MIN_JIFFIES)
    assert share is not None and 0.0 <= share <= 1.0  # it worked until there was enough to say


class Counters:
    """A fake /proc/stat: every call to ``work`` adds 10 busy and 5 stolen jiffies."""

    def __init__(self) -> None:
        self.now, self.calls = CpuTimes(busy=0, steal=0), 0

    def work(self) -> None:
        self.calls += 1
        self.now = CpuTimes(busy=self.now.busy + 10, steal=self.now.steal + 5)

    def read(self) -> CpuTimes:
        return self.now


def test_steal_while_busy_works_until_the_window_is_long_enough_to_say():
    c = Counters()
    assert steal_while_busy(CpuTimes(0, 0), c.work, jiffies=100, read=c.read) == pytest.approx(1 / 3)
    assert c.calls == 7  # 7 x 15 jiffies: the first reading of 100 or more
    c = Counters()
    assert steal_while_busy(CpuTimes(0, 0), c.work, jiffies=100, max_rounds=1, read=c.read) is None  # 15 < 20
    assert c.calls == 1
    c = Counters()
    assert steal_while_busy(None, c.work, read=c.read) is None and c.calls == 0  # no /proc/stat: no work
