"""Message schemas: the one module that defines what goes on the wire.

Each message is a frozen dataclass with `encode() -> bytes` and `decode(bytes)`, carrying the
sender id and the step k. Arrays travel as raw little-endian float64, so a run is bit-exact
whichever transport carries it. Decoded arrays are read-only views of the payload (a message is
immutable; copying every array would cost ~0.5 us each). The physics server's sender id is 0;
agents use their topology id (>= 1).

Wire format, schema version 7: one msgpack array (a fixarray: at most 15 elements)

    [v, type, <scalar fields>, lengths, arrays]

- `v` (int): SCHEMA_VERSION.
- `type` (str): the message class's TYPE ("sensing", "estimate", ...).
- the scalar fields, every field that is not in the class's ARRAYS, in dataclass field order
  (`sender`, `step`, then the class's own), each as its msgpack type: int for int; float for
  float (an int is accepted too); str for str; bin for bytes.
- `lengths` (bin): one uint32 little-endian per array field, in ARRAYS order (the field order
  of the array fields): the number of float64 entries of that field. 4 * len(ARRAYS) bytes.
- `arrays` (bin): every array field's entries, IEEE 754 float64 little-endian, concatenated in
  ARRAYS order: 8 * sum(lengths) bytes. An array field is sent flattened (C order).

A message type without array fields sends two empty bins. The encoder writes v as a positive
fixint and type as a fixstr, so every payload of one type begins with the same bytes (the
decoder's fast path); any other valid msgpack encoding of the same array is accepted too.
Example: Estimate(sender=2, step=7, x_hat (24 entries), zeta_hat (6), zeta_hat_dot (6)) is
`[7, "estimate", 2, 7, <24, 6, 6 as 12 bytes>, <288 bytes>]`, 318 bytes.

Versions 1-4 sent a msgpack map of field name to value (each array its own bin) with keys `v`
and `type`; a map is rejected as another version. Versions 5 to 7 send no field names and one bin
for all arrays, and each class's encoder and decoder are compiled from its fields (straight-line
code, as dataclasses writes __init__; `_codec_source`): encode + decode of a ring4 Command
costs ~9 us instead of ~23, of an Estimate ~6 instead of ~13 (coop.bench.floor.codec_costs),
with the same bytes in every array.

`decode` accepts a payload only if it is well formed, checked in this order: bytes of at most
MAX_PAYLOAD, msgpack, an array (a map is an older version's) of this schema version, of this
message type and of this type's number of elements; every scalar field of its wire type (a
bool is not an int) and finite; lengths and arrays both bin, the lengths one uint32 per array
field adding up to the arrays' bytes; every float64 finite. Anything else raises SchemaError,
whose `reason` (DROP_REASONS) receivers count by; `size_check` adds the array sizes a receiver
expects. What a receiver can use beyond that (sender, step) it checks itself (agents.node,
physics_server.node).
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import MISSING, Field, dataclass, field, fields
from functools import cache
from typing import Any, ClassVar, NamedTuple, Self

import msgpack
import numpy as np

from coop.core.errors import SchemaError

# 2: Command.estimate_step/_dropped, Final.link_stats (impairments); 3: Final.dropped;
# 4: Command.gravity_mismatch/pi_error_identifiable; 5: an array, all arrays in one bin;
# 6: Command.pi_hat/q_hat for the three parameter errors (the evaluation computes them);
# 7: Command.next_* (the estimate for k + 1: one publication for the server and the neighbours)
SCHEMA_VERSION = 7
SERVER_ID = 0
# Generous: the largest message of a 16-robot team (a Final: state, link stats) is ~5 KB.
MAX_PAYLOAD = 64 * 1024  # [bytes]
# Why a receiver drops a message; the Final carries an agent's counts in this order.
DROP_REASONS = (
    "undecodable",  # not bytes, not msgpack, truncated, or not an array
    "oversized",  # longer than MAX_PAYLOAD
    "version",  # another schema version (a map: versions 1-4)
    "type",  # another message type
    "field",  # a field missing or of the wrong wire type, lengths that do not fit the arrays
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
_HEAD = 2  # v, type
# One Packer for every encode: packb would build one per call (~0.3 us). Safe across threads:
# pack() holds the GIL from start to end.
_PACKER = msgpack.Packer(use_bin_type=True)


class _Layout(NamedTuple):
    """Where each field of a message class goes on the wire (see the module docstring)."""

    scalars: tuple[tuple[str, str], ...]  # (name, annotation) of the scalar fields, in order
    arrays: tuple[str, ...]  # the array fields (ARRAYS)
    size: int  # elements of the wire array
    prefix: bytes  # the canonical first bytes: the array's header, v, type
    lengths: struct.Struct  # the lengths element: one <u4 per array field


@cache
def _layout(cls: type[_Message]) -> _Layout:
    """The wire layout of message class `cls`, checked."""
    if hasattr(cls, "__post_init__"):  # decode does not call __init__
        raise TypeError(f"{cls.__name__}: a message class cannot have __post_init__")
    names = tuple(f.name for f in fields(cls))
    if tuple(n for n in names if n in cls.ARRAYS) != cls.ARRAYS:
        raise TypeError(f"{cls.__name__}: ARRAYS must list its array fields in field order")
    # f.type is the annotation's text under `from __future__ import annotations`, else the type
    scalars = tuple(
        (f.name, f.type if isinstance(f.type, str) else getattr(f.type, "__name__", ""))
        for f in fields(cls)
        if f.name not in cls.ARRAYS
    )
    unknown = [f"{name}: {kind}" for name, kind in scalars if kind not in _SCALAR_TYPES]
    if unknown:
        raise TypeError(f"{cls.__name__}: fields of no wire type: {', '.join(unknown)}")
    size = _HEAD + len(scalars) + 2
    if size > 15:
        raise TypeError(f"{cls.__name__}: more than 11 scalar fields (a msgpack fixarray)")
    return _Layout(
        scalars=scalars,
        arrays=cls.ARRAYS,
        size=size,
        prefix=bytes([0x90 | size]) + _PACKER.pack(SCHEMA_VERSION) + _PACKER.pack(cls.TYPE),
        lengths=struct.Struct(f"<{len(cls.ARRAYS)}I"),
    )


# ---- why a payload is malformed: the slow paths of the compiled decoders -----------------------
def _wire_name(raw: object) -> str:
    return f"a {type(raw).__name__}"


def _not_bytes(payload: object) -> SchemaError:
    return SchemaError(f"payload is a {type(payload).__name__}, not bytes", "undecodable")


def _oversized(payload: bytes | bytearray) -> SchemaError:
    return SchemaError(f"payload of {len(payload)} bytes (at most {MAX_PAYLOAD})", "oversized")


def _undecodable(exc: Exception) -> SchemaError:
    return SchemaError(f"undecodable payload ({type(exc).__name__})", "undecodable")


def _check_head(cls: type[_Message], body: object) -> None:
    """SchemaError unless `body` (the payload, unpacked) is an array of `cls`'s size that
    begins with this schema version and `cls`'s type."""
    if type(body) is not list:
        if type(body) is dict:  # the layout of schema versions 1-4
            raise SchemaError(
                f"a map of schema version {body.get('v')!r} (supported: {SCHEMA_VERSION}, "
                "an array)",
                "version",
            )
        raise SchemaError(f"payload is a {type(body).__name__}, not an array", "undecodable")
    version = body[0] if body else None
    if type(version) is not int or version != SCHEMA_VERSION:
        raise SchemaError(f"schema version {version!r} (supported: {SCHEMA_VERSION})", "version")
    kind = body[1] if len(body) > 1 else None
    if type(kind) is not str or kind != cls.TYPE:
        raise SchemaError(f"message type {kind!r}, expected '{cls.TYPE}'", "type")
    layout = _layout(cls)  # type: ignore[arg-type]  # mypy#11470
    if len(body) != layout.size:
        raise SchemaError(
            f"{cls.TYPE}: {len(body)} elements, expected {layout.size} (v, type, "
            f"{', '.join(name for name, _ in layout.scalars)}, lengths, arrays)",
            "field",
        )


