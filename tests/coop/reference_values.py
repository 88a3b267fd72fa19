"""Reference values of six 3 s runs, pinned by value with tolerances measured across platforms.

Bit for bit, a run is the same only on one platform (coop.results.machine): on another CPU or
with other wheels the rounding differs, and these runs amplify it (measured on an AMD EPYC,
OPENBLAS_CORETYPE Haswell against Sandybridge and Prescott, and mujoco 4.2.0 against 4.0.1:
the records agree to 1e-13..1e-9 of each field's range for the first 0.1 s, to 1e-4..1 after
0.25-1.5 s, and the 3 s summary figures to 1e-6..1e-1: the switching in the loop, the
saturated torques and MuJoCo's constraint solver turn a rounding difference into a different
trajectory within a second). So each run is pinned by
- its trajectory over the first TRAJECTORY_STEPS steps (the record's fields at STEPS), where
  rounding is still rounding, to TRAJECTORY_MARGIN x the largest deviation measured between
  the simulated platforms (at least TRAJECTORY_FLOOR), each field relative to its range;
- the figures of its 3 s summary, each to FIGURE_MARGIN x its measured spread (at least
  FIGURE_FLOOR); a figure whose tolerance would exceed FIGURE_LIMIT is not pinned (listed
  with its spread: on another platform it is another number).

The platforms are simulated on the machine that writes the table: this process's BLAS kernels
and then each of ALTERNATIVE_CORES (x86-64 kernels every x86-64 CPU runs; other core names are
ignored by OpenBLAS elsewhere), plus any extra library directories given with --with (another
MuJoCo wheel installed with `pip install --no-deps --target DIR mujoco==4.0.1
mujoco-core==4.0.1`).

Write the table anew (deliberately, when the math changes on purpose, in the same commit):

    PYTHONPATH=. python -m tests.coop.reference_values --write [--with DIR ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
TABLE = Path(__file__).with_name("reference_values.json")
SECONDS = 3.0  # [s] each run
TRAJECTORY_STEPS = 100  # the pinned trajectory: steps 0..99 (0.1 s)
STEPS = (9, 49, 99)  # the rows of the record kept in the table
TRAJECTORY_FIELDS = ("q", "q_dot", "tau", "x_hat", "zeta_hat", "h_int_hat", "h_int_true", "box")
TRAJECTORY_MARGIN = 100.0
TRAJECTORY_FLOOR = 1e-11
FIGURE_MARGIN = 10.0
FIGURE_FLOOR = 1e-9
FIGURE_LIMIT = 0.2
ALTERNATIVE_CORES = ("Sandybridge", "Prescott")
# the summary figures a run is judged by (timings and message counts are not the math's)
FIGURES = (
    "observer_error_final",
    "observer_error_rms",
    "reference_error_final",
    "task_error_final",
    "task_error_rms",
    "task_rate_error_final",
    "internal_force_error_final",
    "internal_force_error_rms",
    "internal_force_estimation_error_final",
    "internal_force_peak",
    "kappa_peak",
    "kappa_final",
    "pi_error_max",
    "pi_error_identifiable_final",
    "gravity_mismatch_initial",
    "gravity_mismatch_final",
    "torque_saturations",
)


def _options(name: str) -> Any:
    """The ScenarioOptions of run `name`: the four runs of the pinned hashes (`coop simulate ...
    --gains paper --estimator none --backend numpy`) and two with every default (the compiled
    step, the joint-state estimate, K_pi = 1)."""
    from coop.core.config import GAIN_SETS, NoiseConfig, validated
    from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions

    paper = {
        "gains": dict(GAIN_SETS["paper"]),
        "estimator": {"kind": "none"},
        "backend": "numpy",
    }
    table: dict[str, dict[str, Any]] = {
        "case1-no-noise": {"scenario": "case1", "noise": NoiseConfig(enabled=False).model_dump()}
        | paper,
        "case2": {"scenario": "case2"} | paper,
        "case2-mixed4": {"scenario": "case2", "topology": "mixed4.yaml"} | paper,
        "case2-ring8": {"scenario": "case2", "topology": "ring8.yaml"} | paper,
        "case1-defaults": {"scenario": "case1"},
        "case2-defaults": {"scenario": "case2"},
    }
    data = dict(table[name], seconds=SECONDS, seed=0)
    if "topology" in data:
        data["topology"] = str((TOPOLOGY_DIR / data["topology"]).resolve())
    return validated(ScenarioOptions, data, "options")


NAMES = (
    "case1-no-noise",
    "case2",
    "case2-mixed4",
    "case2-ring8",
    "case1-defaults",
    "case2-defaults",
)
COMMANDS = {
    "case1-no-noise": "coop simulate case1 --no-noise --seconds 3 --gains paper --estimator none "
    "--backend numpy",
    "case2": "coop simulate case2 --seconds 3 --gains paper --estimator none --backend numpy",
    "case2-mixed4": "coop simulate case2 --seconds 3 --gains paper --estimator none --backend "
    "numpy --topology topologies/mixed4.yaml",
    "case2-ring8": "coop simulate case2 --seconds 3 --gains paper --estimator none --backend "
    "numpy --topology topologies/ring8.yaml",
    "case1-defaults": "coop simulate case1 --seconds 3",
    "case2-defaults": "coop simulate case2 --seconds 3",
}


def _kept(name: str) -> bool:
    return name.partition("/")[0] in TRAJECTORY_FIELDS or name.startswith("box_")


def measure(name: str) -> dict[str, Any]:
    """Run `name` in this process: {"state_hash", "figures", "trajectory": {field: rows at
    STEPS as nested lists}}."""
    from coop.results import machine
    from coop.results.record import RECORD_FILE, StepRecorder, read_record
    from coop.run.inprocess import run_inprocess
    from coop.scenario.scenarios import build_scenario

    scenario = build_scenario(_options(name))
    with tempfile.TemporaryDirectory(prefix="coop-ref-") as tmp:
        with StepRecorder(Path(tmp) / RECORD_FILE) as recorder:
            summary = run_inprocess(scenario, recorder=recorder).summary
        arrays = read_record(Path(tmp) / RECORD_FILE).arrays
    return {
        "platform": machine.current().describe(),
        "state_hash": summary["state_hash"],
        "figures": {f: summary[f] for f in FIGURES},
        "trajectory": {k: a[list(STEPS)].tolist() for k, a in arrays.items() if _kept(k)},
    }


@cache
def measured(name: str) -> dict[str, Any]:
    """measure(name), once per test session (the pinned-hash and the reference tests share
    the runs)."""
    return measure(name)


def measure_elsewhere(name: str, env: dict[str, str]) -> dict[str, Any]:
    """measure(name) in a fresh interpreter with `env` added to the environment (a simulated
    platform: other BLAS kernels, other wheels first on PYTHONPATH)."""
    full = {**os.environ, **env}
    full["PYTHONPATH"] = os.pathsep.join(
        p for p in (env.get("PYTHONPATH"), str(ROOT), os.environ.get("PYTHONPATH")) if p
    )
    proc = subprocess.run(
        [sys.executable, "-m", "tests.coop.reference_values", "--measure", name],
        cwd=ROOT,
        env=full,
        capture_output=True,
        text=True,
        timeout=900,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"measure {name} with {env} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def arrays_of(trajectory: dict[str, Any]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, dtype=np.float64) for k, v in trajectory.items()}


def trajectory_deviation(reference: dict[str, Any], measured: dict[str, Any]) -> Any:
    """coop.run.replay.deviation of a measured trajectory from the reference's (tolerance:
    the reference's)."""
    from coop.run.replay import deviation

    return deviation(
        arrays_of(reference["trajectory"]),
        arrays_of(measured["trajectory"]),
        reference["trajectory_tolerance"],
    )


