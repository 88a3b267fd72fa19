"""The per-step record of a run: a crash-safe, append-only file, its writer and its reader.

File format (`record.bin`, version 1):

    magic  b"COOPREC1"
    frame* <u4 length> <u4 crc32 of payload> <payload: one msgpack map>

The first frame is the header: {"format": "coop-record", "version": 1, scenario, control,
dt [s], ids, robots, nv, links [[j, i], ...] (agent i uses agent j's estimate), h_int_d
(N x 6 float64 bytes) [N, N m], impairments (None: lockstep, no delays or losses), fields
[[name, dtype, shape], ...]}. Every later frame is a chunk: {"k0": first step, "n": steps,
name: raw little-endian bytes of that field for those n steps, ...}. Chunks are appended and
flushed to the OS every `block_steps` steps or `flush_interval` seconds of wall time, whichever
comes first, and fsynced every `fsync_interval`: a killed process leaves every chunk flushed
before the kill; a torn last frame (short, or failing its CRC) is where the reader stops.

Fields per step (N agents in topology order, n_i joints of robot i):

- k, t [s]; q/<id>, q_dot/<id> (true, noise-free) [m, rad], [m/s, rad/s] and tau/<id>
  (commanded) [N, N m] per robot;
- per agent (N, ...): x_hat (N p), zeta_hat (m), pi_error (||pi_hat - pi|| / ||pi||),
  h_int_hat (6) [N, N m], u_f (6), kappa, s_norm, gravity_mismatch (||Y_g(q)(pi_hat - pi)||
  [N m, N]), pi_error_identifiable; h_int_true (N, 6) [N, N m] the true internal wrenches
  (eq. 34);
- the paper's error norms as physics_server.metrics computes them: observer_error, task_error,
  task_rate_error, reference_error;
- box_pos (3) [m], box_quat (4) wxyz of the box COM;
- message delivery per link l = (j -> i) of `links`: link_sent (the sent step of j's estimate
  that i used at step k), link_used (the step at which i used it: k) and link_dropped (how many
  of j's estimates were lost on the link during step k). Agents that report them in their
  Command (estimate_step: the sent step per neighbour; estimate_dropped: the lost count so
  far) are recorded as reported; otherwise the lockstep protocol fixes them: i uses
  Estimate(k-1) at step k and nothing is lost.

Arrays are stored exactly (float64 bit for bit), so a record can be compared across runs.
"""

from __future__ import annotations

import os
import struct
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import msgpack
import numpy as np

from coop.core.errors import RecordError

if TYPE_CHECKING:  # annotations only (the server loads this module to record)
    from coop.scenario.scenarios import Scenario
    from coop.wire.messages import Command
    from physics_server.core import PhysicsCore
    from physics_server.metrics import MetricsRecorder

MAGIC = b"COOPREC1"
FORMAT = "coop-record"
VERSION = 1
RECORD_FILE = "record.bin"
_FRAME = struct.Struct("<II")  # payload length, crc32
BLOCK_STEPS = 100  # steps per chunk at most
FLUSH_INTERVAL = 0.1  # [s] wall time between chunk writes at most
FSYNC_INTERVAL = 1.0  # [s] wall time between fsyncs at most (a flush alone survives SIGKILL)

# Team-shaped fields taken from each agent's Command of the step: (name, Command attribute).
_AGENT_VECTORS = ("x_hat", "zeta_hat", "h_int_hat", "u_f")
_AGENT_SCALARS = (
    "pi_error",
    "kappa",
    "s_norm",
    "gravity_mismatch",
    "pi_error_identifiable",
)
_ERRORS = ("observer_error", "task_error", "task_rate_error", "reference_error")
PER_ROBOT = ("q", "q_dot", "tau")
_LINKS = ("link_sent", "link_used", "link_dropped")


def field_axis(name: str) -> str:
    """What the first per-step axis of field `name` runs over: 'agent' (topology order),
    'link' (the header's links) or 'component'."""
    if name in _AGENT_VECTORS or name in _AGENT_SCALARS or name == "h_int_true":
        return "agent"
    if name in _LINKS:
        return "link"
    return "component"


@dataclass(frozen=True)
class FieldSpec:
    """One recorded quantity: its name, numpy dtype string and per-step shape."""

    name: str
    dtype: str
    shape: tuple[int, ...]

    @property
    def row_bytes(self) -> int:
        return int(np.dtype(self.dtype).itemsize * np.prod(self.shape, dtype=np.int64))


