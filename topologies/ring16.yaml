# yaml-language-server: $schema=../docs/topology.schema.json
# ring16: 16 UR5 mobile manipulators on a ring 1-2-...-16-1 (scaling case).
# Robot 1 alone knows sigma_d (b_1 = 1), as in the paper's Section VII.
# Agent order is the stacking order of x. Format: coop/scenario/topology.py, docs/file-formats.md.
version: 1
name: ring16
agents:
  - {id: 1, robot: ur5_base, leader: true}
  - {id: 2, robot: ur5_base}
  - {id: 3, robot: ur5_base}
  - {id: 4, robot: ur5_base}
  - {id: 5, robot: ur5_base}
  - {id: 6, robot: ur5_base}
  - {id: 7, robot: ur5_base}
  - {id: 8, robot: ur5_base}
  - {id: 9, robot: ur5_base}
  - {id: 10, robot: ur5_base}
  - {id: 11, robot: ur5_base}
  - {id: 12, robot: ur5_base}
  - {id: 13, robot: ur5_base}
  - {id: 14, robot: ur5_base}
  - {id: 15, robot: ur5_base}
  - {id: 16, robot: ur5_base}
edges: [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [7, 8], [8, 9], [9, 10], [10, 11], [11, 12], [12, 13], [13, 14], [14, 15], [15, 16], [16, 1]]
