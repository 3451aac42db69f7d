"""A thousand damaged logs: truncations, bit flips in every section, foreign records spliced in, and
non-object JSON on every topic. Reading, summarising (checkers included) and rendering each gives a
result or a LogReadError, never a traceback; a sample of them is plotted too."""

from __future__ import annotations

import random
import struct
from pathlib import Path

import pytest
from conftest import small_scenario
from mcap.reader import make_reader
from mcap.writer import Writer

from protocol.errors import LogReadError
from world.analysis.plots import plot_all
from world.analysis.runlog import read_run
from world.analysis.summary import summarize
from world.analysis.summary_text import render
from world.experiments.runs import lockstep_to_mcap
from world.sim.truth import compute_truth

MUTANTS = 1000
PLOTTED = 10


@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory) -> bytes:
    """A short, small run's log (tens of kB), so a thousand reads stay quick."""
    scenario = small_scenario(
        "robots.count=2",
        "basis.per_side=4",
        "integration.resolution=30",
        "run.duration=3",
        "truth.metrics_interval=0.5",
    )
    path = tmp_path_factory.mktemp("tiny") / "tiny.mcap"
    lockstep_to_mcap(scenario, compute_truth(scenario), path)
    return path.read_bytes()


def sections(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of every top-level record: header, metadata, attachments, chunks, summary, footer."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        _op, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, min(len(data), pos + 9 + length)))
        pos += 9 + length
    return out


def non_objects(original: Path, out: Path, payload: bytes) -> None:
    """The log again, with every message's payload replaced by ``payload`` (a foreign writer's)."""
    with original.open("rb") as f_in, out.open("wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out)
        writer.start(profile="rac", library="fuzz")
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, dict(m.metadata))
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, "json", schemas[schema.id])
            writer.add_message(channels[channel.id], msg.log_time, payload, msg.publish_time, msg.sequence)
        writer.finish()


def mutants(data: bytes, rng: random.Random, count: int):
    spans = sections(data)
    for k in range(count):
        kind = k % 5
        b = bytearray(data)
        if kind == 0:  # cut anywhere
            yield "truncated", bytes(b[: rng.randrange(len(b))])
        elif kind in (1, 2):  # bit flips in one section (every section in turn), or anywhere
            start, end = spans[k % len(spans)] if kind == 1 else (0, len(b))
            for _ in range(rng.randrange(1, 4)):
                at = rng.randrange(start, end)
                b[at] ^= 1 << rng.randrange(8)
            yield "flipped", bytes(b)
        elif kind == 3:  # a foreign record spliced in at a record boundary
            at = rng.choice(spans)[rng.randrange(2)]
            op = rng.choice([0x05, 0x06, 0x04, 0x03, 0x0C, 0x09, 0x77])
            body = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 64)))
            yield "spliced", bytes(b[:at]) + struct.pack("<BQ", op, len(body)) + body + bytes(b[at:])
        else:  # a length field made huge, or zero
            start, _ = rng.choice(spans)
            struct.pack_into("<Q", b, start + 1, rng.choice([0, 2**40, 2**63 - 1, len(b)]))
            yield "lengths", bytes(b)


def exercise(path: Path, plots: Path | None = None) -> str:
    try:
        run = read_run(path)
    except LogReadError:
        return "refused"
    text = render(summarize(run))
    assert text
    if plots is not None:
        plot_all(run, plots)
    return "read"


def test_a_thousand_damaged_logs_never_give_a_traceback(tiny_log, tmp_path):
    rng = random.Random(7)
    outcomes: dict[str, dict[str, int]] = {}
    path = tmp_path / "mutant.mcap"
    for k, (kind, data) in enumerate(mutants(tiny_log, rng, MUTANTS)):
        path.write_bytes(data)
        outcome = exercise(path, tmp_path / f"plots{k}" if k % (MUTANTS // PLOTTED) == 0 else None)
        outcomes.setdefault(kind, {}).setdefault(outcome, 0)
        outcomes[kind][outcome] += 1
    assert sum(sum(v.values()) for v in outcomes.values()) == MUTANTS
    assert all(v.get("read", 0) > 0 for v in outcomes.values()), outcomes  # most damage still reads


@pytest.mark.parametrize(
    "payload", [b"5", b"null", b"[1, 2]", b'"x"', b"true", b"{}", b"[" * 10000, b"\xff\xfe", b'{"t": NaN}']
)
def test_non_objects_on_every_topic_are_counted_not_read(tiny_log, tmp_path, payload):
    original = tmp_path / "tiny.mcap"
    original.write_bytes(tiny_log)
    out = tmp_path / "foreign.mcap"
    non_objects(original, out, payload)
    run = read_run(out)
    total = sum(run.damage.undecodable.values())
    assert run.records == 0 and total == sum(c.count for c in run.channels.values()) > 100  # counted, not read
    assert run.last_truth is None and not run.final_states[0]
    assert "records could not be read" in render(summarize(run))
