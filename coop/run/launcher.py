"""`coop run`: launch the physics server and one agent process per robot, follow the run, collect
the result, and leave no process behind whatever happens.

All children are started with subprocess (fork + exec, before any Zenoh session exists in this
process) into one process group, which is killed on Ctrl-C, on any failure and at the end. The
server reports progress and its result as JSON lines on its stdout; the agents' output goes to
log files whose tails are shown when something fails (in a temporary directory, removed when
the run ends, however it ends).

Ports. The embedded loopback layout gives a run a block of consecutive ports (the server on the
first, agent i on the first + i: coop.wire.zenoh_transport), reserved for the run by
coop.wire.ports.free_port_block (a lock file per port, held until the run ends).

Watching. Between the server's reports the launcher looks at its children every WATCH_PERIOD:
- an agent that exits before the run has started (before the server's first progress report)
  ends the run within the step deadline, named with how it exited and the last line of its
  log: the server would wait for it for its whole 60 s start timeout if it never said it was
  alive (the deadline is the server's time to report on it first, had the run started: it
  then names the agent itself, or holds it and reports on);
- an agent that is stopped (SIGSTOP, SIGTSTP: /proc state 'T') for AGENT_STOPPED_HANG before
  the run has started is hung: the run ends naming it, every process stopped. It is told
  apart by its state, not by how long it takes to start: a slow agent on a loaded machine is
  running or waiting (R, S, D), never 'T'. What this does not catch: an agent that runs
  but never gets ready (a loop in its start-up, a wait on something that never comes) is
  left to the server's start barrier (`the run did not start within 60 s: ...`). After the
  start a stopped agent is the server's: it misses the step deadline;
- a server that dies (its stdout closes without a result) ends the run at once, named with how
  it ended and the last step it reported;
- a server that is stopped (SIGSTOP: /proc state 'T') once no agent is left (the agents leave
  a silent server after their 5 s `--server-timeout`), or that is silent for longer than the
  step deadline, its final-state collection and a margin while stopped or without agents, is
  hung: the process group is killed and the run ends naming the server and its last step.
- the run's own Zenoh router (`router=True`, `coop run --router`) that exits ends the run at
  once, named with how it ended and the last step reported (the server may have reported
  first, naming the agents whose tokens vanished with the router: the router is the news).
After the start an agent's exit is the server's to handle (its team policy: abort or hold).

Interrupting. SIGINT (Ctrl-C) or SIGTERM (cli.py raises Terminated for it, taking Ctrl-C's
path) to the launcher's process is forwarded to the server, which ends its loop at its current
step and reports the summary of the steps that ran, marked `interrupted_at_step`, its record's
last chunk written (physics_server.process); it is waited for INTERRUPT_GRACE, then every
process is stopped as at any end, and the run raises Interrupted (coop.core.errors: exit code
130 / 143) with that summary: `interrupted (SIGTERM) at step k: all processes stopped`. An
interrupt before the server could report leaves no summary (`... before the run started`).
"""

from __future__ import annotations

import json
import math
import os
import secrets
import selectors
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents import compiled
from coop.core.errors import ConfigError, Interrupted, RunFailed, signal_of
from coop.run.console import clip
from coop.scenario.scenarios import ScenarioOptions
from coop.scenario.topology import Topology, load_topology
from coop.wire.ports import (
    MAX_PORT,
    PORT_START,
    PortBlock,
    free_port_block,
    lock_port,
    search_stop,
)

AGENT_EXIT_GRACE = 5.0  # [s] agents get this long to exit after the server is done
LOG_TAIL = 20  # lines of each failing child's log shown in the error report
WATCH_PERIOD = 0.1  # [s] longest time between two looks at the children
# A silent server is hung only after the step deadline, its collection of the agents' final
# states (physics_server.process.run_server's finals_timeout) and this margin have passed.
SERVER_FINALS_TIMEOUT = 5.0  # [s]
SERVER_SILENCE_MARGIN = 2.0  # [s]
SERVER_PROGRESS_STEPS = 100  # the server reports its progress every this many steps
# An agent stopped (/proc state 'T') this long before the run's start is hung: longer than a
# SIGSTOP + SIGCONT pause that should not end a run, well within the 10 s a user waits.
AGENT_STOPPED_HANG = 2.0  # [s]
# An interrupted server ends at its current step at once; it may be collecting the agents'
# final states of a run that had just ended (SERVER_FINALS_TIMEOUT).
INTERRUPT_GRACE = SERVER_FINALS_TIMEOUT + SERVER_SILENCE_MARGIN  # [s]
# numba's kernels are compiled (or loaded from its cache) once per process; two threads that
# start runs at once must not do it at the same time (agents.compiled is not thread-safe).
_COMPILE_LOCK = threading.Lock()


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path


