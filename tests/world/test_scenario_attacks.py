"""Every numeric key of the scenario, drawn from the scenario's own definitions, at its extremes (0,
negative, tiny, huge, NaN, infinite), alone and in pairs: refused before any work in one line with exit 2,
or a run that ends by itself within its limit. A key added to the scenario is attacked without editing
this test."""

from __future__ import annotations

import itertools
import typing

import pytest
from conftest import SMALL, rac_in_process
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.config import _bounds
from protocol.scenario import Scenario, Section

EXTREMES = ["0", "-1", "1e-300", "1e300", "nan", "inf", "-inf", "99999999999999999999"]


def numeric_keys(cls: type = Scenario, prefix: str = "") -> list[str]:
    """Every key whose value is a number (or a number or a word, like basis.per_side)."""
    out = []
    hints = typing.get_type_hints(cls, include_extras=True)
    for name in cls.__struct_fields__:
        tp, _, _ = _bounds(hints[name])
        if isinstance(tp, type) and issubclass(tp, Section):
            out += numeric_keys(tp, f"{prefix}{name}.")
        elif tp in (int, float) or any(_bounds(a)[0] in (int, float) for a in typing.get_args(tp)):
            out.append(f"{prefix}{name}")
    return out


def accepted_extremes(key: str) -> list[str]:
    """The most extreme values a key's own bounds accept: its least and greatest."""
    cls, tp = Scenario, None
    for part in key.split("."):
        tp = typing.get_type_hints(cls, include_extras=True)[part]
        cls = _bounds(tp)[0]
    bare, bounds, _ = _bounds(tp)
    out = []
    for name, value in bounds.items():
        if name in ("ge", "le"):
            out.append(value)
        elif name == "gt":
            out.append(value + max(abs(value), 1.0) * 1e-9)
        elif name == "lt":
            out.append(value - max(abs(value), 1.0) * 1e-9)
    whole = bare is int or (typing.get_args(bare) and int in typing.get_args(bare))
    return [str(int(v)) if whole and float(v).is_integer() else repr(float(v)) for v in out]


KEYS = numeric_keys()
SMALL_ARGS = [x for o in [*SMALL, "run.duration=2"] for x in ("-s", o)]


def answered_in_one_line(done) -> bool:
    return (
        "Traceback" not in done.stderr
        and done.returncode in (0, 2)
        and (done.returncode == 0 or (done.stderr.count("\n") == 1 and "error:" in done.stderr))
    )


def test_the_keys_are_the_scenarios_numbers():
    assert len(KEYS) >= 50 and {"estimator.lambda0", "field.lamp_height", "truth.memory_budget_mb"} <= set(KEYS)


@pytest.mark.parametrize("key", KEYS)
def test_each_key_at_each_extreme_is_refused_in_one_line_or_accepted(key):
    for value in EXTREMES:
        done = rac_in_process("lockstep", *SMALL_ARGS, "-s", f"{key}={value}", "--dry-run")
        assert answered_in_one_line(done), (key, value, done.returncode, done.stderr[-600:])


def test_pairs_of_keys_at_their_extremes_are_refused_in_one_line_or_accepted():
    pairs = list(itertools.combinations(KEYS, 2))[::7]  # a seventh of every pair: each key meets many others
    for (a, b), (u, v) in zip(pairs, itertools.cycle(itertools.product(EXTREMES[:6], repeat=2))):
        done = rac_in_process("lockstep", *SMALL_ARGS, "-s", f"{a}={u}", "-s", f"{b}={v}", "--dry-run")
        assert answered_in_one_line(done), (a, u, b, v, done.stderr[-600:])


BOUNDARY = [(k, v) for k in KEYS for v in accepted_extremes(k)]
DRAWN = st.tuples(st.sampled_from(KEYS), st.sampled_from(EXTREMES)) | st.sampled_from(BOUNDARY)


def test_the_boundaries_are_drawn_from_the_definitions():
    assert ("estimator.lambda0", "1e-10") in BOUNDARY and ("estimator.lambda0", "1000000.0") in BOUNDARY
    assert len(BOUNDARY) >= 60


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(first=DRAWN, second=st.none() | DRAWN)
def test_what_the_checks_accept_runs_and_ends_by_itself(first, second):
    """What passes the checks is run for real (2 simulated s): it ends, converged, at its limit or as a
    failure said in one line, never with a traceback."""
    overrides = [f"{k}={v}" for k, v in [first, *([second] if second else [])]]
    args = [x for o in overrides for x in ("-s", o)]
    if rac_in_process("lockstep", *SMALL_ARGS, *args, "--dry-run").returncode != 0:
        return  # refused in one line: the test above
    done = rac_in_process("lockstep", *SMALL_ARGS, *args)
    assert "Traceback" not in done.stderr and done.returncode in (0, 1, 3), (overrides, done.stderr[-800:])
    if done.returncode == 1:
        assert done.stderr.strip().splitlines()[-1].startswith("rac: error:"), (overrides, done.stderr[-800:])


@pytest.mark.parametrize(
    "text",
    [
        "algorithm.params." + ".".join(f"k{i}" for i in range(2000)) + " = 1\n",  # 2000 tables in a 16 KB file
        "[algorithm.params]\nx = " + "[" * 70 + "]" * 70 + "\n",
    ],
    ids=["dotted-key-2000-deep", "arrays-70-deep"],
)
def test_tables_nested_past_the_limit_are_one_line_and_status_2(tmp_path, text):
    path = tmp_path / "deep.toml"
    path.write_text(text)
    done = rac_in_process("config", str(path))
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "nested at most" in done.stderr, done.stderr
