"""The scenario: every parameter of a run, with its default, its bounds and a one-line description, as one
tree of frozen structs (``protocol.config`` loads, validates and writes them).

Each field's type carries its description and numeric bounds (``doc``), so the documented defaults
(``rac config``), the TOML conversion and the error messages all come from here.
"""

from typing import Annotated, Any, Literal

import msgspec

Vec2 = tuple[float, float]
DRIFT_PPM_MAX = 1e5  # a clock 10% fast or slow; past -1e6 ppm it would stop or run backward
SIGMA_WIDTHS = (1e-3, 10.0)  # basis.sigma within these multiples of Q's width: outside, the basis under- or overflows
AlgorithmName = Annotated[str, msgspec.Meta(max_length=64)]  # the registry (agents.plugins) checks the name


def doc(tp: Any, text: str, *, opt_in: bool = False, **bounds: float) -> Any:
    """A scenario field's type with its description and numeric bounds (ge, gt, le, lt).

    ``opt_in``: an optional variant, off by default, that the scenario's tables (JSON, the logs' scenario
    record, metrics.json) leave out while it keeps its default, so a run that does not use it writes the
    scenario it wrote before the key existed (and a reader that predates the key still reads it).
    """
    extra = {"opt_in": True} if opt_in else None
    return Annotated[tp, msgspec.Meta(description=text, extra=extra, **bounds)]


