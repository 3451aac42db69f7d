"""Foxglove and Lichtblick: every channel of a real log read the way the apps read it (``foxglove_reader``),
every message validated under drafts 7 and 2020-12, every ``foxglove.*`` message against the official
JSON schemas (npm package ``@foxglove/schemas``, pinned), and the layout that ships with the project."""

from __future__ import annotations

import base64
import importlib.resources
import json
import shutil
import subprocess
import tarfile
import tomllib
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from foxglove_reader import datatypes, field_type
from mcap.reader import make_reader

from protocol import foxglove
from protocol.keys import schema_name, topic_of
from protocol.wire import encode
from world.analysis.runlog import read_run
from world.analysis.summary import LAYOUT

START_NS = 1_800_000_000_123_456_789

SCHEMAS_PACKAGE = "@foxglove/schemas@2.1.0"
DUMP_SCHEMAS = """
const schemas = require(process.argv[1]);
const fs = require("fs");
const path = require("path");
for (const [name, schema] of Object.entries(schemas)) {
  fs.writeFileSync(path.join(process.argv[2], name + ".json"), JSON.stringify(schema));
}
"""


@pytest.fixture(scope="session")
def foxglove_schemas(tmp_path_factory) -> Path:
    """The official JSON schemas, one file per type (Grid.json, SceneUpdate.json, ...), from ``npm pack``
    (fetched once a session; a failed fetch fails the tests that need it)."""
    npm, node = shutil.which("npm"), shutil.which("node")
    if npm is None or node is None:
        pytest.skip(f"npm and node are needed to fetch {SCHEMAS_PACKAGE} (npm: {npm}, node: {node})")
    cache = tmp_path_factory.mktemp("foxglove-schemas-2.1.0")
    out = cache / "jsonschema"
    if not (out / "Grid.json").is_file():
        for stale in cache.glob("*.tgz"):
            stale.unlink()
        packed = subprocess.run(
            [npm, "pack", SCHEMAS_PACKAGE, "--pack-destination", str(cache)],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert packed.returncode == 0, f"npm pack {SCHEMAS_PACKAGE} failed:\n{packed.stderr[-2000:]}"
        (tarball,) = cache.glob("foxglove-schemas-*.tgz")
        with tarfile.open(tarball) as tar:
            tar.extractall(cache / "unpacked", filter="data")
        out.mkdir(exist_ok=True)
        index = cache / "unpacked" / "package" / "dist" / "jsonschema" / "index.js"
        dumped = subprocess.run(
            [node, "-e", DUMP_SCHEMAS, str(index), str(out)], capture_output=True, text=True, timeout=60
        )
        assert dumped.returncode == 0, dumped.stderr
    return out


def validator(schemas: Path, name: str) -> jsonschema.protocols.Validator:
    schema = json.loads((schemas / f"{name}.json").read_text())
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema)


class RawLog:
    """A real log's messages as JSON per topic, read by the mcap library (what Foxglove would read)."""

    def __init__(self, path: Path) -> None:
        self.run = read_run(path)
        self.schemas: dict[str, str] = {}
        self.schema_data: dict[str, dict] = {}  # schema name -> its JSON Schema
        self.messages: dict[str, list] = {}
        with path.open("rb") as f:
            reader = make_reader(f)
            self.header = reader.get_header()
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                self.schemas[channel.topic] = schema.name
                self.schema_data[schema.name] = json.loads(schema.data)
                self.messages.setdefault(channel.topic, []).append(json.loads(message.data))

    def json(self, topic: str) -> list:
        return self.messages.get(topic, [])


@pytest.fixture(scope="module")
def clean(real_run):
    code, _logs, _pids, mcap, output = real_run
    assert mcap.is_file(), f"the real run wrote no log (exit {code}):\n{output[-2000:]}"
    return RawLog(mcap)


@pytest.fixture(scope="module")
def lockstep(lockstep_log):
    return RawLog(lockstep_log)


def _every_channel_reads_and_every_message_validates(log: RawLog) -> dict[str, int]:
    validated: dict[str, int] = {}
    for name, schema in log.schema_data.items():
        datatypes(schema, name)  # Refused: the app would show an error instead of the channel
        validators = [jsonschema.Draft7Validator(schema), jsonschema.Draft202012Validator(schema)]
        for topic in (t for t, n in log.schemas.items() if n == name):
            for k, message in enumerate(log.json(topic)):
                for v in validators:
                    errors = list(v.iter_errors(message))
                    assert not errors, f"{topic} message {k} ({type(v).__name__}): {errors[0].message}"
                validated[name] = validated.get(name, 0) + 1
    return validated