# ---- ports (coop.wire.ports) and processes -----------------------------------------------
def process_alive(pid: int) -> bool:
    """Whether process `pid` exists and has not exited (a zombie has exited: it only waits for
    its parent to read its status)."""
    try:
        os.kill(pid, 0)
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (ProcessLookupError, PermissionError, OSError):
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


def ports_needed(topology: Topology) -> int:
    """The ports of a run's block: the server's and one per agent id up to the largest."""
    return max(topology.ids) + 1


def check_distributed(topology: Topology, deadline: float, port: int | None = None) -> None:
    """What a distributed run of `topology` needs beyond its options: a step deadline > 0, ids
    that fit the loopback port layout (agent i listens on port + i), and a readable
    $ZENOH_CONFIG (every process reads it). run_distributed checks it before any process
    starts; the commands should call it before they make a run directory.

    Raises:
        ConfigError: one line naming the option or the agent id, and the bound.
    """
    check_deadline(deadline)
    top = max(topology.ids)
    if port is None:
        first, last = PORT_START, search_stop() - 1
        where = f"ports {first}..{last}, below the ephemeral range"
    else:
        first, last = port, MAX_PORT
        where = f"--port {port}"
    if first + top > last:
        raise ConfigError(
            f"{topology.source}: agent id {top} does not fit a distributed run's loopback "
            f"ports (agent i listens on port + i; {where}): ids up to {last - first}"
        )
    if os.environ.get("ZENOH_CONFIG"):
        from coop.wire.zenoh_transport import server_settings

        server_settings(first).to_config()  # a ConfigError naming the file


def check_deadline(deadline: float) -> None:
    """ConfigError unless the step deadline (`--deadline`) is a number of seconds > 0."""
    if not (math.isfinite(deadline) and deadline > 0):
        raise ConfigError(f"--deadline must be a number of seconds > 0, got {deadline:g}")


@contextmanager
def _reserved(port: int | None, count: int) -> Iterator[int]:
    """The run's first port: a block reserved for the run (port None), the caller's own
    PortBlock, or a port the caller chose, whose ports are locked where no other coop run
    holds them (the caller's choice stands either way)."""
    if port is None:
        with free_port_block(count) as block:
            yield block
        return
    if isinstance(port, PortBlock):
        if port.count < count:
            raise ConfigError(
                f"the port block at {int(port)} has {port.count} ports, {count} needed"
            )
        yield port
        return
    fds = [fd for fd in (lock_port(p) for p in range(port, port + count)) if fd is not None]
    with PortBlock(port, count, fds):
        yield port