class Section(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A table of the scenario."""


def section(cls: type) -> Any:
    """A field holding a whole table, defaulting to that table's defaults."""
    return msgspec.field(default_factory=cls)


# ----------------------------------------------------------------------------- sections


class ConvergenceConfig(Section):
    position_tol: doc(float, "a run has converged when every max |p_i - C_hat_i| is below this", gt=0) = 0.005
    consensus_tol: doc(float, "... and the consensus spread max |a_i - a_j| is below this", gt=0) = 0.005
    hold: doc(float, "... for this long (simulated seconds), with every robot in cover", ge=0) = 1.0


class RunConfig(Section):
    name: doc(str, "a label for the scenario") = "default"
    seed: doc(int, "seed of every random choice (start positions, noise, faults)", ge=0) = 0
    algorithm: doc(
        AlgorithmName,
        "robust (this paper), standard (Schwager et al. 2009), clairvoyant (true phi), gp (Gaussian-process "
        "UCB coverage) or an installed plugin's name (entry-point group rac.algorithms); algorithm.kind "
        "names it too (docs/algorithms.md)",
    ) = "robust"
    duration: doc(float, "time limit in simulated seconds (at most a week)", gt=0, le=604_800) = 60.0
    dt: doc(float, "control and world tick in simulated seconds (1 ms to 1 s)", ge=1e-3, le=1) = 0.05
    stop_on_convergence: doc(bool, "end the run early once it has converged") = True
    convergence: doc(ConvergenceConfig, "when a run counts as converged") = section(ConvergenceConfig)


class AlgorithmConfig(Section):
    kind: doc(
        AlgorithmName,
        "the algorithm, as run.algorithm names it (either key may; given both, they must agree); empty = "
        "run.algorithm's",
    ) = ""
    params: doc(
        dict[str, Any],
        "the algorithm's own parameters, a table its plugin types and checks (rac config -s "
        "algorithm.kind=NAME lists them with their defaults)",
    ) = msgspec.field(default_factory=dict)


class RegionConfig(Section):
    vertices: doc(tuple[Vec2, ...], "the environment Q: a convex polygon, vertices counter-clockwise") = (
        (0.0, 0.0),
        (1.0, 0.0),
        (1.0, 1.0),
        (0.0, 1.0),
    )


class LampConfig(Section):
    position: doc(Vec2, "lamp position over Q") = (0.1, 0.2)
    power: doc(float, "relative lamp power", gt=0, le=1e12) = 1.0


class GaussianComponentConfig(Section):
    mean: doc(Vec2, "centre of the bump") = (0.5, 0.5)
    sigma: doc(float, "width of the bump", gt=0, le=1e6) = 0.1
    weight: doc(float, "height of the bump", gt=0, le=1e12) = 1.0


class RoughFieldConfig(Section):
    seed: doc(
        int, "seed of the rough field's random phases (the field, not the run: run.seed leaves it alone)", ge=0
    ) = 0
    hurst: doc(
        float, "Hurst exponent of the fractal surface: amplitude ~ |k|^-(hurst + 1); lower is rougher", gt=0, lt=1
    ) = 0.3
    resolution: doc(
        int, "grid per side on which the surface is synthesised, then interpolated linearly", ge=8, le=2048
    ) = 256


class FieldConfig(Section):
    kind: doc(
        Literal["lamps", "mixture", "raster", "samples", "rough"],
        "lamps (modelled light), mixture (Gaussian bumps), raster or samples (measured file), rough "
        "(a seeded fractal surface, finer than any basis)",
    ) = "lamps"
    floor: doc(float, "phi = floor + (1 - floor) * v / max v, so phi > 0 and its peak is 1", gt=0, lt=1) = 0.05
    lamps: doc(
        tuple[LampConfig, ...], "point lamps; irradiance P h / (d^2 + h^2)^1.5 (inverse square with incidence cosine)"
    ) = (LampConfig((0.10, 0.20), 1.0), LampConfig((0.20, 0.10), 0.8))
    lamp_height: doc(float, "height of the lamps above Q (1e-9 to 1e9)", ge=1e-9, le=1e9) = 0.25
    components: doc(tuple[GaussianComponentConfig, ...], "bumps of the mixture field") = (
        GaussianComponentConfig((0.25, 0.25), 0.1, 1.0),
        GaussianComponentConfig((0.7, 0.6), 0.15, 0.6),
    )
    path: doc(str, "measured field file: .csv grid, .npy grid, .npz, or .csv of samples") = ""
    npz_key: doc(str, "array in the .npz holding the grid (rows = y, columns = x)") = ""
    npz_x_key: doc(str, "optional array in the .npz with the x coordinate of each column") = ""
    npz_y_key: doc(str, "optional array in the .npz with the y coordinate of each row") = ""
    columns: doc(tuple[str, str, str], "sample CSV columns for x, y and value") = ("x", "y", "value")
    select: doc(tuple[str, ...], "sample CSV row filters, each 'column=value'") = ()
    extent: doc(tuple[float, ...], "data extent (xmin, xmax, ymin, ymax); empty = from the data") = ()
    rough: doc(RoughFieldConfig, "the rough field (kind = rough)", opt_in=True) = section(RoughFieldConfig)


class BasisConfig(Section):
    per_side: doc(
        int | Literal["auto"],
        "basis centres per side (1 to 60), on a regular grid over Q's bounding "
        "box; auto = the smallest from 5 to 40 that fits phi within auto_target and auto_step_budget "
        "(rac basis shows the choice)",
    ) = 15
    sigma: doc(float | Literal["auto"], "Gaussian width; auto = half the centre spacing") = "auto"
    auto_target: doc(
        float, "per_side = auto: phi_eps_max at most this fraction of phi's range over Q", opt_in=True, gt=0, lt=1
    ) = 0.1
    auto_step_budget: doc(
        float,
        "per_side = auto: a robot's control step (median, measured here) at most this many seconds",
        opt_in=True,
        gt=0,
    ) = 0.01


class RobotsConfig(Section):
    count: doc(int, "number of robots n", ge=1, le=200) = 10
    initial: doc(Literal["uniform", "positions"], "uniform: random in Q from the seed; positions: the list below") = (
        "uniform"
    )
    positions: doc(tuple[Vec2, ...], "start positions when initial = positions") = ()


class EstimatorConfig(Section):
    a_min: doc(float, "lower parameter bound (1e-9 to 1e6)", ge=1e-9, le=1e6) = 1e-3
    a_max: doc(float, "upper parameter bound (above a_min, at most 1e6)", gt=0, le=1e6) = 1.0
    lambda0: doc(
        float, "Lambda_0 = lambda0 * I (1e-10 to 1e6: positive definite in floating point, and the law still learns)",
        ge=1e-10, le=1e6,
    ) = 1e-6  # fmt: skip
    gamma: doc(float, "dead-zone (learning) gain (at most 1e6)", ge=0, le=1e6) = 5.0
    zeta: doc(float, "consensus gain (at most 1e6)", ge=0, le=1e6) = 5.0
    adaptation_gain: doc(float, "Gamma = adaptation_gain * I (at most 1e6)", gt=0, le=1e6) = 1.0
    dead_zone: doc(
        Literal["verbatim", "safe", "l2", "leakage", "off"],
        "verbatim (eq 12 as printed); safe (a provable threshold, sqrt(path length) phi_eps_max + "
        "sqrt(m) a_max |Lambda^-1/2 Lambda_0|); l2 (sized from the L2 residual of the robot's own fit); "
        "leakage (no dead zone, sigma-modification towards a_min); off (B(x) = x, projection alone). "
        "docs/dead-zone.md",
    ) = "verbatim"
    leakage: doc(
        float, "dead_zone = leakage: sigma of the term -sigma (a_hat - a_min) added to eq 9", opt_in=True, ge=0, le=1e6
    ) = 0.005
    phi_eps_max: doc(
        float | Literal["auto"], "the robots' bound on |phi_eps|; auto = the LP's value verified on a fine grid"
    ) = "auto"
    substep_courant: doc(float, "adaptation sub-step: rate * h stays below this", gt=0, le=1.5) = 0.5
    max_substeps: doc(
        int,
        "cap on adaptation sub-steps per tick, 1 to 10,000 (a long gap between observations, e.g. after a "
        "pause, needs many)",
        ge=1,
        le=10_000,
    ) = 1000
    consensus_weights: doc(
        Literal["edge", "perimeter"],
        "l_ij of eq 9: edge = the shared edge length (the paper); perimeter = l_ij / sum_k l_ik, "
        "weights that sum to 1 however small the cells (an optional remedy for large n, not the "
        "paper's: asymmetric, outside Theorem 1's proof)",
        opt_in=True,
    ) = "edge"


class ControlConfig(Section):
    gain: doc(float, "k of eqs 9, 13 and 14 (at most 1e6)", gt=0, le=1e6) = 3.0
    v_max: doc(float, "speed limit in partition and tour driving (cover is unsaturated)", gt=0, le=1e9) = 0.2
    eps_partition: doc(float, "partition ends within this distance of the centres' mean", gt=0, le=1e9) = 0.01
    tdma_period: doc(float, "Algorithm 2 period T, split into n slots (at most an hour)", gt=0, le=3600) = 0.5
    tdma_offset: doc(
        float,
        "where in its slot a robot broadcasts (fraction of the slot); the rest is guard time against clock skew",
        ge=0,
        lt=1,
    ) = 0.5


class SensorConfig(Section):
    noise_std: doc(float, "standard deviation of additive sensor noise (phi is at most 1)", ge=0, le=1e3) = 0.0
    samples_per_tick: doc(int, "sensor readings along each tick's path segment", ge=1, le=16) = 1


class IntegrationConfig(Section):
    resolution: doc(int, "integration grid cells per side of Q's bounding box", ge=10, le=2000) = 200


class TruthConfig(Section):
    lp_resolution: doc(int, "grid per side for the L-infinity LP (eq 5)", ge=10, le=400) = 100
    verify_resolution: doc(int, "finer grid per side on which phi_eps_max is verified", ge=10, le=2000) = 400
    kmeans_restarts: doc(int, "restarts of weighted k-means for the near-global optimum", ge=1, le=10_000) = 50
    kmeans_budget_s: doc(
        float,
        "wall seconds for k-means on first use; the best restart by then is the cached reference "
        "(0 = no limit, and it finishes a cut one)",
        ge=0,
    ) = 60.0
    metrics_interval: doc(float, "simulated seconds between ground-truth samples", gt=0) = 0.5
    cache_dir: doc(str, "where LP solutions are cached; empty = ~/.cache/rac or $RAC_CACHE_DIR") = ""
    memory_budget_mb: doc(
        float,
        "the most memory resolving the scenario may take (the LP, the field on the grids, Q's tests): a scenario "
        "whose estimate is above it is refused, naming the key to change",
        opt_in=True,
        ge=16,
        le=1e7,
    ) = 4096.0


class NetworkConfig(Section):
    connect: doc(
        str,
        "router endpoint to join (tcp/127.0.0.1:PORT or unixsock-stream/PATH); empty = the "
        "launcher starts a router on a free loopback port",
    ) = ""
    speedup: doc(
        Annotated[float, msgspec.Meta(gt=0, le=20)] | Literal["auto"],
        "simulated seconds per wall second in multi-process runs; auto = what the machine's cores "
        "sustain for this team, from a measured step and the runtime's costs (at most 1)",
    ) = 1.0
    command_timeout: doc(float, "the world zeroes a robot's command this long after it", gt=0) = 0.25
    startup_timeout: doc(float, "wall seconds to wait for every process to connect", gt=0) = 60.0
    viz_interval: doc(float, "simulated seconds between Foxglove scene and grid messages", gt=0) = 0.5


class ClockStepConfig(Section):
    robot: doc(int, "whose clock jumps", ge=0) = 0
    at: doc(float, "true time of the jump (s)", ge=0) = 0.0
    jump: doc(float, "seconds added to the clock (negative: it goes back)") = 0.0


class ClocksConfig(Section):
    offset_max: doc(float, "each robot's clock offset is drawn uniformly in [0, offset_max] s", ge=0) = 0.0
    drift_ppm_max: doc(
        float, "each robot's drift is drawn uniformly in [-d, d] ppm (at most 1e5: 10%)", ge=0, le=DRIFT_PPM_MAX
    ) = 0.0
    jitter: doc(float, "standard deviation of each clock reading's noise (s)", ge=0) = 0.0
    offsets: doc(tuple[float, ...], "explicit offsets per robot (s), instead of drawn ones") = ()
    drifts_ppm: doc(tuple[float, ...], "explicit drifts per robot (ppm, within +-1e5), instead of drawn ones") = ()
    steps: doc(tuple[ClockStepConfig, ...], "scheduled clock jumps") = ()


class PartitionConfig(Section):
    kind: doc(
        Literal["isolate", "cut-vertex", "bisection"],
        "isolate one robot; isolate a cut vertex of the start graph; or cut the team in two halves by x",
    ) = "isolate"
    robot: doc(int, "the robot isolated (kind = isolate)", ge=0) = 0
    start: doc(float, "true time the partition begins (s)", ge=0) = 0.0
    end: doc(float, "true time it heals (s)", ge=0) = 0.0
    members: doc(
        tuple[int, ...], "the robots cut off from the others; filled in by the world from the start graph when empty"
    ) = ()


class ProcessFaultConfig(Section):
    kind: doc(Literal["pause", "crash"], "pause (SIGSTOP, then SIGCONT) or crash (SIGKILL) a robot") = "crash"
    robot: doc(int, "which robot", ge=0) = 0
    at: doc(float, "true time (s)", ge=0) = 0.0
    duration: doc(float, "pause: how long; crash: restart with fresh state after this long (0 = never)", ge=0) = 0.0


class FaultsConfig(Section):
    scope: doc(
        Literal["flood", "robots"],
        "which traffic the network faults hit: flood (Algorithm 2 only) or robots (states too)",
    ) = "flood"
    loss: doc(Literal["none", "bernoulli", "gilbert"], "packet loss model at the receiver") = "none"
    loss_rate: doc(float, "mean loss probability", ge=0, le=1) = 0.0
    burst_length: doc(float, "gilbert: mean length of a loss burst, in messages", ge=1) = 1.0
    delay: doc(Literal["none", "constant", "uniform", "exponential"], "delay model") = "none"
    delay_mean: doc(float, "mean delay (s)", ge=0) = 0.0
    delay_jitter: doc(float, "uniform: half-width of the delay's spread (s)", ge=0) = 0.0
    duplicate_rate: doc(float, "probability a message is delivered twice", ge=0, le=1) = 0.0
    airtime: doc(
        float,
        "TDMA collisions: two neighbours' broadcasts reaching a robot within this many seconds of "
        "each other are both lost (0 = off)",
        ge=0,
    ) = 0.0
    active_until: doc(
        float,
        "true time after which the network faults stop: the fault-free tail in which the checkers judge liveness",
        ge=0,
    ) = 1e9
    partitions: doc(tuple[PartitionConfig, ...], "network partitions on a schedule") = ()
    processes: doc(tuple[ProcessFaultConfig, ...], "robot process pauses and crashes") = ()


class Scenario(Section):
    run: doc(RunConfig, "the run") = section(RunConfig)
    algorithm: doc(AlgorithmConfig, "the algorithm and its own parameters", opt_in=True) = section(AlgorithmConfig)
    region: doc(RegionConfig, "the environment") = section(RegionConfig)
    field: doc(FieldConfig, "the weighting function phi") = section(FieldConfig)
    basis: doc(BasisConfig, "the Gaussian basis (eq 4)") = section(BasisConfig)
    robots: doc(RobotsConfig, "the robots") = section(RobotsConfig)
    estimator: doc(EstimatorConfig, "the adaptation law (eqs 7-12)") = section(EstimatorConfig)
    control: doc(ControlConfig, "the control modes (Algorithm 1, eqs 13-14)") = section(ControlConfig)
    sensor: doc(SensorConfig, "the robots' sensor of phi") = section(SensorConfig)
    integration: doc(IntegrationConfig, "numerical integration") = section(IntegrationConfig)
    truth: doc(TruthConfig, "ground truth and theory") = section(TruthConfig)
    network: doc(NetworkConfig, "the multi-process runtime") = section(NetworkConfig)
    clocks: doc(ClocksConfig, "each robot's clock (offset, drift, jitter, steps)") = section(ClocksConfig)
    faults: doc(FaultsConfig, "fault injection at the receivers, and process faults") = section(FaultsConfig)
