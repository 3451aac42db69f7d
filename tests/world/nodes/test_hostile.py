"""An attacker on the router: ten thousand hostile payloads over every key of a live run, before and after
its start. No process crashes, the run converges to the result it has without them, and the log tools
read the log with no traceback."""

from __future__ import annotations

import json
import random
import time

import pytest
from conftest import REAL_RUN, rac_in_process
from procs import Spawned, Watcher, router

from protocol.keys import Keys
from protocol.wire import Limits
from protocol.zenoh_transport import ZenohTransport

pytestmark = pytest.mark.realtime

RUN_ID = "fuzz"
N = 4
PAYLOADS = 10_000


def hostile_payloads(rng: random.Random, count: int) -> list[bytes]:
    """Payloads no record accepts: garbage, bombs, non-objects, wrong types, NaN and Infinity, unknown
    fields, missing fields, unicode digits; a few of them 10 MB."""
    huge = b'{"robot": 0, "pad": "' + b"x" * (10 << 20) + b'"}'
    fixed = [
        b"",
        b"\x00\xff\xfe",
        b"5",
        b"null",
        b"true",
        b"[1, 2]",
        b'"text"',
        b"[" * 300_000,
        b"{" * 100_000,
        b'{"a":' * 50_000,
        b'{"robot": NaN}',
        b'{"robot": Infinity, "seq": -Infinity}',
        b'{"t": 1e999}',
        '{"robot": "\u00b2", "seq": 0}'.encode(),
        b'{"robot": 1, "seq": 0, "stamp": 0, "zz": 1}',
        b'{"status": "done"}',
        b'{"reason": 5}',
        b'{"start_unix_ns": "soon", "speedup": 1}',
        b'{"receiver": 0, "decisions": [[0, "flood"]]}',
        b'\xef\xbb\xbf{"robot": 0}',
        huge,
    ]
    out = list(fixed)
    while len(out) < count:
        kind = rng.randrange(6)
        if kind == 0:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))))
        elif kind == 1:
            value = rng.choice([None, True, 3, -1.5, "s", [], [[]], {"robot": [1]}, {"seq": {}}])
            out.append(json.dumps(value).encode())
        elif kind == 2:
            out.append(
                json.dumps(
                    {"robot": rng.randrange(-5, 99), "seq": rng.choice([-1, 1.5, "2", 2**70]), "stamp": float("nan")},
                    allow_nan=True,
                ).encode()
            )
        elif kind == 3:
            out.append(b"[" * rng.randrange(1000, 100_000))
        elif kind == 4:
            fields = {
                "robot": 0,
                "seq": 0,
                "stamp": 0.0,
                "tick": 0,
                "position": [0.5, "x"],
                "samples": [[0, 0]],
                "neighbours": [rng.randrange(-3, 50)],
                "a_hat": "!!",
                "modes": [9],
                "velocity": [1e400],
            }
            out.append(json.dumps(fields).replace("Infinity", "1e999").encode())
        else:
            out.append(rng.choice(fixed[:-1]) + bytes([rng.randrange(256)]))
    return out


def hostile_keys(keys: Keys) -> list[str]:
    """Every key and key pattern of the run, and some that only look like them."""
    robot_keys = [keys.robot(i, kind) for i in (*range(N), 99) for kind in ("state", "flood", "cmd", "event")]
    robot_keys += [
        f"{keys.prefix}/robot/{chunk}/{kind}"
        for chunk in ("\u00b2", "-1", "x", "1.0", "00001")
        for kind in ("state", "cmd")
    ]
    return [
        *robot_keys,
        *(keys.observation(i) for i in range(N)),
        keys.observation(7),
        keys.world("truth"),
        keys.world("status"),
        keys.world("log"),
        keys.viz("scene"),
        keys.viz("phi"),
        keys.viz("phi_hat"),
        keys.control("start"),
        keys.control("stop"),
        keys.control("pause"),
        keys.faults(0),
        keys.faults(9),
        keys.faults("processes"),
        keys.recorder_status,
        keys.scenario,
        keys.context,
        f"{keys.prefix}/x/y/z",
        f"{keys.prefix}/_recorder/rejected",
    ]


