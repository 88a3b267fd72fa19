"""The human part of the wire's documentation, which coop.wire.spec writes into docs/wire.md and
docs/wire.schema.json beside what it reads from coop.wire.messages: FIELDS (unit, shape, meaning
of every message field), SIZES (the symbols of the shapes), MESSAGES (who sends each type),
KEYS (every key expression: its builder in coop.wire.keys, payload, publisher, subscribers),
PROTOCOL (the order of a run) and DROP_MEANINGS (each drop reason); missing_docs names what they
miss or name wrongly against the code.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

from coop.wire import keys
from coop.wire.impairments import LinkStats
from coop.wire.messages import DROP_REASONS, MESSAGE_TYPES


@dataclass(frozen=True)
class FieldDoc:
    """What a field means. `size`: entries of a float64 array as a product of the SIZES
    symbols and integers ("6 N": 6 N entries), "*" for any number; "" for a scalar."""

    unit: str
    meaning: str
    size: str = ""


# The symbols of FieldDoc.size; the test evaluates them on a real run.
SIZES: dict[str, str] = {
    "n": "the joints of the robot (n_i: 8 for ur5_base, 9 for panda_base; the base's two "
    "prismatic joints first)",
    "N": "the robots of the team (the topology's agents)",
    "N_i": "agent i's neighbours in the topology (the sender's for an Estimate, Command or "
    "Final), in the topology's neighbour order",
    "L": f"{LinkStats().as_array().size}, the statistics of one link: delivered, dropped, "
    "stale, uses, age_sum, age_max",
    "R": f"{len(DROP_REASONS)}, the drop reasons (below)",
}

_ID = FieldDoc("-", "the sender's id: 0 for the physics server, the topology id (>= 1) of an agent")
_POSE = "m, rad"
FIELDS: dict[str, dict[str, FieldDoc]] = {
    "sensing": {
        "sender": _ID,
        "step": FieldDoc("-", "the lockstep step k this reading is of (t = k dt)"),
        "q": FieldDoc("m, rad", "robot i's joint positions (noisy if the run's noise is on)", "n"),
        "q_dot": FieldDoc("m/s, rad/s", "robot i's joint velocities (noisy if noise is on)", "n"),
        "wrench": FieldDoc(
            "N, N m",
            "the tool's force/torque reading [f; m]: the tool on the object, world axes, "
            "moment about the tool point (noisy if noise is on)",
            "6",
        ),
        "held": FieldDoc(
            "-",
            "ids (whole numbers carried as float64) of the robots whose torque the server "
            "holds at step k (policy hold: it does not wait for their Command(k)); empty "
            "while every robot is served",
            "*",
        ),
        "silent": FieldDoc(
            "-",
            "ids (as float64) of held robots whose Command(k - 1) did not come: their "
            "Estimate(k - 1) is not used",
            "*",
        ),
    },
    "estimate": {
        "sender": _ID,
        "step": FieldDoc("-", "always -1: the priors, which the neighbours use at step 0"),
        "x_hat": FieldDoc(
            _POSE,
            "layer 1, eq. (17): agent i's estimate x_hat^i of every robot's controlled frame, "
            "stacked in topology order, 6 per robot: position [m] and ZYX Euler angles [rad]",
            "6 N",
        ),
        "zeta_hat": FieldDoc(
            "m/s, rad/s",
            "layer 0, eq. (15): agent i's estimate of the task reference "
            "zeta_d = sigma_d_dot + k_sigma sigma_d",
            "6",
        ),
        "zeta_hat_dot": FieldDoc("m/s^2, rad/s^2", "the time derivative of zeta_hat", "6"),
    },
    "command": {
        "sender": _ID,
        "step": FieldDoc("-", "the step k this torque is for"),
        "tau": FieldDoc(
            "N, N m",
            "the commanded joint efforts of step k (forces on the base's prismatic joints, "
            "torques on the arm's), before the server clips them to the effort limits",
            "n",
        ),
        "x_hat": FieldDoc(
            _POSE,
            "telemetry: x_hat^i as it entered step k, the value Command(k - 1)'s next_x_hat "
            "carried (the priors at k = 0; next_x_hat carries the step's update)",
            "6 N",
        ),
        "zeta_hat": FieldDoc(
            "m/s, rad/s",
            "telemetry: zeta_hat_i as it entered step k, the value Command(k - 1)'s "
            "next_zeta_hat carried",
            "6",
        ),
        "h_int_hat": FieldDoc(
            "N, N m",
            "telemetry, eq. (38): the estimated internal wrench [f; m] on the object, world "
            "axes, about the object's centre of mass (zeros under kinematic control)",
            "6",
        ),
        "u_f": FieldDoc(
            "N s, N m s (times k_f)",
            "telemetry, eq. (41): the force loop's integral k_f * integral of "
            "(h_int_d - h_int_hat) dt",
            "6",
        ),
        "kappa": FieldDoc(
            "N m s/rad", "telemetry, eqs. (44)-(45): the adaptive gain kappa_i (0 if kinematic)"
        ),
        "s_norm": FieldDoc("rad/s, m/s", "telemetry: ||s_i|| = ||q_sigma_dot - q_dot||"),
        "pi_hat": FieldDoc(
            "kg, kg m, kg m^2, N m s/rad, kg m^2",
            "telemetry, eq. (25): the parameter estimate used at step k (coop.model.regressor "
            "order: 10 inertial per body, viscous friction, armature); the server judges it "
            "against the plant's parameters (coop.evaluation.truth)",
            "12 n",
        ),
        "q_hat": FieldDoc(
            "m, rad", "telemetry: the joint positions step k used (the joint-state estimate)", "n"
        ),
        "next_x_hat": FieldDoc(
            _POSE,
            "for the neighbours, layer 1, eq. (17): x_hat^i after step k's update, which they use "
            "at step k + 1 (the estimate message's x_hat)",
            "6 N",
        ),
        "next_zeta_hat": FieldDoc(
            "m/s, rad/s", "for the neighbours, layer 0, eq. (15): zeta_hat_i for step k + 1", "6"
        ),
        "next_zeta_hat_dot": FieldDoc(
            "m/s^2, rad/s^2", "for the neighbours: the time derivative of next_zeta_hat", "6"
        ),
        "estimate_step": FieldDoc(
            "-",
            "per neighbour: the sent step of the estimate used at step k (k - 1 without delays), "
            "a whole number as float64",
            "N_i",
        ),
        "estimate_dropped": FieldDoc(
            "-", "per neighbour: its estimates lost on the link up to step k (as float64)", "N_i"
        ),
    },
    "ready": {
        "sender": _ID,
        "step": FieldDoc(
            "-",
            "-1: subscribed and priors exchanged with every neighbour; k >= 0: a heartbeat of "
            "an agent blocked at step k",
        ),
    },
    "control": {
        "sender": _ID,
        "step": FieldDoc("-", "the sender's step when it was sent"),
        "command": FieldDoc(
            "-",
            "'finish' (server: send your Final, then exit), 'abort' (server: exit now), "
            "'fault' (agent, on its fault key: its step failed)",
        ),
        "reason": FieldDoc("-", "why, for 'abort' and 'fault' (one line); else empty"),
    },
    "final": {
        "sender": _ID,
        "step": FieldDoc("-", "the last step the agent completed"),
        "state": FieldDoc(
            "-",
            "every number of the controller's state as concatenated float64 (x_hat, zeta_hat, "
            "zeta_hat_dot, pi_hat, u_f, ...): hashed into the run's state_hash",
        ),
        "step_us_median": FieldDoc("us", "the median wall time of the agent's control step"),
        "step_us_p99": FieldDoc("us", "its 99th percentile"),
        "link_stats": FieldDoc(
            "-",
            "per neighbour, L statistics of its incoming link (counts and ages in steps, "
            "as float64)",
            "L N_i",
        ),
        "dropped": FieldDoc(
            "-", "the messages the agent dropped, per reason in the order below (as float64)", "R"
        ),
    },
}

DROP_MEANINGS: dict[str, str] = {
    "undecodable": "not bytes, not msgpack, truncated, or not of the layout above",
    "oversized": "longer than 64 KiB",
    "version": "another schema version",
    "type": "another message type",
    "field": "a field missing or of the wrong wire type",
    "non_finite": "a NaN or inf in an array or a float",
    "size": "an array of another size than the receiver expects",
    "sender": "a sender id other than the owner of the key it came on",
    "stale": "a step already received or used",
    "future": "a step the lockstep cannot have reached yet",
}


@dataclass(frozen=True)
class KeyDoc:
    """One key expression: the keys.py function that builds it, what travels on it."""

    builder: str  # a function of coop.wire.keys (by name: missing_docs reports a stale one)
    args: tuple[str, ...]  # placeholders: "<run>", "<i>"
    payload: str  # the message TYPEs, ", " between two, or "" (a liveliness token)
    publisher: str
    subscribers: str

    @property
    def payloads(self) -> tuple[str, ...]:
        return tuple(self.payload.split(", ")) if self.payload else ()

    @property
    def key(self) -> str:
        build: Callable[..., str] = getattr(keys, self.builder)
        return build(*self.args)


_RUN, _I = "<run>", "<i>"
KEYS: tuple[KeyDoc, ...] = (
    KeyDoc("sensing_key", (_RUN, _I), "sensing", "server", "agent i"),
    KeyDoc(
        "step_key",
        (_RUN, _I),
        "command, estimate",
        "agent i: Command(k) each step (one publication for both readers), its priors "
        "Estimate(-1) before step 0",
        "server (the commands), the neighbours of i (each command's next_* estimate, the priors)",
    ),
    KeyDoc("final_key", (_RUN, _I), "final", "agent i", "server"),
    KeyDoc("ready_key", (_RUN, _I), "ready", "agent i", "server"),
    KeyDoc("fault_key", (_RUN, _I), "control", "agent i ('fault')", "server"),
    KeyDoc("control_key", (_RUN,), "control", "server ('finish', 'abort')", "every agent"),
    KeyDoc(
        "hello_key",
        (_RUN, _I),
        "ready",
        "agent i, only in the Zenoh floor benchmark (coop.bench.floor), not in a run",
        "the neighbours of i",
    ),
    KeyDoc(
        "liveliness_key",
        (_RUN, _I, "<incarnation>"),
        "",
        "a liveliness token of one process of agent i (the server: i = 0), `<incarnation>` "
        "unique to that process (its pid and a nonce): watch `@/alive/*/*`",
        "server (all), agents (the server's)",
    ),
)

# Who sends each message type, and the one-line role (the class docstrings say the rest).
MESSAGES: dict[str, str] = {
    "sensing": "server -> agent i, every step",
    "estimate": "agent i -> its neighbours, its priors (step -1) before step 0",
    "command": "agent i -> server and its neighbours, every step (one publication)",
    "ready": "agent i -> server, control plane",
    "control": "server -> agents, or agent -> server on its fault key, control plane",
    "final": "agent i -> server, once at the end of a run",
}

PROTOCOL: tuple[str, ...] = (
    "Every process declares its liveliness token (`@/alive/<i>/<incarnation>`, the server's i "
    "is 0; one incarnation per process, so that a replaced process's late lease lapse names "
    "only that process). Each agent "
    "subscribes to its own sensing key, each neighbour's step key and the control key; the "
    "server to every agent's step key.",
    "Start barrier: each agent publishes its priors, `estimate` with step -1 on its step key, "
    "again and again "
    "until it holds every neighbour's, then `ready` (step -1), also repeated. The server sends "
    "step 0 only when every agent of the topology is alive, ready and subscribed to its sensing.",
    "Step k (k = 0 .. steps - 1): the server publishes each agent's own `sensing` (step k). "
    "Agent i waits for it and for every neighbour's estimate of step k - 1 (the `next_*` "
    "fields of its `command` of step k - 1; the priors at k = 0), steps its controller, and "
    "publishes its `command` (step k) on its step key: one publication, which the server reads "
    "for the torque and the neighbours for the estimate. The server waits for every `command` "
    "of step k, then advances the physics one period dt. A `sensing` of step k + 1 means step "
    "k is done everywhere.",
    "An agent blocked on a step for a while (its neighbours, the server) sends `ready` with that "
    "step as a heartbeat, so that the server can tell it from a hung one.",
    "End: the server publishes `control` 'finish' (repeated until answered); each agent "
    "answers with its `final` and exits. On a fault the server publishes `control` 'abort' "
    "with the reason; an agent whose step fails publishes `control` 'fault' on its fault key.",
    "Receivers drop, and count per reason, any payload that does not decode, comes from "
    "another sender than the key's owner, or has a step out of order (drop reasons below).",
)


def missing_docs() -> list[str]:
    """What the documentation misses or names wrongly: message types and fields without an entry
    in FIELDS or MESSAGES and entries naming none, keys.py functions without a KeyDoc and KeyDocs
    naming none, drop reasons likewise; one line each."""
    out = []
    types = {cls.TYPE: cls for cls in MESSAGE_TYPES}
    for name in sorted(set(FIELDS) - set(types)):
        out.append(f"{name}: documented, but there is no message type {name!r}")
    for name, cls in types.items():
        have = {f.name for f in fields(cls)}
        documented = set(FIELDS.get(name, {}))
        out += [f"{name}.{f}: no entry in FIELDS" for f in sorted(have - documented)]
        out += [f"{name}.{f}: documented, but no such field" for f in sorted(documented - have)]
        if name not in MESSAGES:
            out.append(f"{name}: no entry in MESSAGES")
    builders = {n for n in dir(keys) if n.endswith("_key") and callable(getattr(keys, n))}
    documented_keys = {k.builder for k in KEYS}
    out += [f"keys.{n}: no entry in KEYS" for n in sorted(builders - documented_keys)]
    out += [f"KEYS: keys.{n} does not exist" for n in sorted(documented_keys - builders)]
    out += [
        f"drop reason {r}: no entry in DROP_MEANINGS"
        for r in DROP_REASONS
        if r not in DROP_MEANINGS
    ]
    out += [
        f"drop reason {r}: documented, but not in DROP_REASONS"
        for r in DROP_MEANINGS
        if r not in DROP_REASONS
    ]
    return out