# ---- the run ----------------------------------------------------------------------------------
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
    zenoh_profile: str | None = None,
    tls_dir: Path | None = None,
    router: bool = False,
) -> dict:
    """Run `options` with one OS process per robot plus the physics server; return the summary
    (the same object as the in-process run's). Raises RunFailed on any fault (ConfigError, before
    any process starts, on options a distributed run cannot take: check_distributed). With
    `record_dir` (an existing run directory), the server writes the per-step record
    (coop.results.record) into it; without, it records nothing. `server_args`
    go to `coop server` as they are (e.g. the agent-loss policy), `agent_args[i]` to agent i's.
    `port`: the block's first port; None reserves a free block (free_port_block) for the run.
    `zenoh_profile`: `--zenoh-profile` of every process (None: theirs, the default).
    `tls_dir` (`coop run --tls DIR`, coop.wire.tls): a Zenoh router with the topology's
    certificate-keyed access control listens on tls/127.0.0.1:<port> (tls_router), and the
    server and the agents are its clients, each with its own certificate from DIR, listening
    nowhere.
    `router` (`coop run --router`): the same through a plain Zenoh router on
    tcp/127.0.0.1:<port> (plain_router). Either router is watched: its death ends the run at
    once with one line naming it, and every process is stopped.

    on_started({agent_id: pid}) is called once the processes exist (tests use it to inject
    faults); on_children({"server": pid, "agent <id>": pid, ...}) then too (`coop bench load`
    samples their memory)."""
    topology = load_topology(options.topology)
    check_distributed(topology, deadline, port)
    if zenoh_profile is not None:
        from coop.wire.zenoh_transport import profile_named

        profile_named(zenoh_profile)  # a ConfigError naming the valid ones, before any process
    if tls_dir is not None:
        from coop.wire.tls import check_tls_dir, run_processes

        check_tls_dir(tls_dir, run_processes(topology))  # a ConfigError naming the file
    if options.backend == "numba":
        # Compile the kernels (or load them from numba's cache) once, here, so that N agents
        # started at once do not each compile them; a backend that cannot load runs numpy.
        with _COMPILE_LOCK:
            options = options.model_copy(update={"backend": compiled.resolve_backend("numba")})
    run = run or f"run{os.getpid()}x{secrets.token_hex(3)}"
    profile = ["--zenoh-profile", zenoh_profile] if zenoh_profile is not None else []
    with (
        _reserved(port, ports_needed(topology)) as first_port,
        tls_router(tls_dir, options.topology, run, int(first_port), profile) as tls,
        plain_router(router and tls_dir is None, run, int(first_port), profile) as plain,
    ):
        return _launch(
            options,
            topology,
            run,
            int(first_port),
            deadline=deadline,
            progress=progress,
            on_started=on_started,
            on_children=on_children,
            record_dir=record_dir,
            server_args=[*profile, *tls.args, *plain.args, *server_args],
            agent_args={
                i: [*profile, *tls.args, *plain.args, *(agent_args or {}).get(i, ())]
                for i in topology.ids
            },
            router=plain.child or tls.child,
        )


@dataclass
class RouterChild:
    """A run's own Zenoh router (plain_router): the options that make a server or an agent
    its client, and its process (None: no router)."""

    args: list[str]
    child: Child | None = None


@contextmanager
def plain_router(
    wanted: bool, run: str, port: int, extra: Sequence[str] = ()
) -> Iterator[RouterChild]:
    """With `wanted`: `coop router` on tcp/127.0.0.1:`port` (_router), and the options that make
    a server or an agent its client; without, nothing and no options."""
    if not wanted:
        yield RouterChild([])
        return
    with _router("the Zenoh router", f"tcp/127.0.0.1:{port}", ["router"], [], run, extra) as r:
        yield r


@contextmanager
def tls_router(
    tls_dir: Path | None, topology: str, run: str, port: int, extra: Sequence[str] = ()
) -> Iterator[RouterChild]:
    """With `tls_dir`: `coop router --tls DIR --acl-from TOPOLOGY --run RUN` on
    tls/127.0.0.1:`port` (_router), and the options that make a server or an agent its TLS
    client; without, nothing and no options."""
    if tls_dir is None:
        yield RouterChild([])
        return
    tls = str(Path(tls_dir).resolve())
    argv = ["router", "--tls", tls, "--acl-from", str(topology), "--run", run]
    with _router("the TLS router", f"tls/127.0.0.1:{port}", argv, ["--tls", tls], run, extra) as r:
        yield r


ROUTER_STARTUP = 30.0  # [s] longest wait for a run's own router to listen


