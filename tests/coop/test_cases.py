"""The paper's two case studies, run in process: convergence with stated thresholds, the squeeze
of pure kinematic control, bounded noisy runs, and exact determinism.

Why K_pi = 1 I here and not the paper's 150 I: with the parameters 15 % off, the paper's
adaptation gain is too slow to reach 1e-3 in the scenario's 20 s / 25 s (measured with the
paper's gains, noise off: case 2 observer error 5.1e-2, task error 1.9e-2, internal-force error
0.49 N at 20 s; with exact parameters the same run reaches 5.9e-4, 2.2e-4 and 0.06 N by 10 s).
The threshold is kept; the one gain that limits it is changed, and README says so.
"""

from functools import cache

import numpy as np
import pytest

from coop.core.config import Gains, NoiseConfig
from coop.run.inprocess import run_inprocess
from coop.scenario.scenarios import ScenarioOptions, build_scenario

FAST_ADAPTATION = Gains(k_pi=1.0)
NOISE_OFF = NoiseConfig(enabled=False)


@cache
def _run(
    scenario: str,
    seconds: float,
    noise: bool = False,
    geometry_error: float = 0.0,
    gains: Gains = FAST_ADAPTATION,
    seed: int = 0,
):
    opts = ScenarioOptions(
        scenario=scenario,
        seconds=seconds,
        noise=NoiseConfig(enabled=noise),
        geometry_error=geometry_error,
        gains=gains,
        seed=seed,
    )
    return run_inprocess(build_scenario(opts))


@pytest.mark.slow
def test_case2_interaction_converges_noise_off():
    s = _run("case2", 20.0).summary
    assert s["control"] == "interaction" and s["n_agents"] == 4
    assert s["observer_error_final"] < 1e-3, s["observer_error_final"]
    assert s["task_error_final"] < 1e-3, s["task_error_final"]
    assert s["internal_force_error_final"] < 0.1, s["internal_force_error_final"]  # [N]
    for key in ("observer_settle_s", "task_settle_s", "force_settle_s"):
        assert s[key] is not None and s[key] < 20.0, (key, s[key])


@pytest.mark.slow
def test_case2_holds_every_robot_at_its_desired_internal_wrench():
    result = _run("case2", 20.0)
    m = result.metrics
    sc = m.scenario
    last = slice(m.count - 1000, m.count)  # the last second
    error = np.abs(m.h_int_true[last] - sc.h_int_d[None]).max()
    assert error < 0.1, f"max |h_int_i - h_int_d_i| over the last second = {error:.3f} N"
    np.testing.assert_allclose(sc.h_int_d[:, 0], [7.5, -2.5, -2.5, -2.5])
    # The estimate agrees with the truth (eq. 38, momentum observer).
    assert result.summary["internal_force_estimation_error_final"] < 0.05


@pytest.mark.slow
def test_case2_kappa_rises_in_the_transient_and_decays():
    m = _run("case2", 20.0).metrics
    kappa_max = m.kappa[: m.count].max(axis=1)
    early = kappa_max[: int(2.0 / m.scenario.options.dt)].max()
    late = kappa_max[-1000:].max()
    assert early > 1.0 and late < 0.05 * early, (early, late)


@pytest.mark.slow
def test_the_adaptation_works_off_the_gravity_mismatch():
    """With K_pi = 1 I the gravity torque the adaptation gets wrong, ||Y_g(q)(pi_hat - pi)||,
    falls at least 10x over case 2 (noise off) on every robot; ||pi_hat - pi|| / ||pi|| does
    not show it (it stays near its 0.15: the heavy base bodies and the unidentifiable
    directions dominate it). Nor does its part on the identifiable directions (0.137 -> 0.137
    on robot 1): case 2's motion excites few of them, and the law corrects only what the
    motion shows (no persistent excitation), the gravity torque first."""
    s = _run("case2", 20.0).summary
    m = _run("case2", 20.0).metrics
    g = m.gravity_mismatch[: m.count]
    last = g[-1000:].max(axis=0)  # per robot, the last second
    assert np.all(last < g[0] / 10), (g[0], last)
    assert s["gravity_mismatch_final"] < s["gravity_mismatch_initial"] / 10, s
    assert 0.0 < s["pi_error_identifiable_final"] < 0.5, s["pi_error_identifiable_final"]


@pytest.mark.slow
def test_case1_pick_and_place_converges_noise_off():
    s = _run("case1", 25.0).summary
    assert s["control"] == "kinematic" and s["n_agents"] == 4
    assert s["observer_error_final"] < 1e-3, s["observer_error_final"]
    assert s["task_error_final"] < 1e-3, s["task_error_final"]


@pytest.mark.slow
def test_case1_box_ends_at_the_place_position():
    """The box is carried 3 m along x and set down on the place table: its final true position
    is the pick position + (3, 0, 0) within 1 cm, and the tools' centroid follows sigma_d."""
    result = _run("case1", 25.0)
    m = result.metrics
    assert m.task_error[m.count - 1] < 1e-3
    box = build_scenario(ScenarioOptions(scenario="case1")).layout.box
    place = np.asarray(box.center) + np.array([3.0, 0.0, 0.0])
    assert np.linalg.norm(m.box_pos_last - place) < 0.01, (m.box_pos_last, place)


@pytest.mark.slow
def test_kinematic_control_with_a_geometry_error_squeezes_the_box():
    """A 0.01 m error in the box size planned into the relative variables, under pure kinematic
    control, adds at least 100 N of internal force on robot 1 along x while the box is carried
    (robot 1 holds the -x face and pulls outward: the sign is negative, as in the paper's
    Fig. 7)."""
    exact = _run("case1", 25.0).summary["internal_force_carry_mean"]
    wrong = _run("case1", 15.0, geometry_error=0.01).summary["internal_force_carry_mean"]
    added = wrong[0][0] - exact[0][0]
    assert added < -100.0, f"robot 1 x force: {wrong[0][0]:.0f} N vs {exact[0][0]:.0f} N exact"


@pytest.mark.slow
@pytest.mark.parametrize("scenario,seconds", [("case2", 20.0), ("case1", 25.0)])
def test_paper_noise_keeps_the_runs_bounded(scenario, seconds):
    s = _run(scenario, seconds, noise=True).summary
    for key, bound in NOISY_BOUND[scenario].items():
        assert np.isfinite(s[key]) and s[key] < bound, (key, s[key], bound)


# Bands measured with the paper's noise (sd 0.02 on q and q_dot, 0.2 on wrenches), seed 0,
# K_pi = 1 I: case2 observer 1.3e-2, task 1.3e-3, task rate 4.2e-2, internal-force error 76 N;
# case1 observer 4.4e-2, task 4.1e-2, task rate 0.13. Bounds: about 3x (README quotes these).
NOISY_BOUND = {
    "case2": {
        "observer_error_final": 0.05,
        "task_error_final": 0.01,
        "task_rate_error_final": 0.15,
        "internal_force_error_final": 250.0,
    },
    "case1": {"observer_error_final": 0.15, "task_error_final": 0.15, "task_rate_error_final": 0.4},
}


@pytest.mark.slow
def test_same_seed_same_run_exactly():
    a = _run("case2", 0.3, noise=True, seed=3).summary
    b = build_scenario(
        ScenarioOptions(scenario="case2", seconds=0.3, seed=3, gains=FAST_ADAPTATION)
    )
    b = run_inprocess(b).summary
    assert a["state_hash"] == b["state_hash"]
    c = _run("case2", 0.3, noise=True, seed=4).summary
    assert c["state_hash"] != a["state_hash"]
