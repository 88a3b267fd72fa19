# yaml-language-server: $schema=../docs/topology.schema.json
# mixed4: heterogeneous ring 1-2-3-4-1, UR5 (odd ids) and Panda (even ids) bases
# (Remark 3.1: the robots need not share a model).
# Robot 1 alone knows sigma_d (b_1 = 1), as in the paper's Section VII.
# Agent order is the stacking order of x. Format: coop/scenario/topology.py, docs/file-formats.md.
version: 1
name: mixed4
agents:
  - {id: 1, robot: ur5_base, leader: true}
  - {id: 2, robot: panda_base}
  - {id: 3, robot: ur5_base}
  - {id: 4, robot: panda_base}
edges: [[1, 2], [2, 3], [3, 4], [4, 1]]