def test_every_channel_of_a_lockstep_log_reads_in_the_apps_and_validates_under_both_drafts(lockstep):
    validated = _every_channel_reads_and_every_message_validates(lockstep)
    assert {"rac.RobotState", "rac.Observation", "rac.Command", "rac.Truth", "rac.Event", "rac.Status"} <= set(
        validated
    )
    assert sum(validated.values()) == sum(len(v) for v in lockstep.messages.values())


@pytest.mark.processes
def test_every_channel_of_a_real_log_reads_in_the_apps_and_validates_under_both_drafts(clean):
    validated = _every_channel_reads_and_every_message_validates(clean)
    assert len(validated) == len(set(clean.schemas.values())) >= 11  # every schema of a default run
    assert sum(validated.values()) == sum(len(v) for v in clean.messages.values())
    assert clean.header.library.startswith("rac 0.") and clean.header.profile == "rac"


def built_messages() -> dict[str, list[dict]]:
    """The Foxglove messages the world builds, as JSON."""
    region = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    scene = foxglove.scene_update(
        START_NS, np.array([[0.1, 0.2], [0.5, 0.5]]), [0, 2], [region], [region[:2]], [True, False], region
    )
    grid = foxglove.grid(START_NS, np.random.default_rng(0).random((4, 5)), origin=(0, 0), cell_size=(0.2, 0.25))
    logs = [
        foxglove.log_line(START_NS + 999_999_999, level, f"a {level} line", name="world")
        for level in foxglove.LOG_LEVELS
    ]
    return {
        "SceneUpdate": [json.loads(encode(scene))],
        "Grid": [json.loads(encode(grid))],
        "Log": [json.loads(encode(line)) for line in logs],
    }


def test_the_schemas_are_the_official_ones(foxglove_schemas):
    for name in ("SceneUpdate", "Grid", "Log"):
        schema = json.loads((foxglove_schemas / f"{name}.json").read_text())
        assert schema["title"] == f"foxglove.{name}"
        assert "generated by https://github.com/foxglove" in schema["$comment"].lower()


def test_every_foxglove_message_the_world_builds_validates(foxglove_schemas):
    for name, messages in built_messages().items():
        v = validator(foxglove_schemas, name)
        for message in messages:
            errors = list(v.iter_errors(message))
            assert not errors, f"{name}: {errors[0].message} at {list(errors[0].path)}"


@pytest.mark.processes
def test_every_foxglove_message_in_a_real_log_validates(clean, foxglove_schemas):
    checked: dict[str, int] = {}
    for topic in clean.messages:
        schema = clean.schemas[topic]
        if not schema.startswith("foxglove."):
            continue
        v = validator(foxglove_schemas, schema.removeprefix("foxglove."))
        for k, message in enumerate(clean.json(topic)):
            errors = sorted(v.iter_errors(message), key=lambda e: list(e.path))
            assert not errors, f"{topic} message {k}: {errors[0].message} at {list(errors[0].path)}"
            checked[schema] = checked.get(schema, 0) + 1
    # /world/log holds warnings (missed ticks, lost robots): a smooth run may have none
    assert (
        {"foxglove.SceneUpdate", "foxglove.Grid"}
        <= set(checked)
        <= {"foxglove.SceneUpdate", "foxglove.Grid", "foxglove.Log"}
    )
    assert checked.get("foxglove.Log", 0) == len(clean.json("/world/log"))
    assert checked["foxglove.SceneUpdate"] == len(clean.json("/viz/scene")) > 10
    assert checked["foxglove.Grid"] == len(clean.json("/viz/phi")) + len(clean.json("/viz/phi_hat"))


def test_the_validation_rejects_a_planted_invalid_grid(foxglove_schemas):
    v = validator(foxglove_schemas, "Grid")
    good = built_messages()["Grid"][0]
    assert v.is_valid(good)
    missing = {k: val for k, val in good.items() if k != "cell_stride"}
    assert [e.message for e in v.iter_errors(missing)] == ["'cell_stride' is a required property"]
    wrong_type = {**good, "column_count": "60"}
    assert not v.is_valid(wrong_type)
    bad_field_type = {**good, "fields": [{"name": "phi", "offset": 0, "type": 42}]}
    assert not v.is_valid(bad_field_type)
    log = validator(foxglove_schemas, "Log")
    line = json.loads(encode(foxglove.log_line(START_NS, "warning", "tick 3 started late", name="world")))
    assert log.is_valid(line)
    assert not log.is_valid({**line, "level": "warning"})
    assert not log.is_valid({**line, "level": 7})


