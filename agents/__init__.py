"""Everything one robot runs: its controller and the shell that connects it to the team.

The math, one equation group per module (docs/NOTES.md gives the equations): `reference`
(layer 0, eqs. 14-15), `observer` (layer 1, 16-18), `regressor` + `adaptive` (layer 2, 24-26),
`interaction` (33-45), `nullspace` (50), `tasks` (46-49), `gains` (31, 32, 42), `kinematics`,
`linalg`, `model` (Pinocchio); `controller` composes them into `Agent.step`. These modules
import numpy, pinocchio and coop.core only: no zenoh, mujoco, msgpack or yaml, no IO.

`node` is the robot's message logic (AgentNode: its sensing and its neighbours' estimates in,
its command and estimate out), transport-agnostic, over coop.wire. `process` is the thin Zenoh
shell of one robot's OS process. Nothing here imports physics_server or mujoco: an agent
process never loads the physics (tests/test_architecture.py checks a spawned `coop agent`).

May import: coop.core, coop.wire.
"""
