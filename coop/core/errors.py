"""The project's exceptions: one root, one subclass per concern. Messages name what is wrong and,
where there is a finite set of valid choices, list them."""

from __future__ import annotations

import signal
from typing import Any


class CoopError(Exception):
    """Root of every error this project raises on purpose. `summary`: the summary (the `--json`
    object) of the run up to the error, where a run that failed attaches it (coop.run)."""

    exit_code = 1
    summary: dict[str, Any] | None = None


class ConfigError(CoopError):
    """A configuration value (gain, scenario option, file) is invalid."""

    exit_code = 2


class TopologyError(ConfigError):
    """A topology file is malformed or describes an unusable graph."""


class RobotModelError(ConfigError):
    """A robot type is unknown or its model cannot be built."""


class SchemaError(CoopError):
    """A message does not decode, does not match its schema, or is not one its receiver can use.
    `reason` is a short tag (one of coop.wire.messages.DROP_REASONS) by which receivers count
    drops."""

    def __init__(self, message: str, reason: str = "field"):
        super().__init__(message)
        self.reason = reason


class PhysicsError(CoopError):
    """The simulation produced a non-finite or otherwise unusable state."""


class NumericalFault(PhysicsError):
    """A controller output or the simulated state turned non-finite: the message names the
    robot (or the box), the quantity and the step, e.g. "robot 3: non-finite tau at step 1234".
    The run stops there (exit code 1); what was recorded up to the fault is kept."""


class SingularityError(NumericalFault):
    """A matrix the controller inverts is singular: a robot's Jacobian lost rank (a singular
    configuration, which Assumption 3.2 excludes). The message names the robot and the step
    where the controller knows them, e.g. "robot 3: rank-deficient Jacobian at step 1234"."""


class LockstepTimeout(CoopError):
    """An agent did not answer within the step deadline."""


class RecordError(CoopError):
    """A run directory or its per-step record is missing, unreadable or of another format."""

    exit_code = 2


class RecordWriteError(RecordError):
    """The run directory could not be written to while the run went (a full disk, no
    permission, a read-only file system): the run ends there, the message naming the file, the
    reason and the step; the record keeps every step before it (exit code 1: a failed run)."""

    exit_code = 1


class AgentFailed(CoopError):
    """This agent's step raised or produced a non-finite value; the server has been told."""


class AgentHeldOut(CoopError):
    """The server holds this agent's robot (it was lost): a new process must --rejoin."""


class AgentLost(CoopError):
    """An agent process died, failed or stopped answering during the run."""


class RunFailed(CoopError):
    """A distributed run ended on a fault; `summary` has everything recorded up to it, `logs`
    the processes' last output."""

    def __init__(self, message: str, summary: dict[str, Any] | None = None, logs: str = ""):
        super().__init__(message)
        self.summary = summary
        self.logs = logs


class RenderError(CoopError):
    """Offscreen rendering or video encoding is not available or failed."""


class Interrupted(CoopError):
    """A run stopped by a signal: SIGINT (Ctrl-C) or SIGTERM. A run stops between two steps:
    `step` is the one it stopped at (steps 0 to step - 1 ran; None: before any step could be
    named), and its `summary`, where there is one, is over those steps, marked
    `"interrupted_at_step": step`. Exit code 128 + the signal's number, the shells'
    convention: 130 for SIGINT, 143 for SIGTERM."""

    def __init__(self, signum: int, step: int | None = None, detail: str = ""):
        where = f" at step {step}" if step is not None else ""
        super().__init__(f"interrupted ({signal.Signals(signum).name}){where}{detail}")
        self.signum = signum
        self.step = step
        self.exit_code = 128 + signum


class Terminated(KeyboardInterrupt):
    """SIGTERM as an exception (cli.py raises it from its handler in the run commands): it
    takes Ctrl-C's path, every `except KeyboardInterrupt`; `signal_of` tells the two apart."""

    signum = signal.SIGTERM


def signal_of(interrupt: KeyboardInterrupt) -> int:
    """The signal an interrupt came from: SIGTERM for Terminated, else SIGINT (Ctrl-C)."""
    return int(getattr(interrupt, "signum", signal.SIGINT))