def figure_deviations(reference: dict[str, Any], measured: dict[str, Any]) -> dict[str, float]:
    """For each pinned figure: |measured - reference| / |reference| (absolute where it is 0)."""
    out = {}
    for name, pin in reference["figures"].items():
        value, got = pin["value"], measured["figures"][name]
        if value is None or got is None:
            out[name] = 0.0 if value == got else float("inf")
            continue
        out[name] = abs(got - value) / (abs(value) if value != 0 else 1.0)
    return out


def check(reference: dict[str, Any], measured: dict[str, Any]) -> list[str]:
    """What of `measured` lies outside the reference's tolerances, one line each (none: it
    passes)."""
    problems = []
    d = trajectory_deviation(reference, measured)
    if not d.within:
        problems.append(
            f"trajectory: {d.first_beyond_field} deviates by more than {d.tolerance:.1e} at "
            f"step {STEPS[d.first_beyond]} (largest {d.largest:.1e}, {d.field})"
        )
    for name, dev in figure_deviations(reference, measured).items():
        pin = reference["figures"][name]
        if not dev <= pin["tolerance"]:
            problems.append(
                f"{name}: {measured['figures'][name]!r} against {pin['value']!r} "
                f"(relative {dev:.1e} > {pin['tolerance']:.1e})"
            )
    return problems


