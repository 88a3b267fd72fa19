"""`coop run`: launch the physics server and one agent process per robot, follow the run, collect
the result, and leave no process behind whatever happens.

All children are started with subprocess (fork + exec, before any Zenoh session exists in this
process) into one process group, which is killed on Ctrl-C, on any failure and at the end. The
server reports progress and its result as JSON lines on its stdout; the agents' output goes to
log files whose tails are shown when something fails.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from agents import compiled
from coop.core.errors import CoopError
from coop.scenario.scenarios import ScenarioOptions
from coop.scenario.topology import load_topology

AGENT_EXIT_GRACE = 5.0  # [s] agents get this long to exit after the server is done
LOG_TAIL = 20  # lines of each failing child's log shown in the error report


class RunFailed(CoopError):
    """A distributed run ended on a fault; `summary` has everything recorded up to it."""

    def __init__(self, message: str, summary: dict | None = None, logs: str = ""):
        super().__init__(message)
        self.summary = summary
        self.logs = logs


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path


def free_port_block(count: int, start: int = 7650, stop: int = 40000) -> int:
    """The first port p >= start such that p .. p + count - 1 are all free on loopback."""
    port = start
    while port + count < stop:
        ok = True
        for p in range(port, port + count):
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind(("127.0.0.1", p))
                except OSError:
                    ok = False
                    port = p + 1
                    break
        if ok:
            return port
    raise CoopError(f"no block of {count} free TCP ports on 127.0.0.1 in [{start}, {stop})")


def _cli() -> list[str]:
    return [sys.executable, "-m", "cli"]


def _tail(path: Path, lines: int = LOG_TAIL) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join(text[-lines:])


def run_distributed(
    options: ScenarioOptions,
    *,
    deadline: float = 5.0,
    port: int | None = None,
    run: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    on_started: Callable[[dict[int, int]], None] | None = None,
    record_dir: Path | None = None,
    server_args: Sequence[str] = (),
    agent_args: dict[int, Sequence[str]] | None = None,
    on_children: Callable[[dict[str, int]], None] | None = None,
) -> dict:
    """Run `options` with one OS process per robot plus the physics server; return the summary
    (the same object as the in-process run's). Raises RunFailed on any fault. With
    `record_dir` (an existing run directory), the server writes the per-step record
    (coop.results.record) into it; without, it records nothing. `server_args`
    go to `coop server` as they are (e.g. the agent-loss policy), `agent_args[i]` to agent i's.

    on_started({agent_id: pid}) is called once the processes exist (tests use it to inject
    faults); on_children({"server": pid, "agent <id>": pid, ...}) then too (`coop bench load`
    samples their memory)."""
    topology = load_topology(options.topology)
    if options.backend == "numba":
        # Compile the kernels (or load them from numba's cache) once, here, so that N agents
        # started at once do not each compile them; a backend that cannot load runs numpy.
        options = options.model_copy(update={"backend": compiled.resolve_backend("numba")})
    port = port if port is not None else free_port_block(max(topology.ids) + 1)
    run = run or f"run{os.getpid()}x{secrets.token_hex(3)}"
    logdir = Path(tempfile.mkdtemp(prefix="coop-run-"))
    common = _common_args(options, run, port)
    children: list[Child] = []
    pgid = None
    try:
        server_log = logdir / "server.log"
        # The run directory is the caller's (it writes the summary): the server only records
        # into it, and makes none of its own.
        record = (
            ["--record-dir", str(Path(record_dir).resolve())]
            if record_dir is not None
            else ["--no-record"]
        )
        server = subprocess.Popen(
            _cli()
            + ["server", *common, "--deadline", str(deadline), "--jsonl", *record, *server_args],
            stdout=subprocess.PIPE,
            stderr=server_log.open("w"),
            stdin=subprocess.DEVNULL,
            process_group=0,
            text=True,
        )
        pgid = server.pid
        children.append(Child("server", server, server_log))
        for agent_id in topology.ids:
            log = logdir / f"agent{agent_id}.log"
            argv = agent_argv(options, agent_id, run, port) + list(
                (agent_args or {}).get(agent_id, ())
            )
            proc = subprocess.Popen(
                argv,
                stdout=log.open("w"),
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                process_group=pgid,
            )
            children.append(Child(f"agent {agent_id}", proc, log))
        if on_started is not None:
            on_started({int(c.name.split()[1]): c.proc.pid for c in children[1:]})
        if on_children is not None:
            on_children({c.name: c.proc.pid for c in children})
        summary, error = None, None
        assert server.stdout is not None  # stdout=PIPE
        for line in server.stdout:
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            if "progress" in event and progress is not None:
                progress(*event["progress"])
            elif "summary" in event:
                summary, error = event["summary"], event.get("error")
        server.wait()
        _wait_all(children[1:], AGENT_EXIT_GRACE)
        if summary is None:
            raise RunFailed(
                f"the physics server exited ({server.returncode}) without a result",
                None,
                _logs(children),
            )
        if error is not None:
            raise RunFailed(error, summary, _logs(children))
        return summary
    except KeyboardInterrupt:
        raise RunFailed("interrupted (Ctrl-C): all processes stopped") from None
    finally:
        _kill_group(pgid, children)


def _common_args(options: ScenarioOptions, run: str, port: int) -> list[str]:
    # Only the fields set: a default written out counts as set when read back, and a scenario
    # may resolve unset fields (e.g. its own k1), so the processes would run another run.
    return [
        "--options-json",
        options.model_dump_json(exclude_unset=True),
        "--run",
        run,
        "--port",
        str(port),
    ]


def agent_argv(
    options: ScenarioOptions, agent_id: int, run: str, port: int, rejoin: bool = False
) -> list[str]:
    """The command line of agent `agent_id` of a run (with `rejoin`: a restarted agent that
    takes its robot back from a server holding it)."""
    return (
        _cli()
        + ["agent", "--id", str(agent_id), *_common_args(options, run, port)]
        + (["--rejoin"] if rejoin else [])
    )


def _wait_all(children: list[Child], timeout: float) -> None:
    t_end = time.monotonic() + timeout
    for c in children:
        try:
            c.proc.wait(max(0.0, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass


def _kill_group(pgid: int | None, children: list[Child]) -> None:
    if pgid is None:
        return
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if all(c.proc.poll() is not None for c in children):
            break
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            break
        _wait_all(children, 2.0)
    for c in children:
        if c.proc.stdout:
            c.proc.stdout.close()


def _logs(children: list[Child]) -> str:
    parts = []
    for c in children:
        tail = _tail(c.log)
        if tail:
            parts.append(f"--- {c.name} (exit {c.proc.poll()}) ---\n{tail}")
    return "\n".join(parts)
