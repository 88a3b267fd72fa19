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
- the paper's error norms as coop.evaluation.metrics computes them: observer_error, task_error,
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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import msgpack
import numpy as np

from coop.core.errors import RecordError, RecordWriteError
from coop.evaluation.block import BLOCK_STEPS as BLOCK_STEPS  # steps per chunk at most
from coop.scenario.sizes import command_sizes

if TYPE_CHECKING:  # annotations only (the server loads this module to record)
    from coop.evaluation.block import StepBlock
    from coop.scenario.scenarios import Scenario

MAGIC = b"COOPREC1"
FORMAT = "coop-record"
VERSION = 1
RECORD_FILE = "record.bin"
_FRAME = struct.Struct("<II")  # payload length, crc32
FLUSH_INTERVAL = 0.1  # [s] wall time between chunk writes at most
FSYNC_INTERVAL = 1.0  # [s] wall time between fsyncs at most (a flush alone survives SIGKILL)

# Team-shaped fields taken from each agent's Command of the step (the Command attributes); the
# scalars in the order of coop.evaluation.block.TELEMETRY_SCALARS (the rows of its telemetry).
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


def header_for(scenario: Scenario) -> RecordHeader:
    """The header of a record of `scenario`, the team-field sizes those of its Commands
    (coop.scenario.sizes.command_sizes; topology order). The field order is the writer's
    row layout: the vectors of one step first, then its scalars, then its integers."""
    opts = scenario.options
    ids = tuple(scenario.topology.ids)
    robots = tuple(r.robot for r in scenario.layout.robots)
    sizes = command_sizes(scenario)
    nv = tuple(sizes[i]["tau"] for i in ids)
    n = len(ids)
    links = directed_links(scenario)
    fields = []
    for i, nvi in zip(ids, nv, strict=True):
        fields += [FieldSpec(f"{name}/{i}", "<f8", (nvi,)) for name in PER_ROBOT]
    fields += [FieldSpec(name, "<f8", (n, sizes[ids[0]][name])) for name in _AGENT_VECTORS]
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
    """Appends a run's steps to `path` in chunks (module docstring), from the server's blocks
    of steps (coop.evaluation.block.StepBlock: the server stacks and computes a block's
    errors at once). The server node calls `begin` at its first step (the header: an
    existing record is refused then), asks `due` after every step whether
    its pending steps should be written (every `block_steps` steps or `flush_interval`
    seconds of wall time), and `write`s them as one chunk. Use as a context manager, or call
    `close`. The recorder keeps nothing but its file: the record is on disk.

    A write that fails (a full disk, ENOSPC; EACCES, EROFS, EIO) raises RecordWriteError
    naming the file, the reason and the step, once: the file is cut back to its last complete
    frame (which frees what the torn one took, for the summary), every step before is in it,
    and the recorder is `failure` from then on (later writes and close do nothing)."""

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
        self.failure: RecordWriteError | None = None  # the write that failed, if one did
        self._file: BinaryIO | None = None
        self._end = 0  # [bytes] where the last complete frame ends
        self._t_flush = 0.0
        self._t_fsync = 0.0

    # -- writing ------------------------------------------------------------------------------
    def begin(self, scenario: Scenario) -> None:
        """Create the file and write the header of a record of `scenario`."""
        if self.header is not None:
            raise RecordError(f"{self.path}: begin() twice")
        self.header = header_for(scenario)
        try:
            # unbuffered: each frame is one write, so a failed one is known at once and
            # nothing is left in a buffer to fail again at close
            self._file = open(self.path, "xb", buffering=0)  # noqa: SIM115 (open for the run)
        except FileExistsError:
            raise RecordError(f"{self.path} exists: a record is never overwritten") from None
        except OSError as exc:
            raise self._failed(exc, 0) from None
        self._append(MAGIC + _frame(msgpack.packb(self.header.to_msg(), use_bin_type=True)), 0)
        self._fields = BlockFields(self.header)
        self._sync(0, force=True)

    def due(self, pending: int) -> bool:
        """Whether `pending` steps not yet written should be written now."""
        return pending >= self.block_steps or (
            pending > 0 and time.monotonic() - self._t_flush >= self.flush_interval
        )

    def write(self, block: StepBlock) -> None:
        """Append the steps of `block` as one chunk and hand it to the OS."""
        if self.failure is not None:  # the run is ending on it: nothing more is written
            return
        if self._file is None:
            raise RecordError(
                f"{self.path}: write() " + ("after close()" if self.header else "before begin()")
            )
        if block.n == 0:
            return
        fields = self._fields(block)
        k0 = int(block.k[0])
        chunk: dict[str, int | bytes] = {"k0": k0, "n": block.n}
        for f in self._fields.header.fields:
            chunk[f.name] = np.ascontiguousarray(fields[f.name], f.dtype).tobytes()
        self._append(_frame(msgpack.packb(chunk, use_bin_type=True)), k0)
        self.steps += block.n
        self._sync(k0)

    def _append(self, data: bytes, step: int) -> None:
        """Write `data` (whole frames) at the end; a short write goes on where it stopped."""
        assert self._file is not None
        view = memoryview(data)
        try:
            while view:
                written = self._file.write(view)
                if not written:  # a raw write of 0 bytes: nothing more fits
                    raise OSError(28, os.strerror(28))  # ENOSPC
                view = view[written:]
        except OSError as exc:
            raise self._failed(exc, step) from None
        self._end += len(data)

    def _sync(self, step: int, force: bool = False) -> None:
        if self._file is None:  # closed (or never opened): nothing to hand to the OS
            return
        now = time.monotonic()
        self._t_flush = now
        if force or now - self._t_fsync >= self.fsync_interval:
            try:
                os.fsync(self._file.fileno())
            except OSError as exc:
                raise self._failed(exc, step) from None
            self._t_fsync = now

    def _failed(self, exc: OSError, step: int) -> RecordWriteError:
        """Stop recording at `step` (its chunk could not be written): cut the file back to its
        last complete frame, close it, and the error to raise (kept as `failure`)."""
        if self._file is not None:
            try:
                self._file.truncate(self._end)
            except OSError:
                pass  # the reader stops at the torn frame anyway
            try:
                self._file.close()
            except OSError:
                pass
            self._file = None
        held = f"the record holds steps 0-{self.steps - 1}" if self.steps else "no step recorded"
        self.failure = RecordWriteError(
            f"cannot write {self.path}: {exc.strerror or exc} at step {step}; {held}"
        )
        return self.failure

    def close(self) -> None:
        if self._file is None:
            return
        self._sync(self.steps, force=True)
        assert self._file is not None  # _sync raises after closing it
        try:
            self._file.close()
        except OSError as exc:
            raise self._failed(exc, self.steps) from None
        self._file = None

    def __enter__(self) -> StepRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class BlockFields:
    """The record's fields of a run's successive blocks of steps (StepRecorder's chunks, the
    live view's steps): it keeps each link's lost count from one block to the next."""

    def __init__(self, header: RecordHeader):
        self.header = header
        self._lost_before = np.zeros(len(header.links), np.int64)  # cumulative, per link

    def __call__(self, block: StepBlock) -> dict[str, np.ndarray]:
        """Every field of the header for the steps of `block`, the next block of the run."""
        out = _chunk_fields(self.header, block, self._lost_before)
        if block.estimate_dropped is not None:
            self._lost_before = block.estimate_dropped[-1].astype(np.int64)
        return out