@contextmanager
def _router(
    name: str,
    endpoint: str,
    argv: list[str],
    client_args: list[str],
    run: str,
    extra: Sequence[str],
) -> Iterator[RouterChild]:
    """`coop <argv> --listen ENDPOINT <extra>` in its own process group, killed on leaving,
    waited for until it says it listens (a Zenoh client cannot open its session before: it
    fails at once); RunFailed naming it if it exits first or takes longer than
    ROUTER_STARTUP. Yields the clients' options (`client_args`, --connect ENDPOINT) and the
    process, which the launcher watches."""
    log = Path(tempfile.mkdtemp(prefix=f"coop-router-{run}-")) / "router.log"
    try:
        with log.open("w") as err:
            proc = subprocess.Popen(
                _cli() + [*argv, "--listen", endpoint, *extra],
                stdout=subprocess.DEVNULL,
                stderr=err,
                stdin=subprocess.DEVNULL,
                process_group=0,
            )
    except BaseException:
        shutil.rmtree(log.parent, ignore_errors=True)
        raise
    child = Child("router", proc, log)
    try:
        t_end = time.monotonic() + ROUTER_STARTUP
        while "router listening" not in log.read_text(errors="replace"):
            code = proc.poll()
            if code is not None or time.monotonic() > t_end:
                how = f"exited ({_how(code)})" if code is not None else "did not listen"
                last = _tail(log, 1)
                raise RunFailed(
                    f"{name} {how} on {endpoint}" + (f": {clip(last)}" if last else ""),
                    None,
                    _logs([child]),
                )
            time.sleep(WATCH_PERIOD)
        yield RouterChild([*client_args, "--connect", endpoint], child)
    finally:
        _kill_group(proc.pid, [child])
        shutil.rmtree(log.parent, ignore_errors=True)


def _launch(
    options: ScenarioOptions,
    topology: Topology,
    run: str,
    port: int,
    *,
    deadline: float,
    progress: Callable[[int, int], None] | None,
    on_started: Callable[[dict[int, int]], None] | None,
    on_children: Callable[[dict[str, int]], None] | None,
    record_dir: Path | None,
    server_args: Sequence[str],
    agent_args: dict[int, Sequence[str]],
    router: Child | None = None,
) -> dict:
    common = _common_args(options, run, port)
    logdir = Path(tempfile.mkdtemp(prefix="coop-run-"))
    children: list[Child] = []
    pgid = None
    watch: _Watch | None = None
    gap = progress_gap(options, server_args)
    try:
        server_log = logdir / "server.log"
        # The run directory is the caller's (it writes the summary): the server only records
        # into it, and makes none of its own.
        record = (
            ["--record-dir", str(Path(record_dir).resolve())]
            if record_dir is not None
            else ["--no-record"]
        )
        with server_log.open("w") as err:
            server = subprocess.Popen(
                _cli()
                + ["server", *common, "--deadline", str(deadline), "--jsonl", *record]
                + list(server_args),
                stdout=subprocess.PIPE,
                stderr=err,
                stdin=subprocess.DEVNULL,
                process_group=0,
            )
        pgid = server.pid
        children.append(Child("server", server, server_log))
        for agent_id in topology.ids:
            log = logdir / f"agent{agent_id}.log"
            argv = agent_argv(options, agent_id, run, port) + list(agent_args.get(agent_id, ()))
            with log.open("w") as out:
                proc = subprocess.Popen(
                    argv,
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    process_group=pgid,
                )
            children.append(Child(f"agent {agent_id}", proc, log))
        if on_started is not None:
            on_started({int(c.name.split()[1]): c.proc.pid for c in children[1:]})
        if on_children is not None:
            on_children({c.name: c.proc.pid for c in [*children, *([router] if router else [])]})
        watch = _Watch(children, progress, options.steps, deadline + gap, deadline + gap, router)
        summary, error = watch.follow()
        try:
            server.wait(AGENT_EXIT_GRACE)  # its output closed: it is exiting
        except subprocess.TimeoutExpired:
            pass
        if router is not None and router.proc.poll() is not None and (summary is None or error):
            # the server saw every agent's token vanish with the router: the router is the news
            raise RunFailed(watch.router_ended(), summary, _logs([*children, router]))
        if summary is None:
            raise RunFailed(watch.server_ended(server.returncode, error), None, _logs(children))
        _wait_all(children[1:], AGENT_EXIT_GRACE)
        if error is not None:
            raise RunFailed(error, summary, _logs(children))
        return summary
    except KeyboardInterrupt as interrupt:  # SIGINT, or SIGTERM (Terminated)
        if watch is None and children:  # the server exists: it can still report
            watch = _Watch(children, None, options.steps, deadline + gap, deadline + gap)
        raise _interrupted(signal_of(interrupt), watch) from None
    finally:
        _kill_group(pgid, children)
        shutil.rmtree(logdir, ignore_errors=True)  # a failure's tails are in its RunFailed


