"""``rac basis``: the per-size table, the figure, and what per_side = auto picks."""

from __future__ import annotations

from conftest import SMALL, rac_in_process


def test_rac_basis_prints_each_size_and_the_auto_choice(tmp_path):
    args = ["basis", "--sizes", "4,6", "--out", str(tmp_path)]
    for override in SMALL:
        args += ["-s", override]
    proc = rac_in_process(*args)
    assert proc.returncode == 0, proc.stderr
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| 4 |") or line.startswith("| 6 |")]
    assert [r.split("|")[2].strip() for r in rows] == ["16", "36"]
    eps = [float(r.split("|")[3]) for r in rows]
    assert eps[1] < eps[0]  # a finer basis fits the light field better
    assert "basis.per_side = auto picks 6 per side" in proc.stdout  # 5 is over 10% of the range, 6 is under
    assert (tmp_path / "basis.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| per side |" in (tmp_path / "basis.md").read_text()


def test_rac_basis_refuses_sizes_out_of_range():
    proc = rac_in_process("basis", "--sizes", "0-3")
    assert proc.returncode == 2 and "expected basis sizes from 1 to 60" in proc.stderr
