"""The three rooms: protocol imports nothing of ours; agents imports only protocol; world never imports
the robot's runtime. A robot cannot know the true weighting function."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = {"agents", "world", "protocol"}


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
    return {name for name in found if name.split(".")[0] in OURS}


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("path", modules("protocol"), ids=lambda p: p.name)
def test_protocol_imports_nothing_of_ours(path):
    assert {m for m in imports(path) if not m.startswith("protocol")} == set()


@pytest.mark.parametrize("path", modules("agents"), ids=lambda p: p.name)
def test_agents_import_only_protocol(path):
    assert {m for m in imports(path) if m.split(".")[0] == "world"} == set()


RUNTIME = {"agents.runtime", "agents.__main__"}


@pytest.mark.parametrize("path", modules("world"), ids=lambda p: p.name)
def test_world_uses_only_the_pure_math_of_agents(path):
    assert imports(path) & RUNTIME == set()


def test_the_checker_itself_can_fail(tmp_path):
    planted = tmp_path / "bad.py"
    planted.write_text("import world.sim.truth\nfrom agents.runtime import x\n")
    assert imports(planted) == {"world.sim.truth", "agents.runtime"}
