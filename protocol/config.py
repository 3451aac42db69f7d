"""The scenario: one tree of frozen dataclasses, loaded from TOML, validated on load.

Every parameter of a run lives here with its default and a one-line description. Unknown keys are
rejected, and every error names the key, what was expected and what was given.

>>> s = load_scenario(None, overrides=["robots.count=4"])
>>> s.robots.count
4
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from protocol.errors import ConfigError, Described

Vec2 = tuple[float, float]


def param(default: Any, doc: str, **bounds: float) -> Any:
    """A scenario field with its documentation and numeric bounds (ge, gt, le, lt)."""
    meta = {"doc": doc, **bounds}
    if isinstance(default, type) and dataclasses.is_dataclass(default):
        return field(default_factory=default, metadata=meta)
    return field(default=default, metadata=meta)


# ----------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class ConvergenceConfig:
    position_tol: float = param(0.005, "a run has converged when every max |p_i - C_hat_i| is below this", gt=0)
    consensus_tol: float = param(0.005, "... and the consensus spread max |a_i - a_j| is below this", gt=0)
    hold: float = param(1.0, "... for this long (simulated seconds), with every robot in cover", ge=0)


@dataclass(frozen=True)
class RunConfig:
    name: str = param("default", "a label for the scenario")
    seed: int = param(0, "seed of every random choice (start positions, noise, faults)", ge=0)
    algorithm: Literal["robust", "standard", "clairvoyant"] = param(
        "robust", "robust (this paper), standard (Schwager et al. 2009) or clairvoyant (true phi)")
    duration: float = param(60.0, "time limit in simulated seconds", gt=0)
    dt: float = param(0.05, "control and world tick in simulated seconds", gt=0, le=1)
    stop_on_convergence: bool = param(True, "end the run early once it has converged")
    convergence: ConvergenceConfig = param(ConvergenceConfig, "when a run counts as converged")


@dataclass(frozen=True)
class RegionConfig:
    vertices: tuple[Vec2, ...] = param(
        ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)),
        "the environment Q: a convex polygon, vertices counter-clockwise")


@dataclass(frozen=True)
class LampConfig:
    position: Vec2 = param((0.1, 0.2), "lamp position over Q")
    power: float = param(1.0, "relative lamp power", gt=0)


@dataclass(frozen=True)
class GaussianComponentConfig:
    mean: Vec2 = param((0.5, 0.5), "centre of the bump")
    sigma: float = param(0.1, "width of the bump", gt=0)
    weight: float = param(1.0, "height of the bump", gt=0)


@dataclass(frozen=True)
class FieldConfig:
    kind: Literal["lamps", "mixture", "raster", "samples"] = param(
        "lamps", "lamps (modelled light), mixture (Gaussian bumps), raster or samples (measured file)")
    floor: float = param(0.05, "phi = floor + (1 - floor) * v / max v, so phi > 0 and its peak is 1",
                         gt=0, lt=1)
    lamps: tuple[LampConfig, ...] = param(
        (LampConfig((0.10, 0.20), 1.0), LampConfig((0.20, 0.10), 0.8)),
        "point lamps; irradiance P h / (d^2 + h^2)^1.5 (inverse square with incidence cosine)")
    lamp_height: float = param(0.25, "height of the lamps above Q", gt=0)
    components: tuple[GaussianComponentConfig, ...] = param(
        (GaussianComponentConfig((0.25, 0.25), 0.1, 1.0), GaussianComponentConfig((0.7, 0.6), 0.15, 0.6)),
        "bumps of the mixture field")
    path: str = param("", "measured field file: .csv grid, .npy grid, .npz, or .csv of samples")
    npz_key: str = param("", "array in the .npz holding the grid (rows = y, columns = x)")
    npz_x_key: str = param("", "optional array in the .npz with the x coordinate of each column")
    npz_y_key: str = param("", "optional array in the .npz with the y coordinate of each row")
    columns: tuple[str, str, str] = param(("x", "y", "value"), "sample CSV columns for x, y and value")
    select: tuple[str, ...] = param((), "sample CSV row filters, each 'column=value'")
    extent: tuple[float, ...] = param((), "data extent (xmin, xmax, ymin, ymax); empty = from the data")


@dataclass(frozen=True)
class BasisConfig:
    per_side: int = param(15, "basis centres per side, on a regular grid over Q's bounding box", ge=1, le=60)
    sigma: float | Literal["auto"] = param("auto", "Gaussian width; auto = half the centre spacing")


@dataclass(frozen=True)
class RobotsConfig:
    count: int = param(10, "number of robots n", ge=1, le=200)
    initial: Literal["uniform", "positions"] = param(
        "uniform", "uniform: random in Q from the seed; positions: the list below")
    positions: tuple[Vec2, ...] = param((), "start positions when initial = positions")


@dataclass(frozen=True)
class EstimatorConfig:
    a_min: float = param(1e-3, "lower parameter bound", gt=0)
    a_max: float = param(1.0, "upper parameter bound", gt=0)
    lambda0: float = param(1e-6, "Lambda_0 = lambda0 * I", gt=0)
    gamma: float = param(5.0, "dead-zone (learning) gain", ge=0)
    zeta: float = param(5.0, "consensus gain", ge=0)
    adaptation_gain: float = param(1.0, "Gamma = adaptation_gain * I", gt=0)
    dead_zone: Literal["verbatim", "off"] = param("verbatim", "eq 12 as printed, or off (B(x) = x)")
    phi_eps_max: float | Literal["auto"] = param(
        "auto", "the robots' bound on |phi_eps|; auto = the LP's value verified on a fine grid")
    substep_courant: float = param(0.5, "adaptation sub-step: rate * h stays below this", gt=0, le=1.5)
    max_substeps: int = param(1000, "cap on adaptation sub-steps per tick (a long gap between observations, "
                                    "e.g. after a pause, needs many)", ge=1)


@dataclass(frozen=True)
class ControlConfig:
    gain: float = param(3.0, "k of eqs 9, 13 and 14", gt=0)
    v_max: float = param(0.2, "speed limit in partition and tour driving (cover is unsaturated)", gt=0)
    eps_partition: float = param(0.01, "partition ends within this distance of the centres' mean", gt=0)
    tdma_period: float = param(0.5, "Algorithm 2 period T, split into n slots", gt=0)
    tdma_offset: float = param(0.5, "where in its slot a robot broadcasts (fraction of the slot); the rest "
                                    "is guard time against clock skew", ge=0, lt=1)


@dataclass(frozen=True)
class SensorConfig:
    noise_std: float = param(0.0, "standard deviation of additive sensor noise", ge=0)
    samples_per_tick: int = param(1, "sensor readings along each tick's path segment", ge=1, le=16)


@dataclass(frozen=True)
class IntegrationConfig:
    resolution: int = param(200, "integration grid cells per side of Q's bounding box", ge=10, le=2000)


@dataclass(frozen=True)
class TruthConfig:
    lp_resolution: int = param(100, "grid per side for the L-infinity LP (eq 5)", ge=10, le=400)
    verify_resolution: int = param(400, "finer grid per side on which phi_eps_max is verified", ge=10, le=2000)
    kmeans_restarts: int = param(50, "restarts of weighted k-means for the near-global optimum", ge=1)
    metrics_interval: float = param(0.5, "simulated seconds between ground-truth samples", gt=0)
    cache_dir: str = param("", "where LP solutions are cached; empty = ~/.cache/rac or $RAC_CACHE_DIR")


@dataclass(frozen=True)
class NetworkConfig:
    connect: str = param("", "router endpoint to join (tcp/127.0.0.1:PORT or unixsock-stream/PATH); "
                             "empty = the launcher starts a router on a free loopback port")
    speedup: float = param(1.0, "simulated seconds per wall second in multi-process runs", gt=0, le=20)
    command_timeout: float = param(0.25, "the world zeroes a robot's command this long after it", gt=0)
    startup_timeout: float = param(60.0, "wall seconds to wait for every process to connect", gt=0)
    viz_interval: float = param(0.5, "simulated seconds between Foxglove scene and grid messages", gt=0)


@dataclass(frozen=True)
class ClockStepConfig:
    robot: int = param(0, "whose clock jumps", ge=0)
    at: float = param(0.0, "true time of the jump (s)", ge=0)
    jump: float = param(0.0, "seconds added to the clock (negative: it goes back)")


@dataclass(frozen=True)
class ClocksConfig:
    offset_max: float = param(0.0, "each robot's clock offset is drawn uniformly in [0, offset_max] s", ge=0)
    drift_ppm_max: float = param(0.0, "each robot's drift is drawn uniformly in [-d, d] ppm", ge=0)
    jitter: float = param(0.0, "standard deviation of each clock reading's noise (s)", ge=0)
    offsets: tuple[float, ...] = param((), "explicit offsets per robot (s), instead of drawn ones")
    drifts_ppm: tuple[float, ...] = param((), "explicit drifts per robot (ppm), instead of drawn ones")
    steps: tuple[ClockStepConfig, ...] = param((), "scheduled clock jumps")


@dataclass(frozen=True)
class PartitionConfig:
    kind: Literal["isolate", "cut-vertex", "bisection"] = param(
        "isolate", "isolate one robot; isolate a cut vertex of the start graph; or cut the team in two halves by x")
    robot: int = param(0, "the robot isolated (kind = isolate)", ge=0)
    start: float = param(0.0, "true time the partition begins (s)", ge=0)
    end: float = param(0.0, "true time it heals (s)", ge=0)
    members: tuple[int, ...] = param((), "the robots cut off from the others; filled in by the world from "
                                         "the start graph when empty")


@dataclass(frozen=True)
class ProcessFaultConfig:
    kind: Literal["pause", "crash"] = param("crash", "pause (SIGSTOP, then SIGCONT) or crash (SIGKILL) a robot")
    robot: int = param(0, "which robot", ge=0)
    at: float = param(0.0, "true time (s)", ge=0)
    duration: float = param(0.0, "pause: how long; crash: restart with fresh state after this long (0 = never)",
                            ge=0)


@dataclass(frozen=True)
class FaultsConfig:
    scope: Literal["flood", "robots"] = param(
        "flood", "which traffic the network faults hit: flood (Algorithm 2 only) or robots (states too)")
    loss: Literal["none", "bernoulli", "gilbert"] = param("none", "packet loss model at the receiver")
    loss_rate: float = param(0.0, "mean loss probability", ge=0, le=1)
    burst_length: float = param(1.0, "gilbert: mean length of a loss burst, in messages", ge=1)
    delay: Literal["none", "constant", "uniform", "exponential"] = param("none", "delay model")
    delay_mean: float = param(0.0, "mean delay (s)", ge=0)
    delay_jitter: float = param(0.0, "uniform: half-width of the delay's spread (s)", ge=0)
    duplicate_rate: float = param(0.0, "probability a message is delivered twice", ge=0, le=1)
    airtime: float = param(0.0, "TDMA collisions: two neighbours' broadcasts reaching a robot within this "
                                "many seconds of each other are both lost (0 = off)", ge=0)
    active_until: float = param(1e9, "true time after which the network faults stop: the fault-free tail in "
                                     "which the checkers judge liveness", ge=0)
    partitions: tuple[PartitionConfig, ...] = param((), "network partitions on a schedule")
    processes: tuple[ProcessFaultConfig, ...] = param((), "robot process pauses and crashes")


@dataclass(frozen=True)
class Scenario:
    run: RunConfig = param(RunConfig, "the run")
    region: RegionConfig = param(RegionConfig, "the environment")
    field: FieldConfig = param(FieldConfig, "the weighting function phi")
    basis: BasisConfig = param(BasisConfig, "the Gaussian basis (eq 4)")
    robots: RobotsConfig = param(RobotsConfig, "the robots")
    estimator: EstimatorConfig = param(EstimatorConfig, "the adaptation law (eqs 7-12)")
    control: ControlConfig = param(ControlConfig, "the control modes (Algorithm 1, eqs 13-14)")
    sensor: SensorConfig = param(SensorConfig, "the robots' sensor of phi")
    integration: IntegrationConfig = param(IntegrationConfig, "numerical integration")
    truth: TruthConfig = param(TruthConfig, "ground truth and theory")
    network: NetworkConfig = param(NetworkConfig, "the multi-process runtime")
    clocks: ClocksConfig = param(ClocksConfig, "each robot's clock (offset, drift, jitter, steps)")
    faults: FaultsConfig = param(FaultsConfig, "fault injection at the receivers, and process faults")


# ----------------------------------------------------------------------------- loading


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is bool:
        return "a boolean"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0]).removeprefix('a ').removeprefix('an ')}s"
        return f"a list of {len(args)} " + "/".join(_type_name(a).split(" ", 1)[-1] for a in args)
    if dataclasses.is_dataclass(tp):
        return "a table"
    return str(tp)


def _convert(value: Any, tp: Any, key: str) -> Any:
    """Convert a TOML value to the annotated type, or raise ConfigError naming the key."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(key, "a table", value)
        return _build(tp, value, key)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(tp):
            try:
                return _convert(value, option, key)
            except ConfigError:
                continue
        raise ConfigError(key, _type_name(tp), value)
    if origin is Literal:
        if value not in typing.get_args(tp) or isinstance(value, bool):
            raise ConfigError(key, _type_name(tp), value)
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, _type_name(tp), value)
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(key, _type_name(tp), value)
        return tuple(_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, "a boolean", value)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, "an integer", value)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, "a number", value)
        if not math.isfinite(value):
            raise ConfigError(key, "a finite number", value)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, "a string", value)
        return value
    raise TypeError(f"unsupported config type {tp!r} at {key}")  # a bug in this module, not input


