"""Task library: the task Jacobians of Section VII, their pseudo-inverse, compatibility."""

from __future__ import annotations

import numpy as np
import pytest

from agents import tasks
from coop.core.errors import ConfigError

N, P = 4, 6
TOL = 1e-12  # exact linear algebra on small well-conditioned matrices


def test_centroid_of_identical_states_is_that_state():
    rng = np.random.default_rng(0)
    x_i = rng.normal(size=P)
    x = np.tile(x_i, N)
    assert np.allclose(tasks.centroid(N) @ x, x_i, atol=TOL)
    assert tasks.centroid(N).shape == (P, N * P)


def test_relative_of_identical_states_is_zero():
    rng = np.random.default_rng(1)
    x = np.tile(rng.normal(size=P), N)
    assert np.allclose(tasks.relative(N) @ x, 0.0, atol=TOL)


def test_relative_is_consecutive_differences():
    rng = np.random.default_rng(2)
    x = rng.normal(size=N * P)
    blocks = x.reshape(N, P)
    assert np.allclose(tasks.relative(N) @ x, (blocks[1:] - blocks[:-1]).ravel(), atol=TOL)


def test_centroid_plus_relative_is_square_and_invertible():
    J_sigma = tasks.stacked(tasks.centroid(N), tasks.relative(N))
    assert J_sigma.shape == (24, 24), "eq. (49): m = 24 for N = 4"
    assert np.linalg.matrix_rank(J_sigma) == 24, "[centroid; relative] must be invertible"
    assert np.allclose(tasks.pseudo_inverse(J_sigma) @ J_sigma, np.eye(24), atol=1e-10)


@pytest.mark.parametrize(
    "J_sigma",
    [
        tasks.centroid(N),
        tasks.relative(N),
        tasks.stacked(tasks.centroid(N), tasks.relative(N)),
        tasks.synchronization(N, P),
        tasks.rendezvous(N, P),
    ],
    ids=["centroid", "relative", "centroid+relative", "synchronization", "rendezvous"],
)
def test_pseudo_inverse_identities(J_sigma: np.ndarray):
    J_pinv = tasks.pseudo_inverse(J_sigma)
    assert np.allclose(J_sigma @ J_pinv @ J_sigma, J_sigma, atol=1e-10), "J J+ J = J"
    assert np.allclose(J_pinv @ J_sigma @ J_pinv, J_pinv, atol=1e-10), "J+ J J+ = J+"
    assert np.allclose(J_sigma @ J_pinv, np.eye(J_sigma.shape[0]), atol=1e-10), "full row rank"
    projector = J_pinv @ J_sigma
    assert np.allclose(projector, projector.T, atol=1e-10), "J+ J symmetric"


def test_synchronization_and_rendezvous():
    assert np.array_equal(tasks.synchronization(N, P), np.eye(N * P))
    assert np.array_equal(tasks.rendezvous(N, P), tasks.relative(N, P))


def test_custom_accepts_valid_and_rejects_invalid():
    valid = tasks.centroid(N)
    assert np.array_equal(tasks.custom(valid, N), valid)
    bad = {
        "2-D": np.zeros(N * P),
        "(m, 24)": np.ones((2, 7)),
        "non-finite": np.where(np.eye(P, N * P) > 0, np.nan, 0.0),
        "rank 1 < 2 rows": np.vstack([valid[:1], 2 * valid[:1]]),
        "not a numeric matrix": [["a", "b"]],
    }
    for substring, J in bad.items():
        with pytest.raises(ConfigError) as info:
            tasks.custom(J, N)
        message = str(info.value)
        assert substring in message and "\n" not in message, f"{substring!r} not in {message!r}"


def test_stacked_rejects_mismatched_columns():
    with pytest.raises(ConfigError, match="equal columns"):
        tasks.stacked(tasks.centroid(N), tasks.centroid(N + 1))


def test_relative_needs_two_robots():
    with pytest.raises(ConfigError, match="N must be an int >= 2"):
        tasks.relative(1)


def _paper_h_int_d(follower_force: float) -> np.ndarray:
    """Section VII case 2: [7.5, 0, ...] for robot 1, [f, 0, ...] for robots 2-4 [N, N m]."""
    h = np.zeros((N, P))
    h[0, 0] = 7.5
    h[1:, 0] = follower_force
    return h.ravel()


def test_compatibility_of_paper_internal_wrenches():
    tasks.check_compatibility(tasks.centroid(N), _paper_h_int_d(-2.5))


def test_compatibility_violation_names_residual():
    with pytest.raises(ConfigError) as info:
        tasks.check_compatibility(tasks.centroid(N), _paper_h_int_d(-2.0))
    message = str(info.value)
    # (7.5 - 3 * 2.0) / 4 = 0.375 N on the x component of the centroid.
    assert "0.375" in message and "\n" not in message, message