@pytest.mark.processes
def test_the_grids_hold_what_they_declare(clean):
    for topic in ("/viz/phi", "/viz/phi_hat"):
        for grid in clean.json(topic):
            data = np.frombuffer(base64.b64decode(grid["data"], validate=True), dtype="<f4")
            assert [f["type"] for f in grid["fields"]] == [7]  # FLOAT32
            assert grid["cell_stride"] == 4 and grid["row_stride"] == 4 * grid["column_count"]
            rows = data.size // grid["column_count"]
            assert rows * grid["column_count"] == data.size
            assert np.isfinite(data).all() and 0 <= data.min() and data.max() < 2
    phi = np.frombuffer(base64.b64decode(clean.json("/viz/phi")[0]["data"]), dtype="<f4")
    np.testing.assert_allclose(phi, clean.run.grid("phi").ravel(), rtol=1e-6)  # the attached grid (step 1 here)


# ----------------------------------------------------------------------------- the layout


def layout() -> dict:
    return json.loads(LAYOUT.read_text())


def panels_in(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return panels_in(node["first"]) + panels_in(node["second"])


def test_the_layout_ships_as_package_data():
    packaged = importlib.resources.files("world").joinpath("foxglove/layout.json")
    assert packaged.is_file() and json.loads(packaged.read_text()) == layout()
    pyproject = tomllib.loads((Path(__file__).resolve().parents[3] / "pyproject.toml").read_text())
    assert "foxglove/*.json" in pyproject["tool"]["setuptools"]["package-data"]["world"]


def test_the_layout_tree_names_exactly_its_panels():
    data = layout()
    assert sorted(panels_in(data["layout"])) == sorted(data["configById"])
    assert {pid.split("!")[0] for pid in data["configById"]} == {"3D", "Plot", "RosOut"}


@pytest.mark.processes
def test_the_3d_panel_shows_the_scene_and_the_estimate_of_a_real_log(clean):
    (three_d,) = [cfg for pid, cfg in layout()["configById"].items() if pid.startswith("3D!")]
    visible = {t for t, cfg in three_d["topics"].items() if cfg["visible"]}
    assert visible == {"/viz/scene", "/viz/phi_hat"}
    assert clean.schemas["/viz/scene"] == "foxglove.SceneUpdate" and clean.schemas["/viz/phi_hat"] == "foxglove.Grid"
    assert three_d["followTf"] == clean.json("/viz/scene")[0]["entities"][0]["frame_id"]
    entities = {e["id"] for e in clean.json("/viz/scene")[-1]["entities"]}
    assert {"cells", "trails", "region"} | {f"robot/{i}" for i in range(clean.run.n)} <= entities
    grid = three_d["topics"]["/viz/phi_hat"]
    assert grid["colorMode"] == "colormap" and "colorField" not in grid  # Foxglove picks the grid's one field


def plot_paths() -> list[str]:
    return [p["value"] for pid, cfg in layout()["configById"].items() if pid.startswith("Plot!") for p in cfg["paths"]]


def value_at(message: dict, path: str):
    """What a message path's field path names in one message (None where it is left out)."""
    node = message
    for step in path.split("."):
        name, _, index = step.partition("[")
        node = node.get(name) if isinstance(node, dict) else None
        if index and node is not None:
            k = int(index.rstrip("]"))
            node = node[k] if k < len(node) else None
    return node


def test_every_plot_path_of_the_layout_names_a_number_in_its_topics_schema():
    from protocol.keys import topic_of
    from protocol.recording import topic_schema

    paths = plot_paths()
    assert {"/robot/0/state.position.x", "/robot/0/cmd.velocity.x", "/world/truth.cost"} <= set(paths)
    assert "/world/truth.consensus" in paths
    for path in paths:
        topic, field = path.split(".", 1)
        name, data = topic_schema(topic_of(topic)[0].kind)
        assert field_type(datatypes(json.loads(data), name), name, field) in {("float64", False), ("uint32", False)}


@pytest.mark.processes
def test_the_plot_panels_plot_position_command_cost_and_consensus_of_a_real_log(clean):
    for path in plot_paths():
        topic, field = path.split(".", 1)
        values = [value_at(m, field) for m in clean.json(topic)]
        assert all(v is None or isinstance(v, float | int) for v in values), path
        assert sum(v is not None for v in values) > 10, path
    (log_panel,) = [cfg for pid, cfg in layout()["configById"].items() if pid.startswith("RosOut!")]
    found = topic_of(log_panel["topicToRender"])  # warnings only: a smooth run has none
    assert found is not None and schema_name(found[0].kind) == "foxglove.Log"
