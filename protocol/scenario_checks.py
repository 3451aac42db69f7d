"""The checks of a scenario that involve more than one key, or more than its types say: the region's
shape, the start positions inside it, the relations between times, and the memory a run's truth would
take (estimated before it is computed, refused over ``truth.memory_budget_mb``)."""

import math

from protocol.errors import ConfigError, Described
from protocol.scenario import DRIFT_PPM_MAX, SIGMA_WIDTHS, Scenario, Vec2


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


COORDINATE_MAX = 1e6  # |x|, |y| of Q's vertices: squares of larger ones overflow in the geometry and the fields
ASPECT_MAX = 1e4  # Q's bounding box: its long side at most this many times its short side
FILL_MIN = 1e-4  # Q's area at least this share of its bounding box's (a sliver has no cells)
AUTO_PER_SIDE_MAX = 40  # basis.per_side = auto picks at most this


def resolve_estimates(s: Scenario) -> list[tuple[str, float, str]]:
    """What resolving ``s`` takes at its largest, in bytes, and the key that sets it: the L-infinity LP's
    dense basis matrix over its sample points (three copies as it is built), the field evaluated with every
    lamp or bump at once on the largest grid, and Q's point-in-polygon test on it."""
    xs, ys = zip(*s.region.vertices)
    width, height = max(xs) - min(xs), max(ys) - min(ys)
    aspect = max(width, height) / max(min(width, height), 1e-300)
    per_side = AUTO_PER_SIDE_MAX if s.basis.per_side == "auto" else s.basis.per_side
    m = per_side**2
    t, res = s.truth, s.integration.resolution
    edge_points = 4 * min(aspect, ASPECT_MAX) * max(t.lp_resolution, t.verify_resolution)
    lp_points = (t.lp_resolution + 1) ** 2 + edge_points
    largest = max((t.verify_resolution + 1) ** 2, res**2) + edge_points
    sources = {"lamps": len(s.field.lamps), "mixture": len(s.field.components)}.get(s.field.kind, 1)
    source_key = {"lamps": "field.lamps", "mixture": "field.components"}.get(s.field.kind, "truth.verify_resolution")
    return [
        ("the LP's basis matrix", 3 * 8 * lp_points * (m + 1), "truth.lp_resolution"),
        ("the field on the verification grid", 24 * largest * sources, source_key),
        ("Q's test on the verification grid", 16 * largest * len(s.region.vertices), "region.vertices"),
    ]


def check_budgets(s: Scenario) -> None:
    """ConfigError, naming the key to change and the figure, if resolving ``s`` would take more memory than
    ``truth.memory_budget_mb``."""
    budget = s.truth.memory_budget_mb * 2**20
    for what, size, key in resolve_estimates(s):
        if size > budget:
            raise ConfigError(
                key,
                f"a scenario whose resolve fits truth.memory_budget_mb = {s.truth.memory_budget_mb:g} MB",
                Described(f"{what} alone needs about {size / 2**20:,.0f} MB (change {key}, or raise the budget)"),
            )


def _inside_convex(vertices: tuple[Vec2, ...], p: Vec2) -> bool:
    """``p`` in the counter-clockwise convex polygon (its boundary included, to a millionth of its width)."""
    xs, ys = zip(*vertices)
    slack = 1e-6 * max(max(xs) - min(xs), max(ys) - min(ys))
    for (x0, y0), (x1, y1) in zip(vertices, (*vertices[1:], vertices[0])):
        length = math.hypot(x1 - x0, y1 - y0)
        if length and ((x1 - x0) * (p[1] - y0) - (y1 - y0) * (p[0] - x0)) / length < -slack:
            return False
    return True


def _check_region(vertices: tuple[Vec2, ...]) -> None:
    xs, ys = zip(*vertices)
    width, height = max(xs) - min(xs), max(ys) - min(ys)
    if min(width, height) * ASPECT_MAX < max(width, height) or min(width, height) <= 0:
        raise ConfigError(
            "region.vertices", f"a region whose box is at most {ASPECT_MAX:g} times longer than wide",
            Described(f"a box of {width:g} x {height:g}"),
        )  # fmt: skip
    area = 0.5 * sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(vertices, (*vertices[1:], vertices[0])))
    if area < FILL_MIN * width * height:
        raise ConfigError(
            "region.vertices", f"a region filling at least {FILL_MIN:g} of its bounding box",
            Described(f"an area of {area:g} in a box of {width * height:g}"),
        )  # fmt: skip


