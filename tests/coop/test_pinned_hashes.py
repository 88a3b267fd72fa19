"""The state hashes of four 3 s runs, pinned bit for bit on the platform they were made on: any
change to the controller's math, the physics, the noise or the message path that changes a
single bit of a run changes them there.

A state hash holds for one platform only (coop.results.machine: the CPU's kernels as OpenBLAS
and numpy pick them, and the wheels): elsewhere these tests skip, naming the platform, and the
runs are judged by value (tests/coop/test_reference_values.py), which holds on any machine.

When the math changes on purpose, update these hashes deliberately, in the same commit, and say
why there: on a platform of the table run `PYTHONPATH=. python -m tests.coop.reference_values
--measure NAME` and take its state_hash (the run is `coop simulate` with the options in
tests/coop/reference_values.py). To pin a new platform, add its key with the four hashes.

The runs are the paper's printed gains, the raw sensing and the numpy step (`--gains paper
--estimator none --backend numpy`), kept since the architecture change (issue 11). The hashes
made on the Intel Xeon @ 2.00 GHz of sessions 1-6 (case 1 `2188b892...`) are not in the table:
that machine's libraries and BLAS kernels were not recorded, so they cannot be keyed.
"""

import numpy as np
import pytest
from reference_values import COMMANDS, measured

from coop.core.config import Gains, NoiseConfig
from coop.results.machine import current
from coop.run.inprocess import run_inprocess
from coop.scenario.scenarios import ScenarioOptions, build_scenario

pytestmark = pytest.mark.slow

# platform key (coop.results.machine.Platform.key) -> where, and the state hash of each run
PINNED: dict[str, dict[str, object]] = {
    "877c91a9bda0": {
        "platform": "AMD EPYC (x86_64, OpenBLAS Haswell, numpy X86_V3, numpy 2.4.6, "
        "mujoco 4.2.0 (mujoco-core 4.2.0), pin 4.1.0, numba 0.68.1, llvmlite 0.50.0, "
        "python 3.11.7)",
        "hashes": {
            "case1-no-noise": "53fd3e1e7d355b4a1024fcb64e77a756dfe397343f50213aeeaa746030ec995d",
            "case2": "bb1a9eb827ada63a2667c80dbff6bb8beef4d892770a3f9acd227266a1816647",
            "case2-mixed4": "f6bec28f10985c0f43b12259b9580acae55a84b8facaf5ddb6d412f694a53348",
            "case2-ring8": "ca09993c558ad4e578204887510267f89f81de81c3ab872c05bbd6ea69e65f7a",
        },
    },
}
RUNS = ("case1-no-noise", "case2", "case2-mixed4", "case2-ring8")


@pytest.mark.parametrize("name", RUNS)
def test_the_state_hash_of_a_3_s_run_is_pinned_on_its_platform(name):
    here = current()
    pinned = PINNED.get(here.key)
    if pinned is None:
        made = "; ".join(str(p["platform"]) for p in PINNED.values())
        pytest.skip(
            f"no state hashes pinned for this platform, {here.describe()} (key {here.key}): "
            f"they were made on {made}; judged by value in test_reference_values.py"
        )
    state_hash = measured(name)["state_hash"]
    expected = pinned["hashes"][name]  # type: ignore[index]
    assert state_hash == expected, (
        f"`{COMMANDS[name]}` no longer gives the pinned state hash on {pinned['platform']}: "
        f"if the math changed on purpose, update it to {state_hash} (module docstring)"
    )


def test_a_one_ulp_change_of_one_gain_changes_the_state_hash():
    """The bitwise pin's power, shown on any machine: k_o moved by one ulp (2e-15 relative)
    gives another state hash within 50 steps; the same options twice give the same."""

    def run(k_o: float) -> str:
        opts = ScenarioOptions(
            scenario="case2", seconds=0.05, noise=NoiseConfig(), gains=Gains(k_o=k_o)
        )
        return run_inprocess(build_scenario(opts)).summary["state_hash"]

    k_o = Gains().k_o
    assert run(k_o) == run(k_o)
    assert run(float(np.nextafter(k_o, np.inf))) != run(k_o)
