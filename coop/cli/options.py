"""The options several commands share, declared once: the choices as enums, the Annotated
options, and the scenario's argument and options of simulate / run / server / agent
(`scenario_options`) with the dataclass they are handed over in (`ScenarioArgs`).

The choices' values are written out here, not imported from the layers that validate them
(coop.core.config's gain sets, agents.compiled's backends, physics_server.team's policies, ...):
`coop --help` imports no physics, numba or pydantic, and `coop agent` never loads the physics
server. tests/coop/test_cli_options.py checks that every enum has exactly the values of the
list it stands for. The layers below still validate what they are given (experiment files and
--set reach them without these enums).
"""

from __future__ import annotations

import functools
import inspect
import typing
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    from coop.core.types import Backend as BackendName
    from coop.scenario.scenarios import ScenarioOptions


# ---- the choices (tests/coop/test_cli_options.py: each as the layer that validates it) -------
class Control(StrEnum):
    """coop.scenario.scenarios.CONTROL_MODES"""

    kinematic = "kinematic"
    interaction = "interaction"


class GainSet(StrEnum):
    """coop.core.config.GAIN_SETS"""

    default = "default"
    paper = "paper"


class Estimator(StrEnum):
    """coop.core.config.EstimatorConfig.kind"""

    kalman = "kalman"
    lowpass = "lowpass"
    none = "none"


class Backend(StrEnum):
    """agents.compiled.BACKENDS"""

    numpy = "numpy"
    numba = "numba"


class ZenohProfile(StrEnum):
    """coop.wire.zenoh_transport.PROFILES"""

    tuned = "tuned"
    default = "default"


class ZenohMode(StrEnum):
    """coop.wire.zenoh_transport.settings_from_options's modes"""

    peer = "peer"
    client = "client"


class Mode(StrEnum):
    """coop.run.sweep.MODES"""

    inprocess = "inprocess"
    distributed = "distributed"


class AgentLoss(StrEnum):
    """physics_server.team.POLICIES"""

    abort = "abort"
    hold = "hold"


def value(choice: StrEnum | None) -> str | None:
    """The plain string of a choice (None stays None): what the bodies are given."""
    return None if choice is None else choice.value


