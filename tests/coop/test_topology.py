"""Topology files: one contract test over every shipped file, one test per validation error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from coop.core.errors import TopologyError
from coop.scenario.topology import BasePlacement, Topology, load_topology, parse_topology, spectrum

TOPOLOGY_DIR = Path(__file__).resolve().parents[2] / "topologies"
TOPOLOGY_FILES = sorted(TOPOLOGY_DIR.glob("*.yaml"))
EIGEN_TOL = 1e-9  # zero eigenvalue and symmetry tolerance of the Laplacian

VALID = """\
version: 1
name: demo
agents:
  - {id: 1, robot: ur5_base, leader: true}
  - {id: 2, robot: ur5_base}
  - {id: 3, robot: panda_base, base: {x: 0.0, y: 1.2, yaw: 0.5}}
  - {id: 4, robot: ur5_base}
edges: [[1, 2], [2, 3], [3, 4], [4, 1]]
"""


def test_shipped_files_exist():
    names = {path.stem for path in TOPOLOGY_FILES}
    expected = {"ring4", "line4", "star4", "complete4", "ring8", "ring16", "mixed4"}
    assert expected <= names, f"missing topology files: {sorted(expected - names)}"


@pytest.mark.parametrize("path", TOPOLOGY_FILES, ids=lambda p: p.stem)
def test_topology_file_contract(path: Path):
    topology = load_topology(path)
    assert topology.name == path.stem, "the name field must match the file name"
    assert path.read_text().startswith("#"), "every topology file starts with a comment header"
    assert len(topology.components()) == 1, "graph must be connected"
    assert topology.leader_mask().any(), "at least one leader (b_i = 1)"
    L = topology.laplacian()
    assert L.shape == (topology.n, topology.n)
    assert np.allclose(L, L.T, atol=EIGEN_TOL), "Laplacian must be symmetric"
    assert np.allclose(L.sum(axis=1), 0.0, atol=EIGEN_TOL), "Laplacian rows must sum to zero"
    eigenvalues = spectrum(topology)
    assert abs(eigenvalues[0]) < EIGEN_TOL, f"spectrum[0] = {eigenvalues[0]} must be 0"
    assert eigenvalues[1] > EIGEN_TOL, f"spectrum[1] = {eigenvalues[1]} must be > 0 (connected)"
    for agent_id in topology.ids:
        for neighbour in topology.neighbours(agent_id):
            assert agent_id in topology.neighbours(neighbour), "edges are undirected"


def test_ring4_structure():
    topology = load_topology(TOPOLOGY_DIR / "ring4.yaml")
    assert topology.ids == (1, 2, 3, 4)
    assert topology.neighbours(1) == (2, 4)
    assert topology.index_of(3) == 2
    assert topology.leader_mask().tolist() == [True, False, False, False]
    assert np.allclose(spectrum(topology), [0.0, 2.0, 2.0, 4.0])


def test_mixed4_alternates_robot_types():
    topology = load_topology(TOPOLOGY_DIR / "mixed4.yaml")
    assert [a.robot for a in topology.agents] == ["ur5_base", "panda_base"] * 2
    assert topology.agents[0].leader


def test_parse_valid_with_base_placement(tmp_path: Path):
    path = tmp_path / "demo.yaml"
    path.write_text(VALID)
    topology = load_topology(path)
    assert isinstance(topology, Topology)
    assert topology.agents[2].base == BasePlacement(x=0.0, y=1.2, yaw=0.5)
    assert topology.agents[0].base is None
    assert topology.source == str(path)


def test_index_of_unknown_id_is_one_line():
    topology = parse_topology(_yaml(VALID), "demo")
    with pytest.raises(TopologyError) as info:
        topology.index_of(9)
    _assert_one_line(info, "unknown agent id 9")


def _yaml(text: str) -> dict:
    return yaml.safe_load(text)


def _assert_one_line(info: pytest.ExceptionInfo, substring: str) -> None:
    message = str(info.value)
    assert "\n" not in message, f"message must be one line: {message!r}"
    assert substring in message, f"{substring!r} not in {message!r}"


BAD_CASES = {
    "not_a_mapping": ("- 1\n- 2\n", "top level must be a mapping, got list"),
    "unknown_key": (
        VALID + "colour: red\n",
        "unknown key(s) 'colour' in top level; valid keys: version, name, agents, edges",
    ),
    "missing_key": (VALID.replace("name: demo\n", ""), "missing key(s) 'name' in top level"),
    "wrong_version": (
        VALID.replace("version: 1", "version: 2"),
        "unsupported version 2; supported: 1",
    ),
    "wrong_type_id": (
        VALID.replace("{id: 2,", "{id: two,"),
        "field 'agents[1].id' must be a positive int, got str 'two'",
    ),
    "wrong_type_leader": (
        VALID.replace("leader: true", "leader: 1"),
        "field 'agents[0].leader' must be a bool, got int 1",
    ),
    "wrong_type_name": (
        VALID.replace("name: demo", "name: [a]"),
        "field 'name' must be a non-empty str",
    ),
    "wrong_type_base": (
        VALID.replace("y: 1.2", "y: far"),
        "field 'agents[2].base.y' must be a finite number, got str 'far'",
    ),
    "unknown_agent_key": (
        VALID.replace("{id: 2,", "{id: 2, colour: red,"),
        "unknown key(s) 'colour' in agents[1]; valid keys: id, robot, leader, base",
    ),
    "duplicate_id": (
        VALID.replace("{id: 4,", "{id: 2,"),
        "duplicate agent id 2 (agents[1] and agents[3])",
    ),
    "unknown_robot": (
        VALID.replace("{id: 2, robot: ur5_base}", "{id: 2, robot: ur10}"),
        "agents[1].robot: unknown robot type 'ur10'; valid types: ",
    ),
    "edge_unknown_id": (
        VALID.replace("[4, 1]]", "[4, 9]]"),
        "edges[3] = [4, 9] names unknown agent id 9; agent ids: 1, 2, 3, 4",
    ),
    "edge_not_a_pair": (VALID.replace("[4, 1]]", "[4]]"), "field 'edges[3]' must be a pair"),
    "self_loop": (VALID.replace("[4, 1]]", "[4, 1], [3, 3]]"), "edges[4] = [3, 3] is a self-loop"),
    "duplicate_edge": (
        VALID.replace("[4, 1]]", "[4, 1], [2, 1]]"),
        "edges[4] = [2, 1] duplicates edges[0] = [1, 2] (edges are undirected)",
    ),
    "disconnected": (
        VALID.replace("edges: [[1, 2], [2, 3], [3, 4], [4, 1]]", "edges: [[1, 2], [3, 4]]"),
        "graph is disconnected: components {1, 2} and {3, 4}",
    ),
    "no_leader": (VALID.replace(", leader: true", ""), "no leader"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_validation_error_is_one_line(tmp_path: Path, case: str):
    text, expected = BAD_CASES[case]
    path = tmp_path / f"{case}.yaml"
    path.write_text(text)
    with pytest.raises(TopologyError) as info:
        load_topology(path)
    _assert_one_line(info, expected)
    assert str(path) in str(info.value), "the message names the file"


def test_unknown_robot_lists_valid_types(tmp_path: Path):
    path = tmp_path / "robot.yaml"
    path.write_text(VALID.replace("{id: 2, robot: ur5_base}", "{id: 2, robot: ur10}"))
    with pytest.raises(TopologyError) as info:
        load_topology(path)
    _assert_one_line(info, "ur5_base")
    _assert_one_line(info, "panda_base")


def test_file_not_found(tmp_path: Path):
    path = tmp_path / "absent.yaml"
    with pytest.raises(TopologyError) as info:
        load_topology(path)
    _assert_one_line(info, f"{path}: topology file not found")


def test_malformed_yaml_names_line(tmp_path: Path):
    path = tmp_path / "broken.yaml"
    path.write_text("version: 1\nname: broken\nagents: [\n  {id: 1, robot: ur5_base\nedges: []\n")
    with pytest.raises(TopologyError) as info:
        load_topology(path)
    _assert_one_line(info, "malformed YAML at line ")


def test_three_components_named(tmp_path: Path):
    path = tmp_path / "three.yaml"
    path.write_text(VALID.replace("edges: [[1, 2], [2, 3], [3, 4], [4, 1]]", "edges: [[1, 2]]"))
    with pytest.raises(TopologyError) as info:
        load_topology(path)
    _assert_one_line(info, "components {1, 2}, {3} and {4}")


def test_parse_topology_accepts_parsed_mapping():
    topology = parse_topology(_yaml(VALID), "inline")
    assert topology.n == 4
    with pytest.raises(TopologyError) as info:
        parse_topology({"version": 1}, "inline")
    _assert_one_line(info, "inline: missing key(s) 'name', 'agents', 'edges' in top level")