def _check_scalars(cls: type[_Message], body: list[Any]) -> None:
    """SchemaError ("field", "non_finite") naming the first scalar field of `body` that is not
    of its wire type or not finite; nothing if they all are (an int in a float field, a sum
    of finite floats that overflowed)."""
    layout = _layout(cls)  # type: ignore[arg-type]  # mypy#11470
    for (name, kind), raw in zip(layout.scalars, body[_HEAD:-2], strict=True):
        types = _SCALAR_TYPES[kind]
        if type(raw) not in types:
            raise SchemaError(
                f"{cls.TYPE}: field '{name}' is {_wire_name(raw)}, expected "
                f"{' or '.join(t.__name__ for t in types)}",
                "field",
            )
        if type(raw) is float and not math.isfinite(raw):
            raise SchemaError(f"{cls.TYPE}: field '{name}' is {raw}", "non_finite")


def _bad_arrays(cls: type[_Message], lengths: object, blob: object) -> SchemaError:
    if type(lengths) is not bytes or type(blob) is not bytes:
        return SchemaError(
            f"{cls.TYPE}: lengths and arrays are {_wire_name(lengths)} and {_wire_name(blob)}, "
            "expected bytes",
            "field",
        )
    return SchemaError(
        f"{cls.TYPE}: {len(lengths)} bytes of lengths that do not give the {len(blob)} bytes "
        f"of arrays ({', '.join(cls.ARRAYS) or 'none'})",
        "field",
    )


