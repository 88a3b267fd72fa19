"""Message schemas: the one module that defines what goes on the wire.

Each message is a frozen dataclass with `encode() -> bytes` and `decode(bytes)`. Payloads are
msgpack maps with the schema version `v`, the message type `type`, the sender id and the step k;
arrays travel as raw little-endian float64 bytes with their length, so a run is bit-exact
whichever transport carries it. Decoded arrays are read-only views of the payload (a message is
immutable; copying every array would cost ~0.5 us each). The physics server's sender id is 0;
agents use their topology id (>= 1).

`decode` accepts a payload only if it is well formed: at most MAX_PAYLOAD bytes of msgpack, a map
of this schema version and message type, every field present with its wire type (a bool is not
an int), every array whole float64 and every number finite. Anything else raises SchemaError,
whose `reason` (DROP_REASONS) receivers count by; `check_sizes` adds the array sizes a receiver
expects. What a receiver can use beyond that (sender, step) it checks itself (agents.node,
physics_server.node).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import Field, dataclass, field, fields
from functools import cache
from typing import Any, ClassVar, Self

import msgpack
import numpy as np

from coop.core.errors import SchemaError

# 2: Command.estimate_step/_dropped, Final.link_stats (impairments); 3: Final.dropped
SCHEMA_VERSION = 4
SERVER_ID = 0
# Generous: the largest message of a 16-robot team (a Final: state, link stats) is ~5 KB.
MAX_PAYLOAD = 64 * 1024  # [bytes]
# Why a receiver drops a message; the Final carries an agent's counts in this order.
DROP_REASONS = (
    "undecodable",  # not bytes, not msgpack, truncated, or not a map
    "oversized",  # longer than MAX_PAYLOAD
    "version",  # another schema version
    "type",  # another message type
    "field",  # a field missing or of the wrong wire type
    "non_finite",  # a NaN or inf in an array or a float
    "size",  # an array of another size than the receiver's
    "sender",  # a sender id other than the owner of the key it came on
    "stale",  # a step already received or used
    "future",  # a step the lockstep cannot have reached yet
)
_F64 = np.dtype("<f8")
# The last byte of a little-endian float64 holds its sign and the top 7 bits of its exponent: all
# set (0x7f, 0xff) for NaN and inf, and for no finite |x| < 2**1009. A scan of these bytes (~0.4 us)
# clears a message's arrays; np.isfinite (~2 us) decides only when it finds one.
_TOP_BYTES_ALL_SET = b"\x7f\xff"
_NONE = np.zeros(0)  # default of optional array fields
_NONE.flags.writeable = False
# The exact wire type(s) accepted for each scalar annotation (msgpack gives ints for whole
# floats; exact types, so that a bool, a subclass of int, is not taken for one).
_SCALAR_TYPES = {"int": (int,), "float": (float, int), "str": (str,), "bytes": (bytes,)}
_MISSING = object()


def _pack_array(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype=_F64).tobytes()


def _wire_name(raw: object) -> str:
    return "missing" if raw is _MISSING else f"a {type(raw).__name__}"


@cache
def _schema(cls: type[_Message]) -> tuple[tuple[str, tuple[type, ...] | None], ...]:
    """Each field of message class `cls` in order, with the wire types its value may have
    (None: a float64 array). dataclasses.fields() costs ~1.5 us, too much for every message."""
    if hasattr(cls, "__post_init__"):  # decode does not call __init__
        raise TypeError(f"{cls.__name__}: a message class cannot have __post_init__")
    schema = tuple(
        # f.type is the annotation's text (from __future__ import annotations)
        (f.name, None if f.name in cls.ARRAYS else _SCALAR_TYPES[str(f.type)])
        for f in fields(cls)
    )
    if tuple(name for name, types in schema if types is None) != cls.ARRAYS:
        raise TypeError(f"{cls.__name__}: ARRAYS must list its array fields in field order")
    return schema


class _Message:
    """Base of the message classes, each a frozen dataclass with at least these fields."""

    TYPE: ClassVar[str]
    ARRAYS: ClassVar[tuple[str, ...]] = ()
    # Declarations for the type checker only (no class attributes): the fields every message
    # has, and what @dataclass sets on each subclass (dataclasses.fields takes a dataclass).
    __dataclass_fields__: ClassVar[dict[str, Field[Any]]]
    sender: int
    step: int

    def encode(self) -> bytes:
        body = {"v": SCHEMA_VERSION, "type": self.TYPE}
        # the ignore: mypy does not see a class as Hashable, for functools.cache (mypy#11470)
        for name, scalar_types in _schema(type(self)):  # type: ignore[arg-type]
            value = getattr(self, name)
            body[name] = value if scalar_types else _pack_array(value)
        return msgpack.packb(body, use_bin_type=True)

    @classmethod
    def decode(cls, payload: object) -> Self:
        """The message in `payload`; SchemaError (with its `reason`) if it is malformed."""
        if type(payload) is not bytes and type(payload) is not bytearray:
            raise SchemaError(f"payload is a {type(payload).__name__}, not bytes", "undecodable")
        if len(payload) > MAX_PAYLOAD:
            raise SchemaError(
                f"payload of {len(payload)} bytes (at most {MAX_PAYLOAD})", "oversized"
            )
        try:
            body = msgpack.unpackb(payload, raw=False)
        except Exception as exc:  # msgpack raises several unrelated types
            raise SchemaError(
                f"undecodable payload ({type(exc).__name__})", "undecodable"
            ) from None
        if type(body) is not dict:
            raise SchemaError(f"payload is a {type(body).__name__}, not a map", "undecodable")
        version = body.get("v")
        if version != SCHEMA_VERSION or type(version) is not int:
            raise SchemaError(
                f"schema version {version!r} (supported: {SCHEMA_VERSION})", "version"
            )
        if body.get("type") != cls.TYPE:
            raise SchemaError(f"message type {body.get('type')!r}, expected '{cls.TYPE}'", "type")
        values = {}
        arrays = []  # the raw bytes of the array fields, in ARRAYS order
        for name, scalar_types in _schema(cls):  # type: ignore[arg-type]  # mypy#11470
            raw = body.get(name, _MISSING)
            if scalar_types is None:
                if type(raw) is not bytes or len(raw) % 8:
                    raise SchemaError(
                        f"{cls.TYPE}: field '{name}' is {_wire_name(raw)}, expected float64 bytes",
                        "field",
                    )
                arrays.append(raw)
            elif type(raw) in scalar_types:
                if type(raw) is float and not math.isfinite(raw):
                    raise SchemaError(f"{cls.TYPE}: field '{name}' is {raw}", "non_finite")
                values[name] = raw
            else:
                raise SchemaError(
                    f"{cls.TYPE}: field '{name}' is {_wire_name(raw)}, expected "
                    f"{' or '.join(t.__name__ for t in scalar_types)}",
                    "field",
                )
        # One buffer for all arrays: one frombuffer and one finiteness check; each array field
        # is a read-only view of it.
        joined = b"".join(arrays)
        flat = np.frombuffer(joined, dtype=_F64)
        start = 0
        for name, raw in zip(cls.ARRAYS, arrays, strict=True):
            end = start + len(raw) // 8
            values[name] = flat[start:end]
            start = end
        if (
            len(joined[7::8].translate(None, _TOP_BYTES_ALL_SET)) != flat.size
            and np.count_nonzero(np.isfinite(flat)) != flat.size
        ):
            bad = next(n for n in cls.ARRAYS if not np.isfinite(values[n]).all())
            raise SchemaError(f"{cls.TYPE}: field '{bad}' is not finite", "non_finite")
        # Every field is set from the payload: skip the frozen dataclass __init__, one
        # object.__setattr__ per field (~2-5 us; _schema makes sure there is no __post_init__).
        msg = object.__new__(cls)
        msg.__dict__.update(values)
        return msg


@dataclass(frozen=True)
class Sensing(_Message):
    """Server -> agent i: robot i's own sensing at step k (noisy if noise is on)."""

    TYPE: ClassVar[str] = "sensing"
    ARRAYS: ClassVar[tuple[str, ...]] = ("q", "q_dot", "wrench", "held", "silent")
    sender: int
    step: int
    q: np.ndarray  # [m, rad]
    q_dot: np.ndarray  # [m/s, rad/s]
    wrench: np.ndarray  # (6,) tool on object, world frame, about the tool point [N, N m]
    # Lost agents (policy "hold"): the ids of the robots whose torque the server holds at step
    # k (it does not wait for their Command(k)), and of the held ones whose Command(k - 1) did
    # not come: their Estimate(k - 1) is not used.
    held: np.ndarray = field(default_factory=lambda: _NONE)
    silent: np.ndarray = field(default_factory=lambda: _NONE)