@dataclass(frozen=True)
class RecordHeader:
    """What a record is about, and how its chunks are laid out."""

    scenario: str
    control: str
    dt: float  # [s]
    ids: tuple[int, ...]
    robots: tuple[str, ...]
    nv: tuple[int, ...]
    links: tuple[tuple[int, int], ...]  # (j, i): i uses j's estimate
    h_int_d: np.ndarray  # (N, 6) [N, N m]
    impairments: dict[str, Any] | None
    fields: tuple[FieldSpec, ...]

    def to_msg(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "scenario": self.scenario,
            "control": self.control,
            "dt": self.dt,
            "ids": list(self.ids),
            "robots": list(self.robots),
            "nv": list(self.nv),
            "links": [list(link) for link in self.links],
            "h_int_d": np.ascontiguousarray(self.h_int_d, "<f8").tobytes(),
            "impairments": self.impairments,
            "fields": [[f.name, f.dtype, list(f.shape)] for f in self.fields],
        }

    @classmethod
    def from_msg(cls, msg: object, where: str) -> RecordHeader:
        if not isinstance(msg, dict) or msg.get("format") != FORMAT:
            raise RecordError(f"{where}: not a coop record (no '{FORMAT}' header)")
        if msg.get("version") != VERSION:
            raise RecordError(
                f"{where}: record version {msg.get('version')!r} (supported: {VERSION})"
            )
        try:
            n = len(msg["ids"])
            return cls(
                scenario=msg["scenario"],
                control=msg["control"],
                dt=float(msg["dt"]),
                ids=tuple(msg["ids"]),
                robots=tuple(msg["robots"]),
                nv=tuple(msg["nv"]),
                links=tuple(tuple(link) for link in msg["links"]),
                h_int_d=np.frombuffer(msg["h_int_d"], "<f8").reshape(n, 6),
                impairments=msg["impairments"],
                fields=tuple(
                    FieldSpec(name, dtype, tuple(shape)) for name, dtype, shape in msg["fields"]
                ),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordError(f"{where}: malformed record header ({exc})") from None


def directed_links(scenario: Scenario) -> tuple[tuple[int, int], ...]:
    """Every (j, i) such that agent i uses agent j's estimate, i in topology order, j in i's
    neighbour order."""
    topo = scenario.topology
    return tuple((j, i) for i in topo.ids for j in topo.neighbours(i))


def header_for(scenario: Scenario, commands: Sequence[Command]) -> RecordHeader:
    """The header of a record of `scenario`, the team-field sizes taken from step 0's
    Commands (topology order). The field order is the writer's row layout: the vectors of
    one step first, then its scalars, then its integers."""
    opts = scenario.options
    ids = tuple(scenario.topology.ids)
    robots = tuple(r.robot for r in scenario.layout.robots)
    nv = tuple(int(c.tau.size) for c in commands)
    n = len(ids)
    links = directed_links(scenario)
    fields = []
    for i, nvi in zip(ids, nv, strict=True):
        fields += [FieldSpec(f"{name}/{i}", "<f8", (nvi,)) for name in PER_ROBOT]
    fields += [
        FieldSpec(name, "<f8", (n, int(getattr(commands[0], name).size))) for name in _AGENT_VECTORS
    ]
    fields += [
        FieldSpec("h_int_true", "<f8", (n, 6)),
        FieldSpec("box_pos", "<f8", (3,)),
        FieldSpec("box_quat", "<f8", (4,)),
    ]
    fields += [FieldSpec("t", "<f8", ())]
    fields += [FieldSpec(name, "<f8", (n,)) for name in _AGENT_SCALARS]
    fields += [FieldSpec(name, "<f8", ()) for name in _ERRORS]
    fields += [FieldSpec("k", "<i8", ())]
    fields += [FieldSpec(name, "<i8", (len(links),)) for name in _LINKS]
    return RecordHeader(
        scenario=opts.scenario,
        control=opts.control_mode,
        dt=opts.dt,
        ids=ids,
        robots=robots,
        nv=nv,
        links=links,
        h_int_d=np.asarray(scenario.h_int_d, float),
        impairments=scenario.impairments.model_dump(mode="json"),
        fields=tuple(fields),
    )


def _frame(payload: bytes) -> bytes:
    return _FRAME.pack(len(payload), zlib.crc32(payload)) + payload


class StepRecorder:
    """Appends a run's steps to `path` in chunks (module docstring). The server node calls
    `record` once per step; the header is written at the first step, from that step's data.
    Use as a context manager, or call `close`, so that the last partial chunk is written.

    A step costs one concatenation and three row writes: the float fields of a step are
    columns of one (block_steps, F) buffer, the integer fields of another, in header order."""

    def __init__(
        self,
        path: str | Path,
        block_steps: int = BLOCK_STEPS,
        flush_interval: float = FLUSH_INTERVAL,
        fsync_interval: float = FSYNC_INTERVAL,
    ):
        self.path = Path(path)
        self.block_steps = block_steps
        self.flush_interval = flush_interval
        self.fsync_interval = fsync_interval
        self.header: RecordHeader | None = None
        self.steps = 0  # steps written to the file
        self._file: BinaryIO | None = None
        self._rows = 0
        self._k0 = 0
        self._t_flush = 0.0
        self._t_fsync = 0.0

    # -- writing ------------------------------------------------------------------------------
    def _start(self, scenario: Scenario, commands: Sequence[Command]) -> None:
        self.header = header_for(scenario, commands)
        try:
            self._file = open(self.path, "xb")  # noqa: SIM115 (kept open for the whole run)
        except FileExistsError:
            raise RecordError(f"{self.path} exists: a record is never overwritten") from None
        except OSError as exc:
            raise RecordError(f"cannot create {self.path}: {exc.strerror}") from None
        self._file.write(MAGIC + _frame(msgpack.packb(self.header.to_msg(), use_bin_type=True)))
        layout: list[tuple[str, str, slice]] = []  # field, dtype kind, its columns
        widths = {"f": 0, "i": 0}
        for f in self.header.fields:
            kind = np.dtype(f.dtype).kind
            width = int(np.prod(f.shape, dtype=np.int64))
            layout.append((f.name, kind, slice(widths[kind], widths[kind] + width)))
            widths[kind] += width
        self._f = np.empty((self.block_steps, widths["f"]), "<f8")
        self._i = np.empty((self.block_steps, widths["i"]), "<i8")
        self._columns: list[tuple[str, np.ndarray, slice]] = [  # field, buffer, its columns
            (name, self._f if kind == "f" else self._i, cols) for name, kind, cols in layout
        ]
        first_scalar = next(cols.start for name, _, cols in self._columns if name == "t")
        self._vec_cols = slice(0, first_scalar)
        self._scalar_cols = slice(first_scalar, widths["f"])
        self._n_links = len(self.header.links)
        # Whether the agents report the estimates they used (one entry per neighbour, in the
        # neighbour order of `links`); the lost counts they report are cumulative.
        degrees = [sum(1 for _, i in self.header.links if i == a) for a in self.header.ids]
        self._reported = all(
            np.size(getattr(c, "estimate_step", ())) == d
            and np.size(getattr(c, "estimate_dropped", ())) == d
            for c, d in zip(commands, degrees, strict=True)
        )
        self._lost_before = np.zeros(self._n_links, np.int64)
        self._sync(force=True)

    def record(
        self,
        k: int,
        commands: Sequence[Command],
        qs: Sequence[np.ndarray],
        qds: Sequence[np.ndarray],
        metrics: MetricsRecorder,
        core: PhysicsCore,
    ) -> None:
        """Step k: the Commands of step k and the true q, q_dot (topology order), the metrics
        recorder (the error norms and true internal wrenches of step k), the physics core (the
        box pose). Called before the physics steps."""
        if self._file is None:
            if self.header is not None:
                raise RecordError(f"{self.path}: record() after close()")
            self._start(core.scenario, commands)
            self._k0 = k
        r = self._rows
        vectors: list[np.ndarray] = []
        for c, q, qd in zip(commands, qs, qds, strict=True):
            vectors += (q, qd, c.tau)
        vectors += [c.x_hat for c in commands]
        vectors += [c.zeta_hat for c in commands]
        vectors += [c.h_int_hat for c in commands]
        vectors += [c.u_f for c in commands]
        vectors += (metrics.h_int_true[k].ravel(), core.cell.box_pose())
        row = self._f[r]
        row[self._vec_cols] = np.concatenate(vectors)
        row[self._scalar_cols] = [
            metrics.t[k],
            *[c.pi_error for c in commands],
            *[c.kappa for c in commands],
            *[c.s_norm for c in commands],
            *[c.gravity_mismatch for c in commands],
            *[c.pi_error_identifiable for c in commands],
            metrics.observer_error[k],
            metrics.task_error[k],
            metrics.task_rate_error[k],
            metrics.reference_error[k],
        ]
        ints = self._i[r]
        nl = self._n_links
        ints[0] = k
        ints[1 + nl : 1 + 2 * nl] = k
        if self._reported:
            ints[1 : 1 + nl] = np.concatenate([c.estimate_step for c in commands])
            lost = np.concatenate([c.estimate_dropped for c in commands]).astype(np.int64)
            ints[1 + 2 * nl :] = lost - self._lost_before
            self._lost_before = lost
        else:  # lockstep: agent i used Estimate(k-1) of every neighbour at step k, none lost
            ints[1 : 1 + nl] = k - 1
            ints[1 + 2 * nl :] = 0
        self._rows = r + 1
        if (
            self._rows == self.block_steps
            or time.monotonic() - self._t_flush >= self.flush_interval
        ):
            self.flush()

    def flush(self) -> None:
        """Write the buffered steps as one chunk and hand it to the OS."""
        if self._file is None or self._rows == 0:
            return
        n = self._rows
        chunk: dict[str, int | bytes] = {"k0": self._k0 + self.steps, "n": n}
        for name, buf, cols in self._columns:
            chunk[name] = buf[:n, cols].tobytes()
        self._file.write(_frame(msgpack.packb(chunk, use_bin_type=True)))
        self.steps += n
        self._rows = 0
        self._sync()

    def _sync(self, force: bool = False) -> None:
        if self._file is None:  # closed (or never opened): nothing to hand to the OS
            return
        self._file.flush()
        now = time.monotonic()
        self._t_flush = now
        if force or now - self._t_fsync >= self.fsync_interval:
            os.fsync(self._file.fileno())
            self._t_fsync = now

    def close(self) -> None:
        if self._file is None:
            return
        self.flush()
        self._sync(force=True)
        self._file.close()
        self._file = None

    def __enter__(self) -> StepRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- reading -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Record:
    """A record as read: its header, every complete step as named arrays (first axis = step),
    and whether bytes after the last complete chunk were ignored (a torn tail)."""

    header: RecordHeader
    arrays: dict[str, np.ndarray]
    torn_tail: bool

    @property
    def n(self) -> int:
        return int(self.arrays["k"].shape[0])


def read_record(path: str | Path) -> Record:
    """Read a record file up to its first incomplete or corrupt frame."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RecordError(f"no record at {path}") from None
    except OSError as exc:
        raise RecordError(f"cannot read {path}: {exc.strerror}") from None
    if not data.startswith(MAGIC):
        raise RecordError(f"{path}: not a coop record (bad magic)")
    frames, end = _frames(data, len(MAGIC))
    if not frames:
        raise RecordError(f"{path}: the record has no complete header")
    header = RecordHeader.from_msg(_unpack(frames[0], path), str(path))
    parts: dict[str, list[np.ndarray]] = {f.name: [] for f in header.fields}
    steps = 0
    torn = end != len(data)
    for payload in frames[1:]:
        chunk = _unpack(payload, path)
        try:
            n, k0 = int(chunk["n"]), int(chunk["k0"])
            arrays = {
                f.name: np.frombuffer(chunk[f.name], f.dtype).reshape(n, *f.shape)
                for f in header.fields
            }
        except (KeyError, TypeError, ValueError):
            torn = True  # a chunk that does not match its header: stop before it
            break
        if steps and k0 != int(parts["k"][-1][-1]) + 1:
            torn = True
            break
        for name, a in arrays.items():
            parts[name].append(a)
        steps += n
    arrays = {}
    for f in header.fields:
        arrays[f.name] = (
            np.concatenate(parts[f.name]) if parts[f.name] else np.empty((0, *f.shape), f.dtype)
        )
    return Record(header=header, arrays=arrays, torn_tail=torn)


def _frames(data: bytes, offset: int) -> tuple[list[bytes], int]:
    """The complete, CRC-valid frames from `offset` on, and where they end."""
    frames = []
    size = len(data)
    while offset + _FRAME.size <= size:
        length, crc = _FRAME.unpack_from(data, offset)
        start = offset + _FRAME.size
        if start + length > size:
            break
        payload = data[start : start + length]
        if zlib.crc32(payload) != crc:
            break
        frames.append(payload)
        offset = start + length
    return frames, offset


def _unpack(payload: bytes, path: Path) -> dict[str, Any]:
    try:
        msg = msgpack.unpackb(payload, raw=False)
    except Exception as exc:  # msgpack raises several unrelated types
        raise RecordError(f"{path}: undecodable frame ({type(exc).__name__})") from None
    if not isinstance(msg, dict):
        raise RecordError(f"{path}: a frame is not a map")
    return msg
