"""The array sizes of a scenario's messages, from the scenario alone: what the server checks
each Command against (physics_server.node) and what a record's team fields hold
(coop.results.record), known before the run's first step. Loads nothing of agents/ (the
server's import of it stays free of the controller)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from coop.core.robots import get_robot_type
from coop.core.types import POSE
from coop.model.regressor import parameter_count

if TYPE_CHECKING:
    from coop.scenario.scenarios import Scenario


def command_sizes(scenario: Scenario) -> dict[int, dict[str, int]]:
    """Per robot, the array sizes of its Command (coop.wire.messages): what the server checks
    every Command against and what the record's team fields hold (coop.results.record)."""
    n_pose = scenario.n * POSE
    m = scenario.J_sigma.shape[0]
    out = {}
    for r in scenario.layout.robots:
        nv = get_robot_type(r.robot).nv
        degree = len(scenario.topology.neighbours(r.agent_id))
        out[r.agent_id] = {
            "tau": nv,
            "x_hat": n_pose,
            "zeta_hat": m,
            "h_int_hat": POSE,
            "u_f": POSE,
            "pi_hat": parameter_count(nv),
            "q_hat": nv,
            "next_x_hat": n_pose,
            "next_zeta_hat": m,
            "next_zeta_hat_dot": m,
            "estimate_step": degree,
            "estimate_dropped": degree,
        }
    return out
