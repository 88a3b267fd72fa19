"""Zenoh key expressions: the one module that builds them (README has the table).

Every key lives under `coop/<run>/`, where <run> names one run so that several runs can share a
router. Per-agent keys name the agent explicitly: an agent subscribes to its own sensing key and
to each neighbour's step key, never to a wildcard over agents. The control plane lives
under an `@` chunk, which no wildcard `*`/`**` over data keys can match.
"""

from __future__ import annotations

import os
import secrets

from coop.core.errors import ConfigError

PREFIX = "coop"


def check_run(run: str) -> str:
    """`run` if it can be a key prefix coop/<run>/ (ConfigError naming it otherwise)."""
    if not run or any(c in run for c in "/*$?#@ "):
        raise ConfigError(
            f"run name '{run}' must be non-empty without '/', '*', '$', '?', '#', '@' or spaces"
        )
    return run


def sensing_key(run: str, agent_id: int) -> str:
    """Server -> agent: that agent's own sensing (Sensing)."""
    return f"{PREFIX}/{check_run(run)}/agent/{agent_id}/sensing"


def step_key(run: str, agent_id: int) -> str:
    """Agent -> the server and its neighbours: its Command of step k (the torque, the
    telemetry and its estimate for step k + 1: one publication that both read) and, before
    step 0, its priors (Estimate(-1))."""
    return f"{PREFIX}/{check_run(run)}/agent/{agent_id}/step"


def final_key(run: str, agent_id: int) -> str:
    """Agent -> server at the end of a run: its state and counters (Final)."""
    return f"{PREFIX}/{check_run(run)}/agent/{agent_id}/final"


def ready_key(run: str, agent_id: int) -> str:
    """Control plane, agent -> server: the agent has subscribed and published its priors."""
    return f"{PREFIX}/{check_run(run)}/@/ready/{agent_id}"


def fault_key(run: str, agent_id: int) -> str:
    """Control plane, agent -> server: the agent's step failed (Control 'fault', the reason)."""
    return f"{PREFIX}/{check_run(run)}/@/fault/{agent_id}"


def hello_key(run: str, agent_id: int) -> str:
    """Control plane, agent -> its neighbours: the handshake of the Zenoh floor benchmark
    (coop.bench.floor), on a key of its own so that the data keys carry only lockstep traffic."""
    return f"{PREFIX}/{check_run(run)}/@/hello/{agent_id}"


def control_key(run: str) -> str:
    """Control plane, server -> agents: start / stop."""
    return f"{PREFIX}/{check_run(run)}/@/control"


def liveliness_key(run: str, agent_id: int | str, incarnation: str | None = None) -> str:
    """Liveliness token of one process: agent id (0 for the server, "*": every agent) and the
    process's `incarnation` (new_incarnation()); without one, the pattern that matches every
    incarnation of that id (to watch, query, or grant). A token per process, not per id: the
    late lease lapse of a dead or stopped process then names that process, never the healthy
    one that replaced it under the same id (physics_server.team)."""
    return f"{PREFIX}/{check_run(run)}/@/alive/{agent_id}/{incarnation or '*'}"


def new_incarnation() -> str:
    """A key chunk unique to this process and this call: its pid and a random nonce."""
    return f"p{os.getpid()}x{secrets.token_hex(4)}"


def liveliness_owner(key: str) -> tuple[int, str] | None:
    """(agent id, incarnation) of a liveliness token's key; None for another key."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[-3] != "alive" or not parts[-2].isdigit():
        return None
    return int(parts[-2]), parts[-1]
