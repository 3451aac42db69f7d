"""Field files and cache entries as a careless or hostile user leaves them: each kind of field file
mutated (NaN, infinity, wrong dtype, truncation, corruption, degenerate geometry, a FIFO, a folder), and
each cache entry replaced by something that is not one. A field file is refused in one line with exit 2
before any work; a cache entry is computed again, with a warning, and never blamed on the scenario."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL, rac_in_process

SMALL_ARGS = [x for o in [*SMALL, "run.duration=1"] for x in ("-s", o)]


def _npy(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=True)
    return buf.getvalue()


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


GOOD = np.outer(np.linspace(0.1, 1, 8), np.linspace(0.2, 1, 9))
RASTERS = {
    "nan.npy": _npy(np.where(GOOD > 0.5, np.nan, GOOD)),
    "inf.npy": _npy(np.where(GOOD > 0.5, np.inf, GOOD)),
    "strings.npy": _npy(GOOD.astype(str)),
    "records.npy": _npy(np.zeros((4, 4), dtype=[("a", "f8"), ("b", "i4")])),
    "booleans.npy": _npy(GOOD > 0.5),
    "objects.npy": _npy(np.array([[object()] * 3] * 3, dtype=object)),  # a pickle: never loaded
    "line.npy": _npy(GOOD[0]),
    "empty.npy": _npy(np.zeros((0, 0))),
    "truncated.npy": _npy(GOOD)[:100],
    "garbage.npy": b"\x93NUMPY garbage" * 10,
    "zero.npy": _npy(np.zeros((5, 5))),
    "corrupt.npz": b"PK\x03\x04" + os.urandom(200),
    "truncated.npz": _npz(phi=GOOD)[:150],
    "nan-x.npz": _npz(phi=GOOD, x=np.r_[np.nan, np.linspace(0, 1, 8)], y=np.linspace(0, 1, 8)),
    "backwards-x.npz": _npz(phi=GOOD, x=np.linspace(1, 0, 9), y=np.linspace(0, 1, 8)),
    "huge-x.npz": _npz(phi=GOOD, x=np.linspace(0, 1e300, 9), y=np.linspace(0, 1, 8)),
    "text.csv": b"a,b\nc,d\n",
    "nan.csv": b"1,2\n3,nan\n",
    "latin1.csv": b"1,2\n3,\xe9\n",
}
SAMPLES = {
    "collinear.csv": "x,y,value\n0,0,1\n0.5,0.5,2\n1,1,3\n",
    "duplicates.csv": "x,y,value\n0,0,1\n0,0,2\n0,0,3\n0,0,4\n",
    "same-columns.csv": "x,y,value\n0,0,1\n1,1,2\n2,2,3\n3,3,4\n",
    "huge-span.csv": "x,y,value\n0,0,1\n1e300,0,2\n0,1e300,3\n",
    "tiny-span.csv": "x,y,value\n0,0,1\n1e-300,0,2\n0,1e-300,3\n",
    "nan.csv": "x,y,value\n0,0,1\n1,0,nan\n0,1,3\n",
    "inf.csv": "x,y,value\n0,0,1\ninf,0,2\n0,1,3\n",
    "two-rows.csv": "x,y,value\n0,0,1\n1,0,2\n",
    "no-value.csv": "x,y\n0,0\n1,0\n0,1\n",
    "words.csv": "x,y,value\n0,0,one\n1,0,2\n0,1,3\n",
    "over-the-field-limit.csv": "x,y,value\n0,0,1\n1,0," + "9" * 200_000 + "\n0,1,3\n",
    "header-only.csv": "x,y,value\n",
    "empty.csv": "",
}


def _refused(kind: str, path: Path, *extra: str):
    done = rac_in_process(
        "lockstep", *SMALL_ARGS, "-s", f"field.kind={kind}", "-s", f"field.path='{path}'", *extra, "--dry-run"
    )
    assert "Traceback" not in done.stderr, (path.name, done.stderr)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "error:" in done.stderr, (path.name, done.stderr)
    return done.stderr


@pytest.mark.parametrize("name", sorted(RASTERS))
def test_a_mutated_raster_is_refused_in_one_line_before_any_work(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(RASTERS[name])
    extra = ["-s", "field.npz_key=phi"] if name.endswith(".npz") else []
    if name.endswith("-x.npz"):
        extra += ["-s", "field.npz_x_key=x", "-s", "field.npz_y_key=y"]
    said = _refused("raster", path, *extra)
    if name == "objects.npy":
        assert "pickle" in said.lower() or "expected numbers" in said  # never unpickled


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_a_mutated_sample_file_is_refused_in_one_line_before_any_work(tmp_path, name):
    path = tmp_path / name
    path.write_text(SAMPLES[name])
    _refused("samples", path)


@pytest.mark.parametrize("kind", ["raster", "samples"])
def test_a_fifo_a_folder_or_nothing_in_place_of_a_field_file_is_refused(tmp_path, kind):
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    for path in (fifo, tmp_path, tmp_path / "absent.csv"):
        assert "field.path" in _refused(kind, path)


def test_a_good_raster_and_good_samples_are_accepted(tmp_path):
    raster, samples = tmp_path / "good.npy", tmp_path / "good.csv"
    raster.write_bytes(_npy(GOOD))
    samples.write_text("x,y,value\n0,0,1\n1,0,2\n0,1,3\n1,1,4\n")
    for kind, path in (("raster", raster), ("samples", samples)):
        done = rac_in_process(
            "lockstep", *SMALL_ARGS, "-s", f"field.kind={kind}", "-s", f"field.path='{path}'", "--dry-run"
        )
        assert done.returncode == 0, done.stderr


# ----------------------------------------------------------------------------- cache entries


def _entries(cache: Path) -> list[Path]:
    return sorted(p for p in cache.iterdir() if p.name.startswith(("lp-", "kmeans-")))


HOSTILE_ENTRIES = {
    "a FIFO": None,
    "a folder": "dir",
    "truncated": b"PK\x03\x04\x14\x00",
    "a .npy": _npy(np.zeros(3)),
    "the wrong shape": _npz(a=np.ones(7), eps=np.array(0.01), centres=np.ones((2, 2)), cost=np.array(1.0)),
    "NaN": _npz(a=np.full(36, np.nan), eps=np.array(np.nan), centres=np.full((4, 2), np.nan), cost=np.array(np.nan)),
    "out of bounds": _npz(a=np.full(36, 1e9), eps=np.array(-1.0), centres=np.ones((4, 2)), cost=np.array(-5.0)),
}


@pytest.mark.parametrize("what", sorted(HOSTILE_ENTRIES))
def test_a_cache_entry_that_is_not_one_is_computed_again_with_a_warning(tmp_path, what, caplog):
    cache = tmp_path / "cache"
    args = [*SMALL_ARGS, "-s", f"truth.cache_dir='{cache}'", "--json"]
    first = rac_in_process("lockstep", *args)
    assert first.returncode in (0, 3), first.stderr
    entries = _entries(cache)
    assert {p.name.split("-")[0] for p in entries} == {"lp", "kmeans"}
    for entry in entries:
        entry.unlink()
        content = HOSTILE_ENTRIES[what]
        if content is None:
            os.mkfifo(entry)
        elif content == "dir":
            entry.mkdir()
        else:
            entry.write_bytes(content)
    with caplog.at_level("WARNING"):
        again = rac_in_process("lockstep", *args)
    assert again.returncode == first.returncode and "Traceback" not in again.stderr, again.stderr
    assert again.stdout == first.stdout  # the same run: recomputed, not blamed on the scenario
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("computing it again" in w for w in warned), warned


def test_a_cache_folder_that_cannot_be_written_leaves_the_run_to_compute_and_say_so(tmp_path, caplog):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache folder should be")
    with caplog.at_level("WARNING"):
        done = rac_in_process("lockstep", *SMALL_ARGS, "-s", f"truth.cache_dir='{blocker}'", "--json")
    assert done.returncode in (0, 3) and "Traceback" not in done.stderr, done.stderr
    assert any("could not cache" in r.getMessage() for r in caplog.records)