@dataclass(frozen=True)
class Estimate(_Message):
    """Agent i -> its neighbours: x_hat^i, zeta_hat_i, zeta_hat_dot_i for step k+1."""

    TYPE: ClassVar[str] = "estimate"
    ARRAYS: ClassVar[tuple[str, ...]] = ("x_hat", "zeta_hat", "zeta_hat_dot")
    sender: int
    step: int
    x_hat: np.ndarray
    zeta_hat: np.ndarray
    zeta_hat_dot: np.ndarray


@dataclass(frozen=True)
class Command(_Message):
    """Agent i -> server: the torque of step k and the agent's telemetry of that step."""

    TYPE: ClassVar[str] = "command"
    ARRAYS: ClassVar[tuple[str, ...]] = (
        "tau",
        "x_hat",
        "zeta_hat",
        "h_int_hat",
        "u_f",
        "estimate_step",
        "estimate_dropped",
    )
    sender: int
    step: int
    tau: np.ndarray  # [N m, N]
    x_hat: np.ndarray
    zeta_hat: np.ndarray
    h_int_hat: np.ndarray
    u_f: np.ndarray
    kappa: float
    pi_error: float
    s_norm: float
    gravity_mismatch: float  # ||Y_g(q) (pi_hat - pi)|| [N m, N]
    pi_error_identifiable: float  # the identifiable part of pi_error [-]
    # Per neighbour (the agent's neighbour order): the sent step of the estimate used at step k
    # (k - 1 without impairments) and how many of its estimates were lost up to k
    # (coop.wire.impairments)
    estimate_step: np.ndarray = field(default_factory=lambda: _NONE)
    estimate_dropped: np.ndarray = field(default_factory=lambda: _NONE)


