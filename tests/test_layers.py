"""The layout's rules, checked on every import of every module (the layer rules the README states).

    protocol            imports nothing of ours
    agents              imports protocol only; a robot never sees the world
    world.sim           protocol, the pure math of agents, world.sim
    world.analysis      protocol, agents' math, world.sim but not its runner, world.analysis
    world.nodes         protocol, agents' math, world.sim but not its runner, world.nodes
    world.experiments   anything but the CLI
    world.cli           anything; nothing imports it

The robot's runtime (agents.runtime, agents.__main__) is imported by no one: robots are processes.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("agents", "world", "protocol")
RUNTIME = ("agents.runtime", "agents.__main__")
RUNNER = ("world.sim.lockstep",)

# room -> (allowed prefixes, forbidden modules within them)
RULES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "protocol": (("protocol",), ()),
    "agents": (("protocol", "agents"), ()),
    "world.sim": (("protocol", "agents", "world.sim"), RUNTIME),
    "world.analysis": (("protocol", "agents", "world.sim", "world.analysis"), RUNTIME + RUNNER),
    "world.nodes": (("protocol", "agents", "world.sim", "world.nodes"), RUNTIME + RUNNER),
    "world.experiments": (
        ("protocol", "agents", "world.sim", "world.analysis", "world.nodes", "world.experiments"),
        RUNTIME,
    ),
    "world.cli": (OURS, RUNTIME),
    "world": (("world",), RUNTIME),  # the package's face names its rooms and imports none of them
}


def imports(path: Path) -> set[str]:
    """Our modules that ``path`` imports, anywhere in it (inside functions too)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
            found |= {f"{node.module}.{alias.name}" for alias in node.names}  # from world.sim import lockstep
        elif isinstance(node, ast.Assign) and isinstance(node.value, ast.Dict) and _names_exports(node):
            found |= {v.value for v in node.value.values if isinstance(v, ast.Constant) and isinstance(v.value, str)}
    return {name for name in found if name.split(".")[0] in OURS}


def _names_exports(node: ast.Assign) -> bool:
    """``_EXPORTS = {name: module}``: a package's lazy names (protocol.lazy_exports), imported when first used."""
    return any(isinstance(t, ast.Name) and t.id == "_EXPORTS" for t in node.targets)


def room_of(module: str) -> str | None:
    for room in sorted(RULES, key=len, reverse=True):
        if module == room or module.startswith(room + "."):
            return room
    return None


def within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def violations(module: str, imported: set[str]) -> list[str]:
    room = room_of(module)
    assert room is not None, f"{module} is in no room of the layout"
    allowed, forbidden = RULES[room]
    out = []
    for name in sorted(imported):
        if within(name, forbidden):
            out.append(f"{module} imports {name} (forbidden in {room})")
        elif within(name, ("world.cli",)) and not within(module, ("world.cli",)):
            out.append(f"{module} imports the CLI")
        elif not within(name, allowed):
            out.append(f"{module} imports {name} (outside {room}'s layers: {', '.join(allowed)})")
    return out


def modules() -> list[tuple[str, Path]]:
    out = []
    for package in OURS:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out.append((".".join(p for p in parts if p != "__init__"), path))
    return out


@pytest.mark.parametrize("module, path", modules(), ids=lambda x: x if isinstance(x, str) else "")
def test_every_module_imports_only_what_its_layer_may(module, path):
    assert violations(module, imports(path)) == []


def test_the_checker_fails_on_planted_wrong_way_imports(tmp_path):
    planted = tmp_path / "bad.py"
    planted.write_text(
        "import world.sim.truth\nfrom agents.runtime import RobotAgent\nfrom world import cli\n"
        "def f():\n    from world.nodes.launcher import Launcher\n"
        '_EXPORTS = {"Lockstep": "world.sim.lockstep"}\n'
    )
    found = imports(planted)
    assert {"world.sim.truth", "agents.runtime", "world.cli", "world.nodes.launcher", "world.sim.lockstep"} <= found
    assert violations("protocol.x", {"world.sim.truth"}) == [
        "protocol.x imports world.sim.truth (outside protocol's layers: protocol)"
    ]
    assert violations("agents.core", {"world.sim.truth"})  # a robot may not see the world
    assert violations("world.sim.model", {"world.nodes.launcher"})  # sim never imports nodes
    assert violations("world.analysis.plots", {"world.sim.lockstep"})  # analysis never runs the simulation
    assert violations("world.analysis.plots", {"world.nodes.launcher"})
    assert violations("world.nodes.launcher", {"world.analysis.runlog"})
    assert violations("world.experiments.study", {"world.cli"})  # nothing imports the CLI
    assert violations("world.sim.truth", {"agents.runtime"})  # the robot's runtime is a process
    assert violations("world.sim.truth", {"agents.geometry"}) == []


# ----------------------------------------------------------------------------- sizes

MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80


def oversized(source: str, name: str) -> list[str]:
    """What in one source file is too big to hold in one's head: the file, or any function in it."""
    found = []
    lines = source.count("\n") + (0 if source.endswith("\n") else 1)
    if lines > MAX_FILE_LINES:
        found.append(f"{name}: {lines} lines (at most {MAX_FILE_LINES})")
    for node in ast.walk(ast.parse(source, filename=name)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            length = node.end_lineno - node.lineno + 1
            if length > MAX_FUNCTION_LINES:
                found.append(f"{name}:{node.lineno} {node.name}: {length} lines (at most {MAX_FUNCTION_LINES})")
    return found


def test_no_source_file_or_function_is_too_big():
    sources = sorted(p for room in (*OURS, "tests") for p in (ROOT / room).rglob("*.py") if ".venv" not in p.parts)
    assert len(sources) > 50
    assert [problem for p in sources for problem in oversized(p.read_text(), str(p.relative_to(ROOT)))] == []


def test_the_size_rule_fails_on_planted_giants():
    giant = "def f():\n" + "    x = 1\n" * 90
    assert oversized(giant, "f.py") == [f"f.py:1 f: 91 lines (at most {MAX_FUNCTION_LINES})"]
    assert oversized("x = 1\n" * 501, "big.py") == [f"big.py: 501 lines (at most {MAX_FILE_LINES})"]
    assert oversized("x = 1\n" * 500, "ok.py") == []