def _non_finite_array(
    cls: type[_Message], flat: np.ndarray, counts: tuple[int, ...]
) -> SchemaError:
    ends = np.cumsum(counts)
    bad = next(
        name
        for name, start, end in zip(cls.ARRAYS, ends - counts, ends, strict=True)
        if not np.isfinite(flat[start:end]).all()
    )
    return SchemaError(f"{cls.TYPE}: field '{bad}' is not finite", "non_finite")


def _f64_bytes(a: object) -> bytes:
    return np.ascontiguousarray(a, dtype=_F64).tobytes()


# ---- the compiled codec ------------------------------------------------------------------------
# Each message class gets an encoder and a decoder written out for its fields (as dataclasses
# writes __init__): straight-line code with the field names and counts as constants runs in
# half the time of a loop over the fields (coop.bench.floor.codec_costs). `_codec_source(cls)`
# is the text; the checks and their order are the module docstring's, the errors come from the
# functions above.
_EXACT = {"int": "int", "float": "float", "str": "str", "bytes": "bytes"}  # the first wire type


def _tuple(names: list[str]) -> str:
    return f"({names[0]},)" if len(names) == 1 else f"({', '.join(names)})"


def _encoder_body(layout: _Layout, value: Callable[[str], str]) -> list[str]:
    """The lines of an encoder's body, `value(name)` the expression of field `name`."""
    n = len(layout.arrays)
    c = [f"c{i}" for i in range(n)]  # each array's bytes
    lines = []
    for chunk, name in zip(c, layout.arrays, strict=True):
        lines += [
            f"    a = {value(name)}",
            f"    {chunk} = a.tobytes() if type(a) is ndarray and a.dtype == F64 else f64_bytes(a)",
        ]
    blob = {0: 'b""', 1: "c0"}.get(n, f"b''.join({_tuple(c)})")
    return lines + [
        "    return pack((",
        "        VERSION, TYPE,",
        *[f"        {value(name)}," for name, _ in layout.scalars],
        f"        LENGTHS.pack({', '.join(f'len({x}) >> 3' for x in c)}),",
        f"        {blob},",
        "    ))",
        "",
    ]


def _codec_source(cls: type[_Message]) -> str:
    """The Python source of `cls`'s `encode(self)`, `encode_fields(cls, **fields)` and
    `decode(cls, payload)`."""
    layout = _layout(cls)  # type: ignore[arg-type]  # mypy#11470
    s = [f"s{i}" for i in range(len(layout.scalars))]  # the scalars, as locals
    n = len(layout.arrays)
    e = [f"e{i}" for i in range(n + 1)]  # the arrays' ends
    counts = [f"n{i}" for i in range(n)]
    floats = [v for v, (_, kind) in zip(s, layout.scalars, strict=True) if kind == "float"]
    exact = " or ".join(
        f"type({v}) is not {_EXACT[kind]}" for v, (_, kind) in zip(s, layout.scalars, strict=True)
    )
    # encode reads the fields from the message, encode_fields takes them as arguments: one body
    defaults = _defaults(cls)
    params = [
        f.name if f.name not in defaults else f"{f.name}=DEFAULT_{f.name}" for f in fields(cls)
    ]
    lines = [
        "def encode(self):",
        "    d = self.__dict__",
        *_encoder_body(layout, lambda name: f"d[{name!r}]"),
        f"def encode_fields(cls, *, {', '.join(params)}):",
        *_encoder_body(layout, lambda name: name),
        "def decode(cls, payload):",
        "    if type(payload) is not bytes and type(payload) is not bytearray:",
        "        raise not_bytes(payload)",
        "    if len(payload) > MAX_PAYLOAD:",
        "        raise oversized(payload)",
        "    try:",
        "        body = unpackb(payload)",
        "    except Exception as exc:  # msgpack raises several unrelated types",
        "        raise undecodable(exc) from None",
        "    if not payload.startswith(PREFIX):  # not the encoder's header: check each part",
        "        check_head(cls, body)",
        f"    _, _, {''.join(f'{v}, ' for v in s)}lengths, blob = body",
        f"    if {exact}:",
        "        check_scalars(cls, body)",
    ]
    if floats:  # a sum of finite numbers is finite unless it overflows: then the loop decides
        lines += [f"    if not isfinite({' + '.join(floats)}):", "        check_scalars(cls, body)"]
    lines += [
        "    if type(lengths) is not bytes or type(blob) is not bytes:",
        "        raise bad_arrays(cls, lengths, blob)",
        "    try:",
        f"        {_tuple(counts)} = LENGTHS.unpack(lengths)",
        "    except struct_error:",
        "        raise bad_arrays(cls, lengths, blob) from None",
        "    e0 = 0",
        *[f"    {e[i + 1]} = {e[i]} + {counts[i]}" for i in range(n)],
        f"    if 8 * {e[n]} != len(blob):",
        "        raise bad_arrays(cls, lengths, blob)",
    ]
    if n:  # one buffer for all arrays, one finiteness scan; each field a read-only view
        lines += [
            "    flat = frombuffer(blob, F64)",
            f"    if (len(blob[7::8].translate(None, TOP_BYTES)) != {e[n]}",
            f"            and count_nonzero(isfinite_array(flat)) != {e[n]}):",
            f"        raise non_finite_array(cls, flat, {_tuple(counts)})",
        ]
    lines += [
        "    msg = new(cls)",
        "    d = msg.__dict__",
        *[f"    d[{name!r}] = {v}" for v, (name, _) in zip(s, layout.scalars, strict=True)],
        *[f"    d[{name!r}] = flat[{e[i]}:{e[i + 1]}]" for i, name in enumerate(layout.arrays)],
        "    return msg",
    ]
    return "\n".join(lines) + "\n"