@dataclass(frozen=True)
class Ready(_Message):
    """Control plane, agent -> server: subscribed, priors exchanged with every neighbour."""

    TYPE: ClassVar[str] = "ready"
    sender: int
    step: int  # always -1


@dataclass(frozen=True)
class Control(_Message):
    """Control plane, server -> agents: 'finish' (send your Final, then exit) or 'abort'."""

    TYPE: ClassVar[str] = "control"
    sender: int
    step: int  # the server's step when it was sent
    command: str
    reason: str = ""


@dataclass(frozen=True)
class Final(_Message):
    """Agent -> server at the end of a run: its state bytes (for the state hash), step times,
    link statistics and drop counts."""

    TYPE: ClassVar[str] = "final"
    ARRAYS: ClassVar[tuple[str, ...]] = ("link_stats", "dropped")
    sender: int
    step: int  # last step completed
    state: bytes
    step_us_median: float
    step_us_p99: float
    # coop.wire.impairments.LinkStats.as_array() of each neighbour's link, in neighbour order
    link_stats: np.ndarray = field(default_factory=lambda: _NONE)
    # The messages the agent dropped, per reason: drop_counts() of its counter
    dropped: np.ndarray = field(default_factory=lambda: np.zeros(len(DROP_REASONS)))


MESSAGE_TYPES: tuple[type[_Message], ...] = (Sensing, Estimate, Command, Ready, Control, Final)


def check_sizes(msg: _Message, sizes: dict[str, int]) -> None:
    """SchemaError ("size") unless each array field named in `sizes` has that many entries."""
    for name, n in sizes.items():
        got = getattr(msg, name).size
        if got != n:
            raise SchemaError(
                f"{msg.TYPE} from {msg.sender}, step {msg.step}: field '{name}' "
                f"has {got} entries, expected {n}",
                "size",
            )


def drop_counts(counter: Counter[str]) -> np.ndarray:
    """A drop counter ({reason: count}) as counts in DROP_REASONS order (the Final's field)."""
    unknown = set(counter) - set(DROP_REASONS)
    if unknown:
        raise SchemaError(
            f"unknown drop reason(s) {sorted(unknown)} (valid: {', '.join(DROP_REASONS)})", "field"
        )
    return np.array([counter[r] for r in DROP_REASONS], dtype=float)


def drop_report(counts: np.ndarray) -> dict[str, int]:
    """Counts in DROP_REASONS order as {reason: count} (every reason, zeros included)."""
    return {r: int(c) for r, c in zip(DROP_REASONS, counts, strict=True)}