# ---- the options --------------------------------------------------------------------------------
ScenarioArg = Annotated[str, typer.Argument(help="case1 (pick and place) or case2 (squeeze)")]
ProcessScenarioArg = Annotated[str | None, typer.Argument(help="case1 or case2")]
TopologyOpt = Annotated[
    Path | None,
    typer.Option(
        "--topology", envvar="COOP_TOPOLOGY", help="topology YAML (default topologies/ring4.yaml)"
    ),
]
SecondsOpt = Annotated[
    float | None, typer.Option("--seconds", envvar="COOP_SECONDS", help="simulated time [s]")
]
ControlOpt = Annotated[
    Control | None,
    typer.Option("--control", help="pure kinematic control or interaction control"),
]
NoiseOpt = Annotated[bool, typer.Option("--noise/--no-noise", help="the paper's sensor noise")]
SeedOpt = Annotated[int, typer.Option("--seed", help="seed of noise and parameter errors")]
GeomOpt = Annotated[
    float, typer.Option("--geometry-error", help="case1: planned box size error along x [m]")
]
GainsOpt = Annotated[
    GainSet,
    typer.Option(
        "--gains",
        help="default: the paper's gains with K_pi = 1 I (they converge on these robots); "
        "paper: exactly the printed values (K_pi = 150 I)",
    ),
]
EstimatorOpt = Annotated[
    Estimator | None,
    typer.Option(
        "--estimator",
        help="each robot's estimate of its own joint state from its noisy sensing: kalman "
        "(default; agents/estimator.py) | lowpass | none (the raw sensing)",
    ),
]
ZenohProfileOpt = Annotated[
    ZenohProfile | None,
    typer.Option(
        "--zenoh-profile",
        help="tuned (default: shared memory off, the lowlatency transport, a lock-free "
        "receive) | default (Zenoh's own configuration); coop/wire/zenoh_transport.py",
    ),
]
BackendOpt = Annotated[
    Backend | None,
    typer.Option(
        "--backend",
        help="the controller step: numba (default, compiled; $COOP_BACKEND overrides it) | "
        "numpy (the readable reference)",
    ),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON object")]
DeadlineOpt = Annotated[
    float, typer.Option("--deadline", help="wall-clock deadline per lockstep step [s]")
]
RunOpt = Annotated[
    str, typer.Option("--run", envvar="COOP_RUN", help="run name: the key prefix coop/<run>/")
]
PortOpt = Annotated[
    int,
    typer.Option(
        "--port", help="embedded Zenoh layout: server on PORT, agent i on PORT + i (loopback)"
    ),
]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--connect",
        envvar="COOP_CONNECT",
        help="Zenoh endpoint to connect to (repeatable; in "
        "the variable: space-separated), e.g. a router",
    ),
]
ListenOpt = Annotated[
    list[str] | None,
    typer.Option("--listen", envvar="COOP_LISTEN", help="Zenoh endpoint to listen on (repeatable)"),
]
ZenohModeOpt = Annotated[
    ZenohMode | None,
    typer.Option(
        "--zenoh-mode",
        envvar="COOP_ZENOH_MODE",
        help="peer | client (default: client when "
        "--connect is given without --listen, as through a router; else peer)",
    ),
]
ZenohConfigOpt = Annotated[
    Path | None, typer.Option("--zenoh-config", help="Zenoh JSON5 config (or set ZENOH_CONFIG)")
]
TlsOpt = Annotated[
    Path | None,
    typer.Option(
        "--tls",
        envvar="COOP_TLS",
        help="directory of `coop certs`: TLS with mutual authentication on every Zenoh link, "
        "this process's own certificate from it (coop/wire/tls.py)",
    ),
]
OptionsJsonOpt = Annotated[str | None, typer.Option("--options-json", hidden=True)]
AgentLossOpt = Annotated[
    AgentLoss,
    typer.Option(
        "--on-agent-loss",
        envvar="COOP_ON_AGENT_LOSS",
        help="abort: end the run naming the lost "
        "agent; hold: reuse its last torque for up to --hold-steps steps (a `coop agent --rejoin` "
        "takes it back), then abort",
    ),
]
HoldStepsOpt = Annotated[
    int,
    typer.Option(
        "--hold-steps",
        help="policy hold: steps a lost robot's torque is held before the run aborts",
    ),
]
HoldWaitOpt = Annotated[
    float,
    typer.Option(
        "--hold-wait",
        help="policy hold: hold a lost robot exactly --hold-steps steps, the lockstep waiting "
        "up to this long [s] for its rejoiner (while it starts, and for its Ready at the hold's "
        "end); the agents' --server-timeout must be longer (0: off)",
    ),
]
RealtimeOpt = Annotated[
    float,
    typer.Option(
        "--realtime",
        help="pace the steps to wall-clock time at this rate (1: real time, 0.1: ten "
        "times slower; 0: as fast as lockstep allows); a command later than its step's slot keeps "
        "the previous torque and is counted",
    ),
]
RtPriorityOpt = Annotated[
    int | None,
    typer.Option(
        "--rt-priority",
        envvar="COOP_RT_PRIORITY",
        help="run the server and the agents under real-time scheduling (SCHED_FIFO) at this "
        "priority, 1..99: on a busy machine they run as soon as a message is in; needs root, "
        "CAP_SYS_NICE or `ulimit -r` (coop/run/priority.py)",
    ),
]
OutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out",
        help="run directory for the record, "
        "config and summary (default runs/<UTC time>-"
        "<scenario>-<command>/)",
    ),
]
FoxgloveOpt = Annotated[
    str | None,
    typer.Option(
        "--foxglove",
        metavar="[HOST:]PORT",
        help="serve the run live on Foxglove's WebSocket protocol at HOST:PORT (HOST default "
        "127.0.0.1; PORT 0: a free one; Foxglove's default is 8765): the record's channels, "
        "at most 30 times a second (coop.results.live; pip install -e '.[foxglove]')",
    ),
]
RecordOpt = Annotated[
    bool,
    typer.Option(
        "--record/--no-record",
        help="make a run directory (per-step record, config, summary) at --out or under runs/; "
        "--no-record leaves none (e.g. to time the loop alone)",
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="override an experiment "
        "option: KEY=VALUE (YAML value, dotted key; "
        "repeatable), e.g. --set loss=0.2",
    ),
]
ModeOpt = Annotated[Mode, typer.Option("--mode", help="in this process or one process per robot")]
RunDirArg = Annotated[Path, typer.Argument(help="a run directory (from simulate, run or demo)")]


