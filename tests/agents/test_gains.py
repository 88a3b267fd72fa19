"""Gain conditions (31), (42): values on the paper's setup, and the Sylvester bounds checked
against the proof's quadratic-form matrix."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agents.gains import GainReport, gain_report
from coop.core.config import Gains
from coop.core.errors import ConfigError
from coop.scenario.topology import load_topology

TOPOLOGY_DIR = Path(__file__).resolve().parents[2] / "topologies"
ALPHA = 2.0  # an assumed bound on ||J_i|| for the tests
N_JOINTS = 8  # per robot: 2 base + 6 arm joints (the paper's robots)
REL = 1e-6  # relative step around a bound


def _ring4() -> np.ndarray:
    return load_topology(TOPOLOGY_DIR / "ring4.yaml").laplacian()


def _friction(value: float = 0.0) -> np.ndarray:
    return np.full(4 * N_JOINTS, value)


def _proof_matrix(report: GainReport, k_f: float) -> np.ndarray:
    """The 3 x 3 matrix of the Appendix, eq. (68)."""
    N = report.n_agents
    c = report.observer_margin
    return np.array(
        [
            [report.lambda_1, -report.alpha * math.sqrt(N) / 2, 0.0],
            [-report.alpha * math.sqrt(N) / 2, c, -math.sqrt(N) / 2],
            [0.0, -math.sqrt(N) / 2, k_f],
        ]
    )


def test_paper_gains_on_ring4_do_not_meet_31():
    report = gain_report(Gains(), _ring4(), ALPHA, _friction())
    assert report.lambda_L == pytest.approx(0.18639, abs=1e-5)
    assert report.k_sigma_max == pytest.approx(0.0582, abs=1e-4), "k_o lambda_L / (2 N^2)"
    assert not report.cond31_k_sigma_met
    assert math.isinf(report.k_q_min) and not report.cond31_k_q_met
    assert math.isinf(report.k_f_min) and not report.cond42_k_f_met
    lines = report.warnings()
    assert len(lines) == 3 and all("\n" not in line for line in lines)
    assert lines[0].startswith("condition (31) not met: k_sigma = 4 >= k_o lambda_L / (2 N^2) = ")
    assert "0.0582" in lines[0] and "sufficient, not necessary" in lines[0]


def test_small_k_sigma_and_large_k_q_meet_all():
    gains = Gains(k_sigma=0.001, k_q=1e4, k_f=10.0)
    report = gain_report(gains, _ring4(), ALPHA, _friction(0.5))
    assert report.cond31_k_sigma_met and report.cond31_k_q_met and report.cond42_k_f_met
    assert report.warnings() == []
    assert report.lambda_1 == pytest.approx(1e4 + 0.5), "lambda_min(F + k_q I)"
    assert np.all(np.linalg.eigvalsh(_proof_matrix(report, gains.k_f)) > 0)


def test_k_q_min_is_the_sylvester_bound():
    """lambda_1 c > N alpha^2 / 4 is the 2 x 2 leading minor of the proof matrix."""
    report = gain_report(Gains(k_sigma=0.01), _ring4(), ALPHA, _friction())
    N, c = report.n_agents, report.observer_margin
    assert report.k_q_min == pytest.approx(N * ALPHA**2 / (4 * c))
    for scale, positive in ((1 + REL, True), (1 - REL, False)):
        minor = report.k_q_min * scale * c - N * ALPHA**2 / 4
        assert (minor > 0) == positive


def test_k_f_min_makes_the_proof_matrix_positive_definite():
    report = gain_report(Gains(k_sigma=0.01, k_q=100.0), _ring4(), ALPHA, _friction(0.2))
    assert math.isfinite(report.k_f_min)
    above = np.linalg.eigvalsh(_proof_matrix(report, report.k_f_min * (1 + REL)))
    below = np.linalg.eigvalsh(_proof_matrix(report, report.k_f_min * (1 - REL)))
    assert above.min() > 0, "k_f just above k_f_min: matrix (68) positive definite"
    assert below.min() < 0, "k_f just below k_f_min: not positive definite"
    # The printed (42) bound differs (it drops factors N); it is reported for comparison.
    assert report.k_f_min_eq42 != pytest.approx(report.k_f_min)


def test_unmet_conditions_never_raise_but_bad_inputs_do():
    report = gain_report(Gains(k_q=1.0), _ring4(), ALPHA, _friction())
    assert isinstance(report.warnings(), list)
    with pytest.raises(ConfigError, match="alpha"):
        gain_report(Gains(), _ring4(), -1.0, _friction())
    with pytest.raises(ConfigError, match="friction_diag"):
        gain_report(Gains(), _ring4(), ALPHA, _friction(-1.0))
