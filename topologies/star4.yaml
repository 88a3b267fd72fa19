# yaml-language-server: $schema=../docs/topology.schema.json
# star4: 4 UR5 mobile manipulators, hub robot 1 linked to 2, 3 and 4.
# Robot 1 alone knows sigma_d (b_1 = 1), as in the paper's Section VII.
# Agent order is the stacking order of x. Format: coop/scenario/topology.py, docs/file-formats.md.
version: 1
name: star4
agents:
  - {id: 1, robot: ur5_base, leader: true}
  - {id: 2, robot: ur5_base}
  - {id: 3, robot: ur5_base}
  - {id: 4, robot: ur5_base}
edges: [[1, 2], [1, 3], [1, 4]]