def alternative_platforms(extra: list[str]) -> dict[str, dict[str, str]]:
    """The simulated platforms: other OpenBLAS kernels, and each --with library directory."""
    from coop.results.machine import current

    here = current().blas_core
    out = {f"OpenBLAS {c}": {"OPENBLAS_CORETYPE": c} for c in ALTERNATIVE_CORES if c != here}
    for path in extra:
        out[f"libraries from {path}"] = {"PYTHONPATH": str(Path(path).resolve())}
    return out


def write(extra: list[str]) -> None:
    from coop.results.machine import current

    platforms = alternative_platforms(extra)
    described: dict[str, str] = {}
    scenarios = {}
    for name in NAMES:
        base = measure_elsewhere(name, {})
        others = {label: measure_elsewhere(name, env) for label, env in platforms.items()}
        described |= {label: o["platform"] for label, o in others.items()}
        ref = {"trajectory": base["trajectory"], "trajectory_tolerance": 0.0}
        spread_t = max(trajectory_deviation(ref, o).largest for o in others.values())
        figures, unpinned = {}, {}
        for f in FIGURES:
            v = base["figures"][f]
            spread = max(
                figure_deviations({"figures": {f: {"value": v}}}, o)[f] for o in others.values()
            )
            tol = max(FIGURE_MARGIN * spread, FIGURE_FLOOR)
            if tol > FIGURE_LIMIT:
                unpinned[f] = {"value": v, "spread": spread}
            else:
                figures[f] = {"value": v, "tolerance": tol, "spread": spread}
        scenarios[name] = {
            "command": COMMANDS[name],
            "state_hash_here": base["state_hash"],
            "state_hashes_simulated": {k: o["state_hash"] for k, o in others.items()},
            "trajectory_spread": spread_t,
            "trajectory_tolerance": max(TRAJECTORY_MARGIN * spread_t, TRAJECTORY_FLOOR),
            "figures": figures,
            "figures_not_pinned": unpinned,
            "trajectory": base["trajectory"],
        }
        print(f"{name}: trajectory spread {spread_t:.1e}, {len(figures)} figures pinned")
    table = {
        "made_on": current().describe(),
        "simulated_platforms": {
            label: {"environment": env, "platform": described[label]}
            for label, env in platforms.items()
        },
        "seconds": SECONDS,
        "steps": list(STEPS),
        "scenarios": scenarios,
    }
    # indented, but each trajectory field on one line (a diff shows which field moved)
    rows = {}
    for entry in scenarios.values():
        for f, values in entry["trajectory"].items():
            token = f"@{len(rows)}@"
            rows[json.dumps(token)] = json.dumps(values)
            entry["trajectory"][f] = token
    text = json.dumps(table, indent=1)
    for token, values in rows.items():
        text = text.replace(token, values, 1)
    TABLE.write_text(text + "\n")


def load() -> dict[str, Any]:
    return json.loads(TABLE.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write", action="store_true", help="measure and write the table")
    parser.add_argument("--with", dest="extra", action="append", default=[], metavar="DIR")
    parser.add_argument("--measure", metavar="NAME", help="print one run's values as JSON")
    args = parser.parse_args()
    if args.measure:
        print(json.dumps(measure(args.measure)))
    elif args.write:
        write(args.extra)
    else:
        parser.print_help()


if __name__ == "__main__":
    main()
