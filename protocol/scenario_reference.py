"""The scenario reference (docs/scenarios.md), written from the scenario's own definitions: every key with
its type, default, unit, bounds and meaning. ``rac config --reference`` prints it; a test fails when the
page in docs/ is not what it prints."""

from __future__ import annotations

import json
import typing

from protocol.config import _bounds, _hints, _type_name
from protocol.scenario import Scenario, Section

UNITS = {
    "run.duration": "s", "run.dt": "s", "run.convergence.position_tol": "length", "run.convergence.hold": "s",
    "region.vertices": "length", "field.lamps.position": "length", "field.lamp_height": "length",
    "field.components.mean": "length", "field.components.sigma": "length", "basis.sigma": "length",
    "control.gain": "1/s", "control.v_max": "length/s", "control.eps_partition": "length",
    "control.tdma_period": "s", "truth.kmeans_budget_s": "s (wall)", "truth.metrics_interval": "s",
    "truth.memory_budget_mb": "MB", "network.command_timeout": "s (wall)", "network.startup_timeout": "s (wall)",
    "network.viz_interval": "s", "clocks.steps.at": "s", "clocks.steps.jump": "s", "clocks.offset_max": "s",
    "clocks.drift_ppm_max": "ppm", "clocks.jitter": "s", "clocks.offsets": "s", "clocks.drifts_ppm": "ppm",
    "faults.delay_mean": "s", "faults.delay_jitter": "s", "faults.airtime": "s", "faults.active_until": "s",
    "faults.burst_length": "messages", "faults.partitions.start": "s", "faults.partitions.end": "s",
    "faults.processes.at": "s", "faults.processes.duration": "s", "robots.positions": "length",
    "field.extent": "data units", "network.speedup": "simulated s per wall s",
}  # fmt: skip
"""Units of the keys that have one (times are simulated seconds unless marked wall; lengths are Q's units)."""

_SYMBOLS = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}


def _default(value: object) -> str:
    if isinstance(value, Section):
        return "(table)"
    if isinstance(value, tuple) and value and isinstance(value[0], Section):
        return f"{len(value)} tables"
    text = json.dumps(value if not isinstance(value, tuple) else list(value))
    return text if len(text) <= 40 else text[:37] + "..."


def _rows(cls: type, prefix: str = "") -> list[tuple[str, str, str, str, str, str]]:
    rows = []
    defaults = cls()
    for name, tp in _hints(cls).items():
        key = f"{prefix}{name}"
        bare, bounds, text = _bounds(tp)
        inner = typing.get_args(bare)[0] if typing.get_origin(bare) is tuple and typing.get_args(bare) else None
        limits = ", ".join(f"{_SYMBOLS[k]} {v:g}" for k, v in bounds.items())
        if isinstance(bare, type) and issubclass(bare, Section):
            rows.append((key, "table", "", "", "", text))
            rows += _rows(bare, f"{key}.")
            continue
        rows.append((key, _type_name(tp), _default(getattr(defaults, name)), UNITS.get(key, ""), limits, text))
        if isinstance(inner, type) and issubclass(inner, Section):  # a list of tables: their keys
            rows += _rows(inner, f"{key}.")
    return rows


def reference_markdown() -> str:
    """The page: one table per top-level table of the scenario."""
    out = [
        "# Scenario reference",
        "",
        "Every key of a scenario, written by `rac config --reference` from the scenario's own definitions",
        "(`protocol/scenario.py`); a test fails when this page is not what it prints. A scenario file is TOML with",
        "these tables; `-s KEY=VALUE` overrides one key. `rac config` prints a scenario with every key documented.",
        "Times are simulated seconds unless marked wall; lengths are in Q's units.",
    ]
    for name, tp in _hints(Scenario).items():
        _, _, text = _bounds(tp)
        out += [
            "",
            f"## [{name}]: {text}",
            "",
            "| key | type | default | unit | bounds | meaning |",
            "|---|---|---|---|---|---|",
        ]
        for key, kind, default, unit, limits, meaning in _rows(_bounds(tp)[0], f"{name}."):
            cells = [f"`{key}`", kind, f"`{default}`" if default else "", unit, limits, meaning]
            out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(out) + "\n"
