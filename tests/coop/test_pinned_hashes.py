"""The state hashes of four 3 s runs, pinned: any change to the controller's math, the physics,
the noise or the message path that changes a single bit of a run changes them.

When the math changes on purpose, update these hashes deliberately, in the same commit, and say
why there (run `coop simulate <args> --json --no-record` and take its state_hash); a change that
was not meant to alter the runs must leave them as they are.

The runs are `coop simulate` in this process: the same options the command line builds, the
same in-process loop. They are the hashes of the architecture change (issue 11), kept since:
the paper's printed gains, the raw sensing and the numpy step (`--gains paper --estimator none
--backend numpy`; the defaults became K_pi = 1 I, a joint-state estimate and the compiled step
later) give them bit for bit: what came since left those runs as they were.
"""

import pytest

from coop.core.config import GAIN_SETS, NoiseConfig, validated
from coop.run.inprocess import run_inprocess
from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, build_scenario

pytestmark = pytest.mark.slow


def _cli_options(
    scenario: str, seconds: float, noise: bool = True, topology: str | None = None
) -> ScenarioOptions:
    """What `coop simulate SCENARIO --seconds S [--no-noise] [--topology T]` runs."""
    data = {
        "scenario": scenario,
        "noise": NoiseConfig(enabled=noise).model_dump(),
        "seed": 0,
        "geometry_error": 0.0,
        "seconds": seconds,
        "gains": dict(GAIN_SETS["paper"]),  # --gains paper --estimator none
        "estimator": {"kind": "none"},  # --estimator none
        "backend": "numpy",  # --backend numpy: the reference step (numba agrees to rounding)
    }
    if topology is not None:
        data["topology"] = str((TOPOLOGY_DIR / topology).resolve())
    return validated(ScenarioOptions, data, "options")


@pytest.mark.parametrize(
    ("command", "options", "state_hash"),
    [
        (
            "coop simulate case1 --no-noise --seconds 3 --gains paper --estimator none "
            "--backend numpy",
            _cli_options("case1", 3.0, noise=False),
            "2188b892d90c36f91164df2847d66edca36403cf4af9c6c73c27019bbb8ca83e",
        ),
        (
            "coop simulate case2 --seconds 3 --gains paper --estimator none --backend numpy",
            _cli_options("case2", 3.0),
            "4d3758d5b100c82b3743cd1b89f3b1e3ecef934a96900c9ddb505125f5a6be2e",
        ),
        (
            "coop simulate case2 --seconds 3 --gains paper --estimator none --backend numpy "
            "--topology topologies/mixed4.yaml",
            _cli_options("case2", 3.0, topology="mixed4.yaml"),
            "c86903a439b779bb1df7a211605fdb4e6ea90ad4793e2c324759a1d5431491e2",
        ),
        (
            "coop simulate case2 --seconds 3 --gains paper --estimator none --backend numpy "
            "--topology topologies/ring8.yaml",
            _cli_options("case2", 3.0, topology="ring8.yaml"),
            "364c005071954ca82e9b1f9924cc79b765f4b58f7bf566443d3e402508bdf52a",
        ),
    ],
    ids=["case1-no-noise", "case2", "case2-mixed4", "case2-ring8"],
)
def test_the_state_hash_of_a_3_s_run_is_pinned(command, options, state_hash):
    summary = run_inprocess(build_scenario(options)).summary
    assert summary["steps"] == 3000
    assert summary["state_hash"] == state_hash, (
        f"`{command}` no longer gives the pinned state hash: if the math changed on purpose, "
        f"update it to {summary['state_hash']} (module docstring)"
    )
