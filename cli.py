"""`coop`: the command line of the cooperative-manipulation project.

The root typer app only: the commands, each beside its body, are in coop.cli (one module per
concept) and coop.bench (`coop bench`); this module lists them in the order of `coop --help`.
Project errors become one-line messages with an exit code (2 for bad input, 1 for a failed
run; coop.cli.call); `--debug` shows the traceback instead. Help is plain click text, reflowed
to the terminal's width (rich markup would take the units in brackets, `[s]`, `[px]`, for
tags).

Signals. Ctrl-C (SIGINT) is Python's KeyboardInterrupt; in the commands that run a scenario
(INTERRUPTIBLE) SIGTERM takes the same path (Terminated), its handler set before the command's
body starts. A run stops between two steps with the summary of the steps that ran
(coop.core.errors.Interrupted); anywhere else an interrupt is one line, `error: interrupted
(SIGINT)`. The exit code is 128 + the signal's number: 130 for SIGINT, 143 for SIGTERM.
"""

from __future__ import annotations

import os

# One BLAS thread per process unless the user chose (set before numpy loads, which reads it):
# the lockstep's matrices are small, and OpenBLAS's idle worker spins on the cores the team's
# other processes need (measured: 6.6 % of a core beside a distributed server's main thread).
for _threads in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_threads, "1")

import signal
import sys
from collections.abc import Sequence
from types import FrameType
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

from coop.bench import commands as bench
from coop.cli import network, processes, results, runs, sweep, topology
from coop.core.errors import Terminated

HELP_MAX_WIDTH = 120  # [columns] help fills the terminal up to this width (click: 80)


# click's exceptions as this typer raises them (typer >= 0.24 vendors click as typer._click)
_click_exceptions = sys.modules[typer.BadParameter.__module__]
_UsageError: type[Exception] = _click_exceptions.UsageError
_ClickException: type[Exception] = _click_exceptions.ClickException
# click >= 8.2 raises it for a group called without a command (no_args_is_help)
_NoArgsIsHelp: type[Exception] = getattr(_click_exceptions, "NoArgsIsHelpError", _UsageError)


class _OneLineUsageErrors(TyperGroup):
    """click's usage errors (an unknown option, a choice not in its list, a missing argument)
    as one line naming the problem and the command's help, exit code 2, like the project's own
    errors (click prints its usage, a hint and the error over four lines)."""

    def main(
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        windows_expand_args: bool = True,
        **extra: Any,
    ) -> Any:
        given = (args, prog_name, complete_var)
        if not standalone_mode:
            return super().main(*given, False, windows_expand_args, **extra)
        try:
            code = super().main(*given, False, windows_expand_args, **extra)
        except _NoArgsIsHelp as exc:  # `coop` alone: the help
            exc.show()  # type: ignore[attr-defined]
            sys.exit(exc.exit_code)  # type: ignore[attr-defined]
        except _UsageError as exc:
            ctx = exc.ctx  # type: ignore[attr-defined]
            where = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
            message = exc.format_message().replace(": Value error, ", ": ")  # type: ignore[attr-defined]
            typer.echo(f"error: {message}{where}", err=True)
            sys.exit(exc.exit_code)  # type: ignore[attr-defined]
        except _ClickException as exc:
            exc.show()  # type: ignore[attr-defined]
            sys.exit(exc.exit_code)  # type: ignore[attr-defined]
        except typer.Abort:
            typer.echo("error: aborted", err=True)
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    cls=_OneLineUsageErrors,
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    rich_markup_mode=None,
    context_settings={"max_content_width": HELP_MAX_WIDTH},
    help="Distributed adaptive control of networked cooperative mobile manipulators.",
)
for command in (
    runs.simulate,
    runs.run,
    runs.demo,
    processes.server,
    processes.agent,
    network.router,
    network.health,
    network.certs,
    sweep.sweep,
    results.compare,
    results.plot,
    results.export,
    results.render,
    results.replay,
):
    app.command()(command)
app.add_typer(topology.app, name="topology")
app.add_typer(bench.app, name="bench")

# The commands in which SIGTERM is Ctrl-C's KeyboardInterrupt (module docstring). Not the
# agent and router processes: the launcher stops those with SIGTERM, which ends them at once.
INTERRUPTIBLE = ("simulate", "run", "demo", "server")


@app.callback()
def _main(
    ctx: typer.Context,
    debug: Annotated[bool, typer.Option("--debug", help="show tracebacks")] = False,
) -> None:
    del debug  # read from the root context where an error is handled (coop.cli.call)
    if ctx.invoked_subcommand in INTERRUPTIBLE:
        signal.signal(signal.SIGTERM, _terminated)


def _terminated(_signum: int, _frame: FrameType | None) -> None:
    raise Terminated()


if __name__ == "__main__":
    app()