def _interrupted(signum: int, watch: _Watch | None) -> Interrupted:
    """The Interrupted of a run stopped by signal `signum` (module docstring): the server, if
    it has not reported its summary yet, is sent the same signal and followed for
    INTERRUPT_GRACE for the summary of the steps that ran; the caller then stops every
    process."""
    if watch is None:
        return Interrupted(signum, None, " before the run started: all processes stopped")
    server = watch.server.proc
    if watch.summary is None and server.poll() is None:
        try:
            os.kill(server.pid, signum)
        except ProcessLookupError:
            pass
        watch.follow(until=time.monotonic() + INTERRUPT_GRACE)
    summary = watch.summary
    if summary is None:
        where = (
            "before the run started"
            if watch.last_step is None
            else f"after step {watch.last_step} of {watch.steps} (the server sent no summary)"
        )
        return Interrupted(signum, None, f" {where}: all processes stopped")
    # a server that had just ended its run before the signal reached it: interrupted there
    step = int(summary.setdefault("interrupted_at_step", summary.get("steps", 0)))
    exc = Interrupted(signum, step, ": all processes stopped")
    summary["error"] = str(exc)
    exc.summary = summary
    return exc


def progress_gap(options: ScenarioOptions, server_args: Sequence[str]) -> float:
    """[s] The longest wall time between two of the server's progress reports that its pace
    explains: in wall-clock mode (`--realtime R`) SERVER_PROGRESS_STEPS steps take that many
    slots of dt / R; as fast as lockstep, none."""
    realtime = _flag_value(server_args, "--realtime")
    return SERVER_PROGRESS_STEPS * options.dt / realtime if realtime and realtime > 0 else 0.0


def _flag_value(args: Sequence[str], flag: str) -> float | None:
    args = list(args)
    for k, arg in enumerate(args):
        value = arg.partition("=")[2] if arg.startswith(flag + "=") else None
        if arg == flag and k + 1 < len(args):
            value = args[k + 1]
        if value is not None:
            try:
                return float(value)
            except ValueError:
                return None  # the server refuses it itself
    return None


