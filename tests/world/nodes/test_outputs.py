"""Where runs write: checked before any work (one line, exit 2), created exclusively when the work starts,
so that no run replaces another's output."""

from __future__ import annotations

import pytest
from conftest import SMALL, rac_in_process

from protocol.errors import ConfigError, RuntimeFailure
from world.nodes.outputs import check_new_file, check_run_outputs, claim_run, create_exclusive, run_outputs

SMALL_ARGS = [x for o in SMALL for x in ("-s", o)]


def test_a_second_run_of_an_id_is_refused_before_it_starts(tmp_path):
    (tmp_path / "same.mcap").write_bytes(b"the first run's log")
    done = rac_in_process("run", "--logs", str(tmp_path), "--run-id", "same", *SMALL_ARGS, "--dry-run")
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "--run-id: expected an id no run in" in done.stderr and "same.mcap exists" in done.stderr
    assert (tmp_path / "same.mcap").read_bytes() == b"the first run's log"


@pytest.mark.parametrize("taken", [".mcap", ".toml", ".d"])
def test_any_output_of_the_id_takes_it(tmp_path, taken):
    path = tmp_path / f"r1{taken}"
    path.mkdir() if taken == ".d" else path.write_text("x")
    with pytest.raises(ConfigError, match="--run-id"):
        check_run_outputs(tmp_path, "r1")
    check_run_outputs(tmp_path, "r2")  # another id is free


def test_two_runs_that_both_passed_the_check_cannot_both_claim_the_id(tmp_path):
    check_run_outputs(tmp_path, "raced")
    check_run_outputs(tmp_path, "raced")  # the second started before the first made anything
    claim_run(tmp_path, "raced")
    with pytest.raises(RuntimeFailure, match="run id 'raced' is taken"):
        claim_run(tmp_path, "raced")
    log, _, _ = run_outputs(tmp_path, "raced")
    with create_exclusive(log) as handle:
        handle.write(b"first")
    with pytest.raises(RuntimeFailure, match="nothing was replaced"):
        create_exclusive(log)
    assert log.read_bytes() == b"first"


def test_logs_that_name_a_file_or_an_unwritable_place_are_refused_in_one_line(tmp_path):
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder")
    for logs in (a_file, a_file / "below", "/proc/rac-logs"):
        done = rac_in_process("run", "--logs", str(logs), *SMALL_ARGS, "--dry-run")
        assert done.returncode == 2 and done.stderr.startswith("rac: error: --logs: expected a folder"), done.stderr


def test_a_lockstep_log_is_never_replaced_and_not_a_folder(tmp_path):
    existing = tmp_path / "x.mcap"
    existing.write_bytes(b"kept")
    for log in (existing, tmp_path):
        done = rac_in_process("lockstep", *SMALL_ARGS, "--log", str(log), "--dry-run")
        assert done.returncode == 2 and "--log: expected a path where nothing is yet" in done.stderr, done.stderr
    assert existing.read_bytes() == b"kept"
    with pytest.raises(ConfigError, match="--log"):
        check_new_file(existing, "--log")
    check_new_file(tmp_path / "a-folder-made-at-the-start" / "x.mcap", "--log")  # a folder to make is fine


def test_a_run_id_with_a_control_character_is_refused(tmp_path):
    for bad in ("abc\n", "a\tb", "\u00e9", "", "a" * 65, "../x"):
        done = rac_in_process("run", "--logs", str(tmp_path), "--run-id", bad, *SMALL_ARGS, "--dry-run")
        assert done.returncode == 2 and done.stderr.count("\n") == 1 and "run id" in done.stderr, (bad, done.stderr)
