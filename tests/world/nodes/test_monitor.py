"""The launcher's watch of a run (``world.nodes.monitor.RunMonitor``), fed the world's own messages."""

from __future__ import annotations

import asyncio

import pytest
from conftest import small_scenario
from mcap.reader import make_reader

from protocol.keys import Keys
from protocol.records import StatusMsg
from protocol.transport import MemoryHub, MemoryTransport
from protocol.wire import encode
from world.nodes.monitor import RunMonitor


class QuietGroup:
    """The run's processes as the monitor asks after them: all alive."""

    def sample(self) -> None:
        pass

    def dead(self, names) -> list[str]:
        return []


def _truths(path, count: int) -> list[bytes]:
    with path.open("rb") as f:
        found = make_reader(f).iter_messages(topics=["/world/truth"], log_time_order=True)
        return [message.data for _, (_, _, message) in zip(range(count), found)]


@pytest.mark.parametrize("truths", [1, 2])
def test_where_a_run_ended_is_said_once(lockstep_log, truths):
    """A progress line goes out for the first truth; the next within the period waits. At the world's final
    status the latest truth is said, unless the last line said it already."""
    keys = Keys("watched")
    hub = MemoryHub()
    world = MemoryTransport(hub)
    lines: list[str] = []
    monitor = RunMonitor(
        small_scenario(), keys, MemoryTransport(hub), QuietGroup(), None, progress=lines.append, kmeans_cost=1.0
    )

    async def run() -> None:
        watching = asyncio.create_task(monitor.watch())
        await asyncio.sleep(0.05)
        for seq, payload in enumerate(_truths(lockstep_log, truths)):
            world.publish(keys.world("truth"), payload, seq=seq, stamp_ns=seq + 1)
            await asyncio.sleep(0.05)
        done = encode(StatusMsg(status="done", t=0.5, reason="converged"))
        world.publish(keys.world("status"), done, seq=0, stamp_ns=10)
        await asyncio.wait_for(watching, 10)

    asyncio.run(run())
    progress = [line for line in lines if line.startswith("t=")]
    assert len(progress) == truths and len(set(progress)) == truths, lines