def _check_bounds(value: Any, meta: typing.Mapping[str, Any], key: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    for name, test, words in (("ge", lambda v, b: v >= b, "at least"), ("gt", lambda v, b: v > b, "above"),
                              ("le", lambda v, b: v <= b, "at most"), ("lt", lambda v, b: v < b, "below")):
        bound = meta.get(name)
        if bound is not None and not test(value, bound):
            raise ConfigError(key, f"a value {words} {bound}", value)


def _build(cls: type, table: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in table:
        if name not in fields:
            where = f"{prefix}.{name}" if prefix else name
            raise ConfigError(where, "one of the keys " + ", ".join(sorted(fields)), Described("an unknown key"))
    kwargs = {}
    for name, value in table.items():
        key = f"{prefix}.{name}" if prefix else name
        converted = _convert(value, hints[name], key)
        _check_bounds(converted, fields[name].metadata, key)
        kwargs[name] = converted
    obj = cls(**kwargs)
    return obj


def _polygon_is_convex_ccw(vertices: tuple[Vec2, ...]) -> bool:
    n = len(vertices)
    area2 = 0.0
    for i in range(n):
        (x0, y0), (x1, y1), (x2, y2) = vertices[i], vertices[(i + 1) % n], vertices[(i + 2) % n]
        cross = (x1 - x0) * (y2 - y1) - (y1 - y0) * (x2 - x1)
        if cross <= 0:
            return False
        area2 += x0 * y1 - x1 * y0
    return area2 > 0


def validate_relations(s: Scenario) -> None:
    """Checks that involve more than one key."""
    if len(s.region.vertices) < 3 or not _polygon_is_convex_ccw(s.region.vertices):
        raise ConfigError("region.vertices", "a convex polygon of 3 or more vertices, counter-clockwise",
                          [list(v) for v in s.region.vertices])
    if s.estimator.a_min >= s.estimator.a_max:
        raise ConfigError("estimator.a_max", f"a value above estimator.a_min = {s.estimator.a_min}",
                          s.estimator.a_max)
    if isinstance(s.basis.sigma, float) and s.basis.sigma <= 0:
        raise ConfigError("basis.sigma", "'auto' or a positive number", s.basis.sigma)
    if isinstance(s.estimator.phi_eps_max, float) and s.estimator.phi_eps_max < 0:
        raise ConfigError("estimator.phi_eps_max", "'auto' or a number at least 0", s.estimator.phi_eps_max)
    if s.robots.initial == "positions" and len(s.robots.positions) != s.robots.count:
        raise ConfigError("robots.positions", f"{s.robots.count} positions (robots.count)",
                          len(s.robots.positions))
    if s.field.kind in ("raster", "samples") and not s.field.path:
        raise ConfigError("field.path", f"a file path when field.kind = {s.field.kind!r}", s.field.path)
    if s.field.kind == "lamps" and not s.field.lamps:
        raise ConfigError("field.lamps", "at least one lamp", [])
    if s.field.kind == "mixture" and not s.field.components:
        raise ConfigError("field.components", "at least one component", [])
    if s.field.extent and (len(s.field.extent) != 4 or s.field.extent[0] >= s.field.extent[1]
                           or s.field.extent[2] >= s.field.extent[3]):
        raise ConfigError("field.extent", "empty or (xmin, xmax, ymin, ymax) with min < max", s.field.extent)
    for i, item in enumerate(s.field.select):
        if "=" not in item or not item.split("=", 1)[0]:
            raise ConfigError(f"field.select[{i}]", "'column=value'", item)
    n = s.robots.count
    for name, values in (("clocks.offsets", s.clocks.offsets), ("clocks.drifts_ppm", s.clocks.drifts_ppm)):
        if values and len(values) != n:
            raise ConfigError(name, f"empty or {n} values (robots.count)", len(values))
    for key, items in (("clocks.steps", s.clocks.steps), ("faults.partitions", s.faults.partitions),
                       ("faults.processes", s.faults.processes)):
        for i, item in enumerate(items):
            if getattr(item, "robot", 0) >= n:
                raise ConfigError(f"{key}[{i}].robot", f"a robot id below robots.count = {n}", item.robot)
    for i, part in enumerate(s.faults.partitions):
        if part.end <= part.start:
            raise ConfigError(f"faults.partitions[{i}].end", f"a time after its start ({part.start})", part.end)
    if s.faults.loss != "none" and s.faults.loss_rate >= 1.0 and s.faults.loss == "gilbert":
        raise ConfigError("faults.loss_rate", "below 1 for the gilbert model", s.faults.loss_rate)
    if s.run.dt > s.run.duration:
        raise ConfigError("run.dt", f"a tick no longer than run.duration = {s.run.duration}", s.run.dt)


def _set_path(table: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = table
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(dotted, "a key inside a table", part)
        node = child
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """``key.sub=value``: the value is read as TOML, or taken as a bare string if it is not TOML."""
    if "=" not in text:
        raise ConfigError(text, "an override of the form key.sub=value", text)
    key, raw = (part.strip() for part in text.split("=", 1))
    if not key:
        raise ConfigError(text, "an override of the form key.sub=value", text)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def scenario_from_dict(table: dict[str, Any]) -> Scenario:
    scenario = _build(Scenario, table, "")
    validate_relations(scenario)
    return scenario


def load_scenario(path: str | Path | None, overrides: typing.Sequence[str] = ()) -> Scenario:
    """Read a scenario file (or the defaults when path is None) and apply ``key=value`` overrides."""
    table: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(str(p), "a readable scenario file", Described(exc.strerror or str(exc))) from None
        try:
            table = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(str(p), "valid TOML", Described(str(exc))) from None
    for text in overrides:
        key, value = parse_override(text)
        _set_path(table, key, value)
    return scenario_from_dict(table)


def replace_in(scenario: Scenario, **changes: Any) -> Scenario:
    """A copy with dotted keys changed, validated: ``replace_in(s, **{"run.seed": 3})``."""
    table = scenario_to_dict(scenario)
    for key, value in changes.items():
        _set_path(table, key, value)
    return scenario_from_dict(table)


# ----------------------------------------------------------------------------- writing


def scenario_to_dict(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: scenario_to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [scenario_to_dict(v) for v in obj]
    return obj


def scenario_to_json(scenario: Scenario) -> str:
    return json.dumps(scenario_to_dict(scenario), sort_keys=True)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def scenario_to_toml(scenario: Scenario, *, with_docs: bool = True) -> str:
    """The resolved scenario as TOML, each key with its one-line description."""
    lines: list[str] = []

    def emit(obj: Any, prefix: str) -> None:
        scalars, tables = [], []
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            (tables if dataclasses.is_dataclass(value) else scalars).append((f, value))
        if prefix:
            lines.append(f"\n[{prefix}]")
        for f, value in scalars:
            if with_docs:
                lines.append(f"# {f.metadata.get('doc', '')}")
            lines.append(f"{f.name} = {_toml_value(scenario_to_dict(value))}")
        for f, value in tables:
            emit(value, f"{prefix}.{f.name}" if prefix else f.name)

    emit(scenario, "")
    return "\n".join(lines).lstrip("\n") + "\n"
