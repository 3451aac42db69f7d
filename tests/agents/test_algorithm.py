"""The plugin interface: finding an algorithm (built in, or by its entry point), checking it and its
parameters, and every way a scenario or a plugin can be wrong, each said in one line."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from agents import plugins
from agents.algorithm import (
    PROPERTIES,
    Algorithm,
    Heard,
    Sequences,
    key_kind,
    take_states,
)
from agents.gp import ALGORITHM as GP
from agents.paper import CLAIRVOYANT, ROBUST, STANDARD
from protocol.config import load_scenario, scenario_to_toml, with_algorithm
from protocol.errors import ConfigError
from protocol.records import CommandMsg, CoverageStateMsg, FloodMsg, ModeEvent, RobotStateMsg, StateReport
from protocol.scenario import Section, doc
from protocol.wire import Record
from world.analysis.checkers import CHECKS


def scenario(*overrides: str):
    return plugins.checked(load_scenario(None, list(overrides)))


def test_the_built_ins_are_found_and_hold_to_a_plugins_rules():
    assert plugins.names()[:4] == ["robust", "standard", "clairvoyant", "gp"]
    assert plugins.find("robust") is ROBUST and plugins.find("gp") is GP
    for name, algorithm in plugins.builtins().items():
        assert plugins.check_algorithm(algorithm, name) is algorithm
    assert set(PROPERTIES) == set(CHECKS)  # the interface names exactly the checkers' properties
    assert ROBUST.properties == set(PROPERTIES)
    assert "tours-cover-centres" not in STANDARD.properties and CLAIRVOYANT.needs_truth
    assert GP.properties == {"reach-cover", "modes-forward", "centroids", "neighbours-only"}


def test_either_key_names_the_algorithm_and_they_may_not_disagree():
    assert scenario("algorithm.kind=gp").run.algorithm == "gp"
    assert scenario("run.algorithm=gp").algorithm.params["beta"] == 10.0  # its parameters written out in full
    assert scenario("algorithm.kind=gp", "run.algorithm=gp").run.algorithm == "gp"
    with pytest.raises(
        ConfigError, match=r"^algorithm.kind: expected the algorithm run.algorithm names \('standard'\)"
    ):
        load_scenario(None, ["algorithm.kind=gp", "run.algorithm=standard"])
    assert with_algorithm(scenario(), "robust") == scenario()  # the paper's scenario, as it was
    s = scenario("algorithm.kind=gp", "algorithm.params.beta=3")
    assert with_algorithm(s, "gp").algorithm.params["beta"] == 3  # its own parameters kept
    assert with_algorithm(s, "robust").algorithm.params == {} and with_algorithm(s, "robust").run.algorithm == "robust"


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["algorithm.kind=greedy"], "algorithm.kind: expected one of robust, standard, clairvoyant, gp"),
        (["run.algorithm=greedy"], "run.algorithm: expected one of robust, standard, clairvoyant, gp"),
        (
            ["algorithm.kind=gp", "algorithm.params.beta=-1"],
            "algorithm.params.beta: expected a value at least 0, got -1",
        ),
        (["algorithm.kind=gp", "algorithm.params.beta='x'"], "algorithm.params.beta: expected a number, got 'x'"),
        (
            ["algorithm.kind=gp", "algorithm.params.beta=nan"],
            "algorithm.params.beta: expected a finite number, got nan",
        ),
        (
            ["algorithm.kind=gp", "algorithm.params.inducing_per_side=fine"],
            "algorithm.params.inducing_per_side: expected an integer or one of 'auto', got 'fine'",
        ),
        (["algorithm.kind=gp", "algorithm.params.bta=1"], "algorithm.params.bta: expected one of the keys beta, "),
        (["algorithm.params.x=1"], "algorithm.params.x: expected no keys (this table takes none), got an unknown key"),
        (
            ["algorithm.kind=gp", "algorithm.params.inducing_per_side=31"],
            "algorithm.params.inducing_per_side: expected a value at most 30 or one of 'auto', got 31",
        ),
        (
            ["algorithm.kind=gp", "algorithm.params.noise_std=0"],
            "algorithm.params.noise_std: expected a value above 0 or one of 'auto', got 0",
        ),
        (["algorithm.params=3"], "algorithm.params: expected a table, got 3"),
    ],
)
def test_an_unknown_kind_or_a_bad_parameter_is_one_line_naming_the_key(overrides, message):
    with pytest.raises(ConfigError) as caught:
        scenario(*overrides)
    assert str(caught.value).startswith(message) and "\n" not in str(caught.value)


def test_rac_config_lists_a_plugins_parameters_with_their_descriptions():
    text = scenario_to_toml(scenario("algorithm.kind=gp"), param_docs=plugins.param_docs(scenario("algorithm.kind=gp")))
    block = text.split("[algorithm.params]\n", 1)[1].split("\n[", 1)[0]
    assert "# exploring, a robot drives to the point of its cell where mu + beta sigma is highest\nbeta = 10.0" in block
    assert load_scenario(None).algorithm.kind == ""  # and the paper's scenario says nothing of it


# ----------------------------------------------------------------------------- what a plugin must be


class Fine(Algorithm):
    name = "fine"
    properties = frozenset({"centroids"})

    def configure(self, setup, params):
        return setup.robot

    def initial(self, config):
        return Sequences()

    def on_observation(self, config, state, obs, now):
        return state, []

    def on_messages(self, config, state, msgs):
        return state, ["used"] * len(msgs)

    def event_seq(self, state):
        seq, state = state.take("event")
        return state, seq


class NoCentroid(Record):
    SCHEMA: ClassVar[str] = "mine.NoCentroid"
    robot: int
    seq: int


class WrongType(StateReport):  # a common field retyped
    SCHEMA: ClassVar[str] = "mine.Wrong"
    tick: str  # type: ignore[assignment]


class Nullable(StateReport):
    SCHEMA: ClassVar[str] = "mine.Nullable"
    extra: float | None


class Borrowed(StateReport):
    SCHEMA: ClassVar[str] = "rac.Truth"


Squatter = type("Squatter", (StateReport,), {"__module__": "someones_plugin", "SCHEMA": "rac.Mine"})
Sneak = type("Sneak", (StateReport,), {"__module__": "agents.x", "SCHEMA": "rac.CoverageState"})  # not ours
Grid = type("Grid", (StateReport,), {"SCHEMA": "foxglove.Grid"})  # the schema of /viz/phi_hat


class NoneParams(Section):
    seed: doc(int | None, "a seed, or none") = None


def variant(**attributes):
    return type("Variant", (Fine,), attributes)()


OWN_NAME = "plugin fine: state: expected a schema name of its own (rac.* and foxglove.* names are"


@pytest.mark.parametrize(
    "plugin, message",
    [
        (object(), "plugin fine: expected an agents.algorithm.Algorithm, got object"),
        (variant(name="other"), "plugin fine: expected an algorithm whose name is its entry point's ('fine')"),
        (variant(state=NoCentroid), "plugin fine: state: expected the fields of protocol.records.StateReport"),
        (variant(state=WrongType), "plugin fine: state: expected the fields of protocol.records.StateReport, typed"),
        (variant(state=Nullable), "plugin fine: state: expected a record whose JSON Schema Foxglove reads"),
        (variant(state=Borrowed), OWN_NAME),
        (variant(state=Squatter), OWN_NAME),
        (variant(state=Sneak), OWN_NAME),
        (variant(state=Grid), OWN_NAME),
        (variant(properties=["reach-cover"]), "plugin fine: properties: expected a frozenset of property names"),
        (variant(properties=None), "plugin fine: properties: expected a frozenset of property names"),
        (variant(Params=NoneParams), "plugin fine: Params.seed: expected a parameter with a TOML value (never None)"),
        (variant(state=StateReport), "plugin fine: state: expected a record with a SCHEMA name"),
        (variant(flood=ModeEvent), "plugin fine: flood: expected a protocol.wire.Record of its own"),
        (variant(flood=CommandMsg), "plugin fine: flood: expected a protocol.wire.Record of its own"),
        (variant(properties=frozenset({"centroids", "smiles"})), "plugin fine: properties: expected names among"),
        (variant(properties=frozenset({"consensus"})), "plugin fine: properties: expected basis_parameters() for"),
        (variant(Params=dict), "plugin fine: Params: expected a protocol.scenario.Section"),
    ],
)  # fmt: skip
def test_a_plugin_that_breaks_a_rule_is_refused_saying_which(plugin, message):
    with pytest.raises(ConfigError) as caught:
        plugins.check_algorithm(plugin, "fine")
    assert str(caught.value).startswith(message)


def test_a_plugin_that_keeps_the_rules_is_taken_and_its_records_have_keys():
    fine = plugins.check_algorithm(Fine(), "fine")
    assert key_kind(fine, CoverageStateMsg(robot=0, seq=0, stamp=0, tick=0, position=(0, 0), mode=2, phase="cover",
                                           used=(), centroid=(0, 0))) == "state"  # fmt: skip
    assert key_kind(fine, CommandMsg(robot=0, seq=0, stamp=0, tick=0, velocity=(0, 0))) == "cmd"
    with pytest.raises(TypeError, match="sent a FloodMsg, which is none of its records"):
        key_kind(fine, FloodMsg(robot=0, seq=0, stamp=0, modes=(0,)))
    assert plugins.check_algorithm(variant(state=RobotStateMsg, flood=FloodMsg), "fine")  # the paper's may be reused


def test_take_states_keeps_each_neighbours_latest_and_says_why_it_drops_one():
    def s(robot, seq, x=0.5):
        return CoverageStateMsg(robot=robot, seq=seq, stamp=0, tick=0, position=(x, 0.5), mode=2, phase="cover",
                                used=(), centroid=(0.5, 0.5))  # fmt: skip

    heard = {1: Heard(position=np.array([0.1, 0.1]), seq=4)}
    table, verdicts = take_states(0, (1, 2), heard, [s(0, 9), s(3, 1), s(1, 4), s(1, 5, x=0.7), s(2, 0)])
    assert verdicts == ["self", "not-neighbour", "stale", "used", "used"]
    assert table[1].seq == 5 and table[1].position[0] == 0.7 and set(table) == {1, 2}
    assert heard[1].seq == 4  # the old table is a value: unchanged


# ----------------------------------------------------------------------------- found by its entry point


PLUGIN = """
from agents.algorithm import Algorithm, Sequences
from protocol.scenario import Section, doc