def _chunk_fields(
    header: RecordHeader, b: StepBlock, lost_before: np.ndarray
) -> dict[str, np.ndarray]:
    """Every field of the header for the steps of block `b` (first axis the step)."""
    out: dict[str, np.ndarray] = {"k": b.k, "t": b.t}
    offsets = np.cumsum([0, *header.nv]).tolist()
    for r, i in enumerate(header.ids):
        joints = slice(offsets[r], offsets[r + 1])
        out[f"q/{i}"], out[f"q_dot/{i}"], out[f"tau/{i}"] = (
            b.q[:, joints],
            b.q_dot[:, joints],
            b.tau[:, joints],
        )
    for name in (*_AGENT_VECTORS, *_ERRORS, "h_int_true"):
        out[name] = getattr(b, name)
    for row, name in enumerate(_AGENT_SCALARS):
        out[name] = b.scalars[:, row]
    out["box_pos"], out["box_quat"] = b.box_pose[:, :3], b.box_pose[:, 3:]
    used = np.repeat(b.k[:, None], len(header.links), axis=1)
    out["link_used"] = used
    if b.estimate_step is None or b.estimate_dropped is None:
        # lockstep: agent i used Estimate(k-1) of every neighbour at step k, none lost
        out["link_sent"], out["link_dropped"] = used - 1, np.zeros_like(used)
    else:  # as the agents report them; their lost counts are cumulative
        lost = b.estimate_dropped.astype(np.int64)
        out["link_sent"] = b.estimate_step.astype(np.int64)
        out["link_dropped"] = np.diff(lost, axis=0, prepend=lost_before[None])
    return out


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