def attacker_only_keys(keys: Keys) -> list[str]:
    """Keys of the hostile set no process of the run publishes on."""
    return [
        *(keys.robot(99, kind) for kind in ("state", "flood", "cmd", "event")),
        keys.observation(7),
        keys.faults(9),
        f"{keys.prefix}/x/y/z",
    ]


def test_ten_thousand_hostile_payloads_change_nothing_and_crash_nothing(tmp_path):
    rng = random.Random(2026)
    keys = Keys(RUN_ID)
    payloads = hostile_payloads(rng, PAYLOADS)
    targets = hostile_keys(keys)
    spawned = Spawned()
    sent = 0
    try:
        with router(spawned, tmp_path) as endpoint:
            attacker = ZenohTransport(endpoint)
            tokens = [
                attacker.declare_token(f"{keys.prefix}/alive/robot/\u00b2"),
                attacker.declare_token(f"{keys.prefix}/alive/robot/99"),
                attacker.declare_token(f"{keys.prefix}/alive/nothing/1/2"),
            ]

            def attack(count: int) -> None:
                nonlocal sent
                for _ in range(count):
                    payload = payloads[sent % len(payloads)]
                    key = rng.choice(targets)
                    if rng.random() < 0.1:  # no header at all, or a malformed one
                        attacker.session.put(key, payload, attachment=None if rng.random() < 0.5 else b"\x01")
                    else:
                        attacker.publish(key, payload, seq=rng.randrange(2**40), stamp_ns=rng.randrange(1, 2**62))
                    sent += 1

            attack(500)  # before the run exists: nobody is listening yet
            args = [
                "-m",
                "world.cli",
                "run",
                "--logs",
                str(tmp_path),
                "--run-id",
                RUN_ID,
                "-s",
                f"network.connect='{endpoint}'",
            ]
            # real time, so the attack's load must not move the run; 90 s: a late start under load can settle slowly
            for override in [*REAL_RUN, "network.speedup=1", "run.duration=90"]:
                args += ["-s", override]
            launcher = spawned.start(args, log=tmp_path / "launcher.log")
            watch = Watcher(endpoint, RUN_ID, Limits(n=N, m=36))
            try:
                attack(2000)  # while the processes connect and the world waits on its barrier
                watch.wait_for(keys.world("status"), lambda s: s.status == "running", timeout=120)
                while sent < PAYLOADS and launcher.poll() is None:  # during the run, spread over its first part
                    attack(250)
                    time.sleep(0.02)  # spread the attack over the run rather than in one burst
            finally:
                watch.close()
                for token in tokens:
                    token.close()
                attacker.close()
            code = launcher.wait(timeout=300)
    finally:
        spawned.reap()
    output = (tmp_path / "launcher.log").read_text()
    assert sent >= PAYLOADS, f"only {sent} sent before the run ended"
    assert code == 0, output[-3000:]
    for log in (tmp_path / f"{RUN_ID}.d").glob("*.log"):
        text = log.read_text(errors="replace")
        assert "Traceback" not in text, f"{log.name}:\n{text[-3000:]}"
    assert "Traceback" not in output
    mcap = tmp_path / f"{RUN_ID}.mcap"
    inspect = rac_in_process("inspect", str(mcap))
    assert inspect.returncode == 0 and "Traceback" not in inspect.stderr, inspect.stderr[-2000:]
    assert "rejected payloads:" in inspect.stdout
    check = rac_in_process("check", str(mcap))
    assert check.returncode in (0, 1) and "Traceback" not in check.stderr, check.stderr[-2000:]
    plot = rac_in_process("plot", str(mcap), "--out", str(tmp_path / "plots"))
    assert plot.returncode == 0 and "Traceback" not in plot.stderr, plot.stderr[-2000:]
    assert len(list((tmp_path / "plots").glob("*.png"))) == 8
    result = json.loads(rac_in_process("inspect", str(mcap), "--json").stdout)
    assert result["sequences"]["rejected"] > 1000  # the recorder kept what it could not record as such
    assert result["metrics"]["converged"] is True
    keys_only_the_attacker_uses = {keys.topic(k) for k in attacker_only_keys(keys)}
    recorded = [c for c in result["channels"] if c["topic"] in keys_only_the_attacker_uses and c["count"]]
    assert recorded == [], recorded  # nothing the attacker sent was recorded as a valid record