def _defaults(cls: type[_Message]) -> dict[str, Any]:
    """The default of each field of `cls` that has one (a factory's value, made once: the
    codec only reads it)."""
    out: dict[str, Any] = {}
    for f in fields(cls):
        if f.default is not MISSING:
            out[f.name] = f.default
        elif f.default_factory is not MISSING:
            out[f.name] = f.default_factory()
    return out


def _install_codec(cls: type[_Message]) -> type[_Message]:
    """Compile `cls`'s codec (_codec_source) and set it as its encode and decode."""
    layout = _layout(cls)  # type: ignore[arg-type]  # mypy#11470
    namespace: dict[str, Any] = {
        "VERSION": SCHEMA_VERSION,
        "TYPE": cls.TYPE,
        "PREFIX": layout.prefix,
        "LENGTHS": layout.lengths,
        "MAX_PAYLOAD": MAX_PAYLOAD,
        "F64": _F64,
        "TOP_BYTES": _TOP_BYTES_ALL_SET,
        "pack": _PACKER.pack,
        "unpackb": msgpack.unpackb,
        "frombuffer": np.frombuffer,
        "count_nonzero": np.count_nonzero,
        "isfinite_array": np.isfinite,
        "isfinite": math.isfinite,
        "ndarray": np.ndarray,
        "new": object.__new__,
        "struct_error": struct.error,
        "f64_bytes": _f64_bytes,
        "not_bytes": _not_bytes,
        "oversized": _oversized,
        "undecodable": _undecodable,
        "check_head": _check_head,
        "check_scalars": _check_scalars,
        "bad_arrays": _bad_arrays,
        "non_finite_array": _non_finite_array,
        **{f"DEFAULT_{name}": value for name, value in _defaults(cls).items()},
    }
    exec(compile(_codec_source(cls), f"<codec of {cls.__name__}>", "exec"), namespace)
    encode, decode = namespace["encode"], namespace["decode"]
    encode_fields = namespace["encode_fields"]
    encode.__qualname__, decode.__qualname__ = f"{cls.__name__}.encode", f"{cls.__name__}.decode"
    encode_fields.__qualname__ = f"{cls.__name__}.encode_fields"
    encode.__doc__, decode.__doc__ = _Message.encode.__doc__, _Message.decode.__doc__
    encode_fields.__doc__ = _Message.encode_fields.__doc__
    cls.encode = encode  # type: ignore[method-assign]
    cls.decode = classmethod(decode)  # type: ignore[method-assign, assignment]
    cls.encode_fields = classmethod(encode_fields)  # type: ignore[method-assign, assignment]
    return cls