def validate_relations(s: Scenario) -> None:
    """Checks that involve more than one key."""
    for i, vertex in enumerate(s.region.vertices):
        if any(abs(c) > COORDINATE_MAX for c in vertex):
            raise ConfigError(f"region.vertices[{i}]", f"coordinates within +-{COORDINATE_MAX:g}", list(vertex))
    if len(s.region.vertices) < 3 or not _polygon_is_convex_ccw(s.region.vertices):
        raise ConfigError(
            "region.vertices",
            "a convex polygon of 3 or more vertices, counter-clockwise",
            [list(v) for v in s.region.vertices],
        )
    _check_region(s.region.vertices)
    if s.estimator.a_min >= s.estimator.a_max:
        raise ConfigError("estimator.a_max", f"a value above estimator.a_min = {s.estimator.a_min}", s.estimator.a_max)
    if isinstance(s.basis.per_side, int) and not 1 <= s.basis.per_side <= 60:
        raise ConfigError("basis.per_side", "'auto' or an integer from 1 to 60", s.basis.per_side)
    if isinstance(s.basis.sigma, float):
        if s.basis.sigma <= 0:
            raise ConfigError("basis.sigma", "'auto' or a positive number", s.basis.sigma)
        xs, ys = zip(*s.region.vertices)
        width = max(max(xs) - min(xs), max(ys) - min(ys))
        low, high = (k * width for k in SIGMA_WIDTHS)
        if not low <= s.basis.sigma <= high:
            raise ConfigError(
                "basis.sigma",
                f"'auto' or a number from {low:g} to {high:g} "
                f"({SIGMA_WIDTHS[0]:g} to {SIGMA_WIDTHS[1]:g} times Q's width)",
                s.basis.sigma,
            )
    if isinstance(s.estimator.phi_eps_max, float) and s.estimator.phi_eps_max < 0:
        raise ConfigError("estimator.phi_eps_max", "'auto' or a number at least 0", s.estimator.phi_eps_max)
    if s.robots.initial == "positions" and len(s.robots.positions) != s.robots.count:
        raise ConfigError("robots.positions", f"{s.robots.count} positions (robots.count)", len(s.robots.positions))
    for i, p in enumerate(s.robots.positions if s.robots.initial == "positions" else ()):
        if not _inside_convex(s.region.vertices, p):
            raise ConfigError(f"robots.positions[{i}]", "a point inside region.vertices", list(p))
    if s.field.kind in ("raster", "samples") and not s.field.path:
        raise ConfigError("field.path", f"a file path when field.kind = {s.field.kind!r}", s.field.path)
    if s.field.kind == "lamps" and not s.field.lamps:
        raise ConfigError("field.lamps", "at least one lamp", [])
    if s.field.kind == "mixture" and not s.field.components:
        raise ConfigError("field.components", "at least one component", [])
    if s.field.extent and (
        len(s.field.extent) != 4
        or s.field.extent[0] >= s.field.extent[1]
        or s.field.extent[2] >= s.field.extent[3]
        or max(abs(e) for e in s.field.extent) > 1e12
    ):
        raise ConfigError(
            "field.extent", "empty or (xmin, xmax, ymin, ymax) with min < max, within +-1e12", s.field.extent
        )
    for i, item in enumerate(s.field.select):
        if "=" not in item or not item.split("=", 1)[0]:
            raise ConfigError(f"field.select[{i}]", "'column=value'", item)
    n = s.robots.count
    for name, values in (("clocks.offsets", s.clocks.offsets), ("clocks.drifts_ppm", s.clocks.drifts_ppm)):
        if values and len(values) != n:
            raise ConfigError(name, f"empty or {n} values (robots.count)", len(values))
    for i, drift in enumerate(s.clocks.drifts_ppm):
        if abs(drift) > DRIFT_PPM_MAX:
            raise ConfigError(f"clocks.drifts_ppm[{i}]", f"a drift within +-{DRIFT_PPM_MAX:g} ppm", drift)
    for key, items in (
        ("clocks.steps", s.clocks.steps),
        ("faults.partitions", s.faults.partitions),
        ("faults.processes", s.faults.processes),
    ):
        for i, item in enumerate(items):
            if getattr(item, "robot", 0) >= n:
                raise ConfigError(f"{key}[{i}].robot", f"a robot id below robots.count = {n}", item.robot)
    for i, part in enumerate(s.faults.partitions):
        if part.end <= part.start:
            raise ConfigError(f"faults.partitions[{i}].end", f"a time after its start ({part.start})", part.end)
    if s.faults.loss != "none" and s.faults.loss_rate >= 1.0 and s.faults.loss == "gilbert":
        raise ConfigError("faults.loss_rate", "below 1 for the gilbert model", s.faults.loss_rate)
    if s.control.tdma_period < s.run.dt:  # a robot would broadcast more often than it steps (1e-12 s hung a run)
        raise ConfigError("control.tdma_period", f"a period at least run.dt = {s.run.dt}", s.control.tdma_period)
    if s.run.dt > s.run.duration:
        raise ConfigError("run.dt", f"a tick no longer than run.duration = {s.run.duration}", s.run.dt)
    check_budgets(s)
