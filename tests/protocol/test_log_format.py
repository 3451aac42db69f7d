"""Versioned logs: the header names the writer and its version, the first metadata record the log format,
and every log tool refuses a format it does not read in one line that names both formats."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from conftest import rac_in_process
from mcap.writer import Writer

from protocol.errors import LogReadError
from protocol.reading import scan_log
from protocol.version import LOG_FORMAT, VERSION
from world.analysis.runlog import read_run


def test_the_header_names_the_writer_and_the_first_record_the_format(lockstep_log):
    log = scan_log(lockstep_log, lambda message, log: None)
    assert (log.profile, log.library, log.log_format) == ("rac", f"rac {VERSION}", LOG_FORMAT)
    assert log.metadata["rac"] == {"log_format": str(LOG_FORMAT), "writer": f"rac {VERSION}"}
    run = read_run(lockstep_log)
    assert (run.writer, run.log_format) == (f"rac {VERSION}", LOG_FORMAT)


def _log(path: Path, library: str, fmt: str | None, *, message: bytes = b'{"reason": "done"}') -> Path:
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="rac", library=library)
    if fmt is not None:
        w.add_metadata("rac", {"log_format": fmt, "writer": library})
    w.add_metadata("scenario", {"toml": "", "json": "{}"})
    sid = w.register_schema(name="rac.Stop", encoding="jsonschema", data=b"{}")
    cid = w.register_channel(topic="/control/stop", message_encoding="json", schema_id=sid)
    w.add_message(channel_id=cid, log_time=1_700_000_000_000_000_000, publish_time=1, sequence=0, data=message)
    w.finish()
    path.write_bytes(buf.getvalue())
    return path


CASES = [
    ("rac", None, "a rac log in format 1 (written by rac 0.1)", "record the run again"),  # what rac 0.1 wrote
    ("rac 9.0.0", "3", "a rac log in format 3 (written by rac 9.0.0)", "read it with a rac that reads its format"),
    ("rac 0.2.0", None, "a rac log in a format it does not name", "read it with a rac"),
    ("rac 0.2.0", "\u00b2", "a rac log in a format it does not name", "read it with a rac"),
    ("rac\n0.2", "-1", "(written by rac?0.2)", "read it with a rac"),
]


@pytest.mark.parametrize("library, fmt, said, advice", CASES)
def test_a_log_of_another_format_is_refused_in_one_line_naming_both(tmp_path, library, fmt, said, advice):
    path = _log(tmp_path / "other.mcap", library, fmt)
    with pytest.raises(LogReadError) as info:
        read_run(path)
    text = str(info.value)
    assert said in text and f"rac {VERSION} reads log format {LOG_FORMAT}" in text and advice in text
    assert "\n" not in text
    for command in (["inspect"], ["check"], ["plot", "--out", str(tmp_path / "figs")]):
        done = rac_in_process(command[0], str(path), *command[1:])
        assert done.returncode == 2, (command, done.stdout, done.stderr)
        assert done.stderr.strip().splitlines() == [f"rac: error: {text}"] and "Traceback" not in done.stderr
        assert not (tmp_path / "figs").exists()


def test_one_version_defined_once_is_what_the_package_and_rac_version_say():
    from importlib.metadata import version

    assert version("robust-adaptive-coverage") == VERSION
    done = rac_in_process("--version")
    assert (done.returncode, done.stdout) == (0, f"rac {VERSION} (log format {LOG_FORMAT})\n")