class _Message:
    """Base of the message classes, each a frozen dataclass with at least these fields."""

    TYPE: ClassVar[str]
    ARRAYS: ClassVar[tuple[str, ...]] = ()
    # Declarations for the type checker only (no class attributes): the fields every message
    # has, and what @dataclass sets on each subclass (dataclasses.fields takes a dataclass).
    __dataclass_fields__: ClassVar[dict[str, Field[Any]]]
    sender: int
    step: int

    # Each message class gets its compiled codec at import (MESSAGE_TYPES) or at its first use
    def encode(self) -> bytes:
        """The payload of this message (the module docstring's wire format)."""
        return _install_codec(type(self)).encode(self)

    @classmethod
    def encode_fields(cls, **values: Any) -> bytes:
        """The payload of the message with these fields (keyword arguments, the optional ones
        may be left out), as `cls(**values).encode()` gives it, without building the message
        (a frozen dataclass's __init__ costs ~0.2 us a field): for a sender's hot path."""
        return _install_codec(cls).encode_fields(**values)

    @classmethod
    def decode(cls, payload: object) -> Self:
        """The message in `payload`; SchemaError (with its `reason`) if it is malformed."""
        return _install_codec(cls).decode(payload)  # type: ignore[return-value]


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
    """Agent i -> its neighbours, before step 0: its priors x_hat^i, zeta_hat_i, zeta_hat_dot_i
    for step 0 (step -1). From step 0 on, its estimate for step k + 1 travels in Command(k)."""

    TYPE: ClassVar[str] = "estimate"
    ARRAYS: ClassVar[tuple[str, ...]] = ("x_hat", "zeta_hat", "zeta_hat_dot")
    sender: int
    step: int
    x_hat: np.ndarray
    zeta_hat: np.ndarray
    zeta_hat_dot: np.ndarray


@dataclass(frozen=True)
class Command(_Message):
    """Agent i -> the server and its neighbours, one publication: the torque of step k and the
    agent's telemetry of that step (the server's), its estimate for step k + 1 (the
    neighbours': Estimate's fields, `next_*`)."""

    TYPE: ClassVar[str] = "command"
    ARRAYS: ClassVar[tuple[str, ...]] = (
        "tau",
        "x_hat",
        "zeta_hat",
        "h_int_hat",
        "u_f",
        "pi_hat",
        "q_hat",
        "next_x_hat",
        "next_zeta_hat",
        "next_zeta_hat_dot",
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
    pi_hat: np.ndarray  # the parameter estimate used at step k
    q_hat: np.ndarray  # the joint positions the step used (its joint-state estimate) [m, rad]
    # The estimate for step k + 1 (x_hat^i, zeta_hat_i, zeta_hat_dot_i), which the neighbours
    # use at step k + 1; x_hat and zeta_hat above are the ones step k used
    next_x_hat: np.ndarray
    next_zeta_hat: np.ndarray
    next_zeta_hat_dot: np.ndarray
    kappa: float
    s_norm: float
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
for _cls in MESSAGE_TYPES:
    _install_codec(_cls)


def canonical_prefix(cls: type[_Message]) -> bytes:
    """The first bytes of every payload `cls`'s encoder writes (its array header, version and
    type): a receiver of two message types on one key tells them apart by it (a payload
    encoded otherwise is decoded as the type it expects, and dropped if it is not)."""
    return _layout(cls).prefix  # type: ignore[arg-type]  # mypy#11470


def _size_error(msg: _Message, sizes: dict[str, int]) -> SchemaError:
    name, n = next((f, n) for f, n in sizes.items() if getattr(msg, f).size != n)
    return SchemaError(
        f"{msg.TYPE} from {msg.sender}, step {msg.step}: field '{name}' "
        f"has {getattr(msg, name).size} entries, expected {n}",
        "size",
    )


def size_check(cls: type[_Message], sizes: dict[str, int]) -> Callable[[_Message], None]:
    """A check of `cls` messages: SchemaError ("size") unless each array field named in `sizes`
    has that many entries. Compiled once per receiver (straight-line code: one comparison per
    field, ~0.1 us each, instead of a loop over the dictionary)."""
    unknown = sorted(set(sizes) - set(cls.ARRAYS))
    if unknown:
        raise TypeError(f"{cls.__name__}: no array field {', '.join(unknown)}")
    wrong = " or ".join(f"d[{name!r}].size != {int(n)}" for name, n in sizes.items()) or "False"
    source = (
        "def check(msg):\n"
        "    d = msg.__dict__\n"
        f"    if {wrong}:\n"
        "        raise size_error(msg, SIZES)\n"
    )
    namespace: dict[str, Any] = {"size_error": _size_error, "SIZES": dict(sizes)}
    exec(compile(source, f"<size check of {cls.__name__}>", "exec"), namespace)
    check: Callable[[_Message], None] = namespace["check"]
    return check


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
