# yaml-language-server: $schema=../docs/topology.schema.json
# ring8: 8 UR5 mobile manipulators on a ring 1-2-...-8-1.
# Robot 1 alone knows sigma_d (b_1 = 1), as in the paper's Section VII.
# Agent order is the stacking order of x. Format: coop/scenario/topology.py, docs/file-formats.md.
version: 1
name: ring8
agents:
  - {id: 1, robot: ur5_base, leader: true}
  - {id: 2, robot: ur5_base}
  - {id: 3, robot: ur5_base}
  - {id: 4, robot: ur5_base}
  - {id: 5, robot: ur5_base}
  - {id: 6, robot: ur5_base}
  - {id: 7, robot: ur5_base}
  - {id: 8, robot: ur5_base}
edges: [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [7, 8], [8, 1]]
