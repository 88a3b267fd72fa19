"""The generated documentation against the code: docs/file-formats.md and the JSON Schemas of
the topology and experiment files (coop.scenario.schema), and docs/cli.md (typer's own docs
utility over the `coop` app in cli.py).

- each generated file is what its generator writes now (regenerate: `python -m
  coop.scenario.schema`; `typer cli utils docs --name coop --output docs/cli.md`);
- the schemas are valid JSON Schemas, every shipped topology and experiment file validates
  against its schema, and a file the loader refuses for an unknown or missing key or a wrong
  type is refused by the schema too;
- the shipped topologies name the module that reads them, and it exists;
- the topology and experiment of docs/getting-started.md validate and load.
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest

from coop.core.errors import ConfigError, TopologyError
from coop.scenario import schema
from coop.scenario.experiment import parse_experiment
from coop.scenario.files import parse_yaml
from coop.scenario.topology import parse_topology

ROOT = Path(__file__).resolve().parents[2]
TOPOLOGIES = sorted((ROOT / "topologies").glob("*.yaml"))
EXPERIMENTS = sorted((ROOT / "experiments").glob("*.yaml"))
CLI_MD = ROOT / "docs" / "cli.md"
CLI_DOCS = ["-m", "typer", "cli", "utils", "docs", "--name", "coop"]


def _validator(path: str) -> jsonschema.Draft202012Validator:
    document = json.loads((ROOT / path).read_text())
    jsonschema.Draft202012Validator.check_schema(document)
    return jsonschema.Draft202012Validator(document)


def test_the_file_formats_page_and_schemas_are_what_the_generator_writes():
    assert schema.stale(ROOT) == [], f"out of date: run {schema.GENERATOR}"


def test_the_generator_check_mode_names_a_stale_file(tmp_path, capsys, monkeypatch):
    for path, text in schema.outputs().items():
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text(text)
    assert schema.stale(tmp_path) == []
    (tmp_path / schema.FILE_FORMATS_MD).write_text("# hand-edited\n")
    assert schema.stale(tmp_path) == [schema.FILE_FORMATS_MD]
    monkeypatch.setattr(schema, "ROOT", tmp_path)
    assert schema.main(["--check"]) == 1
    assert schema.FILE_FORMATS_MD in capsys.readouterr().err


def test_the_cli_reference_is_what_typer_generates_from_the_app(tmp_path):
    out = tmp_path / "cli.md"
    proc = subprocess.run(
        [sys.executable, *CLI_DOCS, "--output", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert CLI_MD.read_text() == out.read_text(), (
        "docs/cli.md is out of date: run typer cli utils docs --name coop --output docs/cli.md"
    )


def test_the_schemas_are_valid_and_every_page_key_is_in_them():
    topo = _validator(schema.TOPOLOGY_SCHEMA).schema
    exp = _validator(schema.EXPERIMENT_SCHEMA).schema
    page = (ROOT / schema.FILE_FORMATS_MD).read_text()
    for key in [*topo["properties"], *exp["properties"]]:
        assert f"`{key}`" in page, key


@pytest.mark.parametrize("path", TOPOLOGIES, ids=lambda p: p.name)
def test_every_shipped_topology_validates_against_its_schema(path):
    data = parse_yaml(path.read_text())
    errors = [e.message for e in _validator(schema.TOPOLOGY_SCHEMA).iter_errors(data)]
    assert not errors, errors
    parse_topology(data, str(path))  # and the loader takes it


@pytest.mark.parametrize("path", EXPERIMENTS, ids=lambda p: p.name)
def test_every_shipped_experiment_validates_against_its_schema(path):
    data = parse_yaml(path.read_text())
    errors = [e.message for e in _validator(schema.EXPERIMENT_SCHEMA).iter_errors(data)]
    assert not errors, errors


RING = {
    "version": 1,
    "name": "pair",
    "agents": [{"id": 1, "robot": "ur5_base", "leader": True}, {"id": 2, "robot": "ur5_base"}],
    "edges": [[1, 2]],
}


@pytest.mark.parametrize(
    "change",
    [
        {"colour": "red"},  # unknown top-level key
        {"version": 2},
        {"name": ""},
        {"agents": [{"id": 1, "robot": "ur5_base", "leader": True, "size": 3}]},
        {"agents": [{"id": 1, "robot": "abb_base", "leader": True}]},
        {"agents": [{"id": 0, "robot": "ur5_base", "leader": True}]},
        {"agents": [{"id": 1, "robot": "ur5_base", "leader": "yes"}]},
        {"agents": [{"id": 1, "robot": "ur5_base", "leader": True, "base": {"x": 1.0}}]},
        {"edges": [[1, 2, 3]]},
        {"impairments": {"default": {"loss": 2.0}}},
        {"impairments": {"default": {"lag": 1}}},
    ],
)
def test_a_topology_the_loader_refuses_for_its_shape_the_schema_refuses_too(change):
    data = {**RING, **change}
    assert not _validator(schema.TOPOLOGY_SCHEMA).is_valid(data)
    with pytest.raises(TopologyError):
        parse_topology(data, "bad.yaml")


@pytest.mark.parametrize(
    "change",
    [
        {"colour": "red"},
        {"version": 3},
        {"seconds": -1.0},
        {"scenario": "case3"},
        {"seed": 1, "seeds": [0, 1]},
        {"seeds": [0, 0]},
        {"gains": {"k_o": 0}},
        {"noise": "loud"},
        {"sweep": {"loss": []}},
        {"impairments": {"links": [{"from": 2, "loss": 0.1}]}},
    ],
)
def test_an_experiment_the_loader_refuses_for_its_shape_the_schema_refuses_too(change):
    data = {"version": 1, "scenario": "case2", "topology": "ring4", "seconds": 0.01, **change}
    assert not _validator(schema.EXPERIMENT_SCHEMA).is_valid(data)
    with pytest.raises(ConfigError):
        parse_experiment(data, str(ROOT / "experiments" / "bad.yaml"))


@pytest.mark.parametrize("path", TOPOLOGIES, ids=lambda p: p.name)
def test_the_shipped_topologies_name_modules_that_exist(path):
    named = re.findall(r"coop/[\w/]+\.py", path.read_text())
    assert "coop/scenario/topology.py" in named
    assert all((ROOT / n).exists() for n in named), named


def test_the_getting_started_files_validate_and_load(tmp_path):
    """The topology and experiment of docs/getting-started.md, as a reader would save them:
    valid against their schemas, and the loaders take them (every sweep point validated)."""
    from coop.scenario.experiment import load_experiment
    from coop.scenario.topology import load_topology

    page = (ROOT / "docs" / "getting-started.md").read_text()
    blocks = re.findall(r"```yaml\n(.*?)```", page, flags=re.S)
    by_name = {parse_yaml(b)["name"]: b for b in blocks}
    assert set(by_name) == {"triangle3", "squeeze3"}, sorted(by_name)
    for name, text in by_name.items():
        (tmp_path / f"{name}.yaml").write_text(text)
    topo = parse_yaml(by_name["triangle3"])
    assert _validator(schema.TOPOLOGY_SCHEMA).is_valid(topo)
    assert load_topology(tmp_path / "triangle3.yaml").n == 3
    exp = parse_yaml(by_name["squeeze3"])
    assert _validator(schema.EXPERIMENT_SCHEMA).is_valid(exp)
    assert len(load_experiment(tmp_path / "squeeze3.yaml").points()) == 6  # 3 delays x 2 seeds