class _Watch:
    """Follows the server's JSON lines and watches every child meanwhile (module docstring).
    `answer_time` [s]: how long the server may take to report on an agent that left (if the
    run had started, it names the agent itself, within a step's deadline); `step_time` [s]:
    the longest step a live server may take, beyond which a silent server is looked at."""

    def __init__(
        self,
        children: list[Child],
        progress: Callable[[int, int], None] | None,
        steps: int,
        answer_time: float,
        step_time: float,
        router: Child | None = None,
    ):
        self.server, self.agents = children[0], children[1:]
        self.router = router
        self.children = children
        self.progress = progress
        self.steps = steps
        self.answer_time = answer_time
        self.silence_limit = step_time + SERVER_FINALS_TIMEOUT + SERVER_SILENCE_MARGIN
        self.last_step: int | None = None  # the last step the server reported
        self.summary: dict | None = None  # the server's result, once reported
        self.error: str | None = None
        self._gone: dict[str, float] = {}  # agents seen exited before the first report: when
        self._stopped: dict[str, float] = {}  # agents seen stopped before the first report
        self._pending = b""  # the start of a line not yet whole
        self._closed = False  # the server's stdout closed

    def follow(self, until: float | None = None) -> tuple[dict | None, str | None]:
        """Until the server's stdout closes: its summary and error (None, None without).
        With `until` (a time.monotonic(); an interrupted run): at most until then, and
        without looking at the children."""
        proc = self.server.proc
        assert proc.stdout is not None  # stdout=PIPE
        fd = proc.stdout.fileno()
        heard = time.monotonic()
        with selectors.DefaultSelector() as selector:
            selector.register(fd, selectors.EVENT_READ)
            while not self._closed:
                wait = WATCH_PERIOD
                if until is not None:
                    wait = min(wait, until - time.monotonic())
                    if wait <= 0:
                        break
                if selector.select(wait):
                    chunk = os.read(fd, 1 << 16)
                    if not chunk:
                        self._closed = True
                        break
                    heard = time.monotonic()
                    *lines, self._pending = (self._pending + chunk).split(b"\n")
                    for line in lines:
                        self._hear(_event(line))
                if self.summary is None and until is None:
                    self._look(time.monotonic(), heard)
        return self.summary, self.error

    def _hear(self, event: dict[str, Any]) -> None:
        if "progress" in event:
            self.last_step = int(event["progress"][0])
            if self.progress is not None:
                self.progress(*event["progress"])
        elif "summary" in event:
            self.summary, self.error = event["summary"], event.get("error")

    def _look(self, now: float, heard: float) -> None:
        """RunFailed if the run's router died, an agent died or hung before the start or the
        server hung (module docstring)."""
        if self.router is not None and self.router.proc.poll() is not None:
            raise RunFailed(self.router_ended(), None, _logs([*self.children, self.router]))
        if self.last_step is None:
            for agent in self.agents:
                self._look_stopped(agent, now)
                code = agent.proc.poll()
                if code is None:
                    continue
                # If the run had started, the server names the agent itself (abort) or holds
                # it and reports on: give it the time to, then name the agent here.
                if now - self._gone.setdefault(agent.name, now) < self.answer_time:
                    continue
                last = _tail(agent.log, 1)
                raise RunFailed(
                    f"{agent.name} exited ({_how(code)}) before the run started"
                    + (f": {clip(last)}" if last else ""),
                    None,
                    _logs(self.children),
                )
        if self.server.proc.poll() is not None:
            return  # its output closes next: follow() reports it
        silent = now - heard
        stopped = _process_state(self.server.proc.pid) == "T"
        orphaned = all(a.proc.poll() is not None for a in self.agents)
        # Stopped with every agent gone (they leave a silent server after their timeout),
        # nothing can go on; otherwise give a live server its time to finish.
        if (stopped and orphaned) or (silent > self.silence_limit and (stopped or orphaned)):
            why = "stopped (SIGSTOP)" if stopped else "left without agents"
            raise RunFailed(
                f"the physics server (pid {self.server.proc.pid}) hung: {why} and silent for "
                f"{silent:.0f} s {self._at()}; its processes were killed",
                None,
                _logs(self.children),
            )

    def _look_stopped(self, agent: Child, now: float) -> None:
        """RunFailed if `agent` has been stopped (/proc state 'T') for AGENT_STOPPED_HANG, seen
        before the run's start (module docstring); a look that finds it not stopped resets
        the clock (a SIGCONT)."""
        if _process_state(agent.proc.pid) != "T":
            self._stopped.pop(agent.name, None)
            return
        if now - self._stopped.setdefault(agent.name, now) >= AGENT_STOPPED_HANG:
            raise RunFailed(
                f"{agent.name} (pid {agent.proc.pid}) hung before the run started: stopped "
                f"(SIGSTOP) for {AGENT_STOPPED_HANG:g} s; every process of the run was stopped",
                None,
                _logs(self.children),
            )

    def router_ended(self) -> str:
        """The message for the run's router that exited (every client lost the others)."""
        assert self.router is not None
        code = self.router.proc.returncode
        return (
            f"the Zenoh router (pid {self.router.proc.pid}) "
            f"{'died' if code < 0 else 'exited'} ({_how(code)}) {self._at()}; "
            "every process of the run was stopped"
        )

    def server_ended(self, code: int | None, error: str | None) -> str:
        """The message for a server whose output closed without a result."""
        if error is not None:
            return f"the physics server failed {self._at()}: {error}"
        how = "closed its output" if code is None else _how(code)
        last = _tail(self.server.log, 1)
        return f"the physics server died ({how}) {self._at()}" + (
            f": {clip(last)}" if last and code is not None and code >= 0 else ""
        )

    def _at(self) -> str:
        if self.last_step is None:
            return "before its first progress report"
        return f"after step {self.last_step} of {self.steps}"


def _event(line: bytes) -> dict[str, Any]:
    try:
        event = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {}
    return event if isinstance(event, dict) else {}


def _how(code: int) -> str:
    """A process's exit status in words: 'exit code 2', 'killed by SIGKILL'."""
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _process_state(pid: int) -> str | None:
    """The state letter of /proc/<pid>/stat ('R', 'S', 'T' stopped, 'Z', ...), None if gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rpartition(")")[2].split()[0]  # after the command name, which may hold spaces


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
        + ["agent", "--id", str(agent_id), *_common_args(options, run, int(port))]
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
            if sig == signal.SIGTERM:
                os.killpg(pgid, signal.SIGCONT)  # a stopped process acts on SIGTERM only then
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