# ---- a scenario's options -----------------------------------------------------------------------
@dataclass(frozen=True)
class ScenarioArgs:
    """A run's options as the command line gives them; `options()` validates them."""

    scenario: str | None
    topology: Path | None = None
    seconds: float | None = None
    control: str | None = None
    noise: bool = True
    seed: int = 0
    geometry_error: float = 0.0
    options_json: str | None = None  # from the launcher: replaces all the others
    gains: str = "default"  # a gain set of coop.core.config.GAIN_SETS
    estimator: str | None = None  # EstimatorConfig.kind; None: the default
    backend: BackendName | None = None  # None: $COOP_BACKEND, else numba

    def options(self) -> ScenarioOptions:
        from coop.scenario.scenarios import options_from_args

        return options_from_args(
            self.scenario,
            self.topology,
            self.seconds,
            self.control,
            self.noise,
            self.seed,
            self.geometry_error,
            self.options_json,
            self.gains,
            self.estimator,
            self.backend,
        )


# The options of a scenario after its argument, in their order on the help: (name, annotation,
# default). With the argument they are ScenarioArgs.
SCENARIO_OPTIONS: tuple[tuple[str, Any, Any], ...] = (
    ("topology", TopologyOpt, None),
    ("seconds", SecondsOpt, None),
    ("control", ControlOpt, None),
    ("noise", NoiseOpt, True),
    ("seed", SeedOpt, 0),
    ("geometry_error", GeomOpt, 0.0),
    ("gains", GainsOpt, GainSet.default),
    ("estimator", EstimatorOpt, None),
    ("backend", BackendOpt, None),
)
Command = Callable[..., None]


def scenario_options(*, process: bool = False) -> Callable[[Command], Command]:
    """A command that runs a scenario: its parameter `args: ScenarioArgs` stands for the
    scenario's argument and options (SCENARIO_OPTIONS), which typer sees in its place, and the
    command is given them as one ScenarioArgs. `process` (server, agent): the argument is
    optional and the launcher's hidden --options-json (which replaces them all) comes too."""
    scenario = inspect.Parameter(
        "scenario",
        inspect.Parameter.KEYWORD_ONLY,
        annotation=ProcessScenarioArg if process else ScenarioArg,
        default=None if process else inspect.Parameter.empty,
    )
    flags = [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=kind, default=default)
        for name, kind, default in SCENARIO_OPTIONS
    ]
    launcher = inspect.Parameter(
        "options_json", inspect.Parameter.KEYWORD_ONLY, annotation=OptionsJsonOpt, default=None
    )

    def decorate(command: Command) -> Command:
        hints = typing.get_type_hints(command, include_extras=True)
        params: list[inspect.Parameter] = []
        for p in inspect.signature(command).parameters.values():
            if p.name == "args":
                params += [scenario, *flags]
            else:
                params.append(p.replace(kind=p.KEYWORD_ONLY, annotation=hints[p.name]))
        if process:
            params.append(launcher)

        @functools.wraps(command)
        def with_args(**kwargs: Any) -> None:
            given = {name: kwargs.pop(name) for name in ("scenario", *(f.name for f in flags))}
            args = ScenarioArgs(
                given["scenario"],
                given["topology"],
                given["seconds"],
                value(given["control"]),
                given["noise"],
                given["seed"],
                given["geometry_error"],
                kwargs.pop("options_json", None),
                gains=given["gains"].value,
                estimator=value(given["estimator"]),
                backend=typing.cast("BackendName | None", value(given["backend"])),
            )
            command(args=args, **kwargs)

        del with_args.__wrapped__  # typer reads the signature below, not the command's
        with_args.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        with_args.__annotations__ = {p.name: p.annotation for p in params}
        return with_args

    return decorate