class Params(Section):
    gain: doc(float, "how fast", gt=0) = 1.0


class Thing(Algorithm):
    name = "{name}"
    Params = Params

    def configure(self, setup, params):
        return params

    def initial(self, config):
        return Sequences()

    def on_observation(self, config, state, obs, now):
        return state, []

    def on_messages(self, config, state, msgs):
        return state, []

    def event_seq(self, state):
        seq, state = state.take("event")
        return state, seq


ALGORITHM = {made}
"""


def install(root: Path, dist: str, module: str, entry: str, body: str) -> None:
    """A distribution as pip leaves it: the module, and a dist-info folder naming its entry point."""
    (root / f"{module}.py").write_text(textwrap.dedent(body))
    info = root / f"{dist}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[rac.algorithms]\n{entry}\n")


@pytest.fixture
def site(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    plugins.forget()
    yield tmp_path
    plugins.forget()


def test_an_installed_plugin_is_found_by_its_entry_point_and_only_by_it(site):
    with pytest.raises(ConfigError, match="expected one of robust, standard, clairvoyant, gp "):
        plugins.find("thing")
    install(
        site,
        "thing_dist",
        "thing_module_a",
        "thing = thing_module_a:ALGORITHM",
        PLUGIN.format(name="thing", made="Thing()"),
    )
    plugins.forget()
    found = plugins.find("thing")
    assert type(found).__module__ == "thing_module_a" and "thing" in plugins.names()
    s = scenario("algorithm.kind=thing", "algorithm.params.gain=2")
    assert s.algorithm.params == {"gain": 2.0} and plugins.params_of(s).gain == 2.0
    with pytest.raises(ConfigError, match="^algorithm.params.gain: expected a value above 0, got 0$"):
        scenario("algorithm.kind=thing", "algorithm.params.gain=0")


def test_a_class_entry_point_is_made_without_arguments(site):
    install(site, "cls_dist", "thing_module_b", "made = thing_module_b:Thing", PLUGIN.format(name="made", made="None"))
    plugins.forget()
    assert type(plugins.find("made")).__name__ == "Thing"


@pytest.mark.parametrize(
    "body, entry, message",
    [
        ("import nothing_of_that\n", "broken = {m}:ALGORITHM", "ModuleNotFoundError: No module named"),
        ("x = 1\n", "broken = {m}:ALGORITHM", "AttributeError"),
        ("ALGORITHM = 5\n", "broken = {m}:ALGORITHM", "plugin broken: expected an agents.algorithm.Algorithm, got int"),
        ("raise RuntimeError('boom')\n", "broken = {m}:ALGORITHM", "RuntimeError: boom"),
    ],
)  # fmt: skip
def test_a_broken_plugin_is_one_line_and_breaks_only_the_runs_that_ask_for_it(site, body, entry, message):
    module = f"broken_{abs(hash(body)) % 10**8}"
    install(site, f"{module}_dist", module, entry.format(m=module), body)
    plugins.forget()
    with pytest.raises(ConfigError) as caught:
        scenario("algorithm.kind=broken")
    assert str(caught.value).startswith("algorithm.kind: expected an installed plugin that works")
    assert message in str(caught.value)
    assert "\n" not in str(caught.value)
    assert scenario().run.algorithm == "robust"  # the others still run


def test_a_name_two_plugins_claim_is_refused_and_a_built_ins_name_is_ignored_with_a_warning(site, caplog):
    for dist, module in (("twin_a", "twin_module_a"), ("twin_b", "twin_module_b")):
        install(site, dist, module, f"twin = {module}:ALGORITHM", PLUGIN.format(name="twin", made="Thing()"))
    install(site, "shadow", "shadow_module", "gp = shadow_module:ALGORITHM", PLUGIN.format(name="gp", made="Thing()"))
    plugins.forget()
    with pytest.raises(
        ConfigError, match="^algorithm.kind: expected one installed plugin of that name, got twin_module"
    ):
        plugins.find("twin")
    assert plugins.find("gp") is plugins.builtins()["gp"]  # installing a package cannot take a built-in away
    assert (
        "shadow_module:ALGORITHM (shadow) names itself 'gp', a built-in algorithm's name: it is ignored" in caplog.text
    )


def test_a_section_with_doc_types_is_what_a_plugin_declares_its_parameters_with():
    class P(Section):
        rate: doc(float, "a rate", ge=0) = 0.5

    assert P().rate == 0.5 and plugins.check_algorithm(variant(Params=P), "fine").Params is P


@pytest.mark.parametrize("command", ["config", "lockstep", "compare", "run", "bench"])
def test_at_the_command_line_a_bad_kind_or_parameter_is_one_line_on_stderr_and_status_2(command):
    from conftest import rac_in_process

    args = ["core"] if command == "bench" else []
    for bad in (["-s", "algorithm.kind=nope"], ["-s", "algorithm.kind=gp", "-s", "algorithm.params.beta=-1"]):
        done = rac_in_process(command, *args, *bad)
        assert done.returncode == 2 and done.stdout == "", (command, done.stdout)
        (line,) = done.stderr.strip().splitlines()
        assert line.startswith("rac: error: algorithm.")
    done = rac_in_process("compare", "--algorithms", "robust,bogus")
    assert done.returncode == 2 and done.stderr.strip().startswith("rac: error: --algorithms: expected one of robust")
    done = rac_in_process("compare", "--algorithms", "gp:l2")
    said = "rac: error: --algorithms: expected robust:<dead zone> with one of verbatim, safe, l2, leakage, off"
    assert done.stderr.strip() == f"{said}, got 'gp:l2'"
