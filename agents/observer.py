"""Layer 1: distributed estimate of the whole state x, eqs. (16)-(18), (21)-(23).

Robot i keeps x_hat^i in R^{Np}, its estimate of every robot's x_j, and integrates

    x_hat^i_dot = k_o (sum_j a_ij (x_hat^j - x_hat^i) + Pi_i (x - x_hat^i)) + J_sigma^+ gamma_hat_i
    gamma_hat_i = zeta_hat_i - k_sigma J_sigma x_hat^i

with k_sigma (not k_o) in gamma_hat, as Table I and the proof use (docs/NOTES.md).
Pi_i (x - x_hat^i) only involves robot i's own x_i (Remark 4.2), so it is applied to block i by
slicing.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def observer_rate(
    x_hat_i: FloatArray,
    neighbour_x_hat: FloatArray,
    index_i: int,
    x_i: FloatArray,
    zeta_hat_i: FloatArray,
    J_sigma: FloatArray,
    J_sigma_pinv: FloatArray,
    k_o: float,
    k_sigma: float,
) -> tuple[FloatArray, FloatArray]:
    """Right-hand side of eq. (17) for robot i, and its gamma_hat_i of eq. (18).

    Args:
        x_hat_i: (N p,) robot i's estimate of the stacked state x.
        neighbour_x_hat: (n_neighbours, N p) the neighbours' estimates x_hat^j (a_ij = 1).
        index_i: 0-based position of robot i in the stacking order of x.
        x_i: (p,) robot i's own state (end-effector position [m] and ZYX Euler angles [rad]).
        zeta_hat_i: (m,) robot i's estimate of zeta_d (layer 0).
        J_sigma: (m, N p) constant task Jacobian.
        J_sigma_pinv: (N p, m) its Moore-Penrose pseudo-inverse.
        k_o: observer gain [1/s].
        k_sigma: task gain [1/s].

    Returns:
        (x_hat_dot_i, gamma_hat_i): (N p,) the estimate's rate [units of x per second] and (m,)
        the estimated task-space reference velocity gamma_hat_i [units of sigma per second].
    """
    return observer_rate_from_sum(
        x_hat_i,
        neighbour_x_hat.sum(axis=0),
        neighbour_x_hat.shape[0],
        index_i,
        x_i,
        zeta_hat_i,
        J_sigma,
        J_sigma_pinv,
        k_o,
        k_sigma,
    )


def observer_rate_from_sum(
    x_hat_i: FloatArray,
    neighbour_x_hat_sum: FloatArray,
    n_neighbours: int,
    index_i: int,
    x_i: FloatArray,
    zeta_hat_i: FloatArray,
    J_sigma: FloatArray,
    J_sigma_pinv: FloatArray,
    k_o: float,
    k_sigma: float,
) -> tuple[FloatArray, FloatArray]:
    """observer_rate given only sum_j x_hat^j ((N p,)) and the number of neighbours: all that
    eq. (17) needs of them (the per-step form)."""
    p = x_i.shape[0]
    start = index_i * p
    # sum_j (x_hat^j - x_hat^i) + Pi_i (x - x_hat^i), without forming Pi_i.
    innovation = neighbour_x_hat_sum - n_neighbours * x_hat_i
    innovation[start : start + p] += x_i - x_hat_i[start : start + p]
    gamma_hat_i = zeta_hat_i - k_sigma * J_sigma.dot(x_hat_i)
    x_hat_dot_i = J_sigma_pinv.dot(gamma_hat_i)
    x_hat_dot_i += k_o * innovation
    return x_hat_dot_i, gamma_hat_i


def observer_error_matrix(laplacian: FloatArray, p: int) -> FloatArray:
    """L~* = L (x) I_{Np} + Pi* of eq. (23); -k_o L~* is the error dynamics of the observers.

    Args:
        laplacian: (N, N) graph Laplacian L = D - A.
        p: size of one robot's state x_i.

    Returns:
        (N^2 p, N^2 p) symmetric matrix, Pi* = blkdiag(Pi_1, ..., Pi_N).
    """
    n_agents = laplacian.shape[0]
    n_state = n_agents * p
    matrix = cast(FloatArray, np.kron(laplacian, np.eye(n_state)))  # float64 (numpy's stub: any)
    # Pi_i selects block i of robot i's estimate: rows i * Np + i * p ... + p.
    own = (np.arange(n_agents)[:, None] * (n_state + p) + np.arange(p)[None, :]).ravel()
    matrix[own, own] += 1.0
    return matrix


def lambda_L(laplacian: FloatArray, p: int) -> float:
    """lambda_L = lambda_min(L~*), eqs. (23), (32).

    For the state component of robot j, L~* acts on the N estimators as L + e_j e_j^T (every
    estimator sees L, only robot j sees its own x_j). So lambda_L = min_j lambda_min(L + e_j e_j^T),
    independent of p, computed with N eigvalsh calls of size N instead of one of size N^2 p. The
    tests check it against eigvalsh(observer_error_matrix(L, p)).

    Args:
        laplacian: (N, N) graph Laplacian.
        p: size of one robot's state x_i (kept for symmetry with observer_error_matrix).

    Returns:
        The smallest eigenvalue of L~*; > 0 for a connected undirected graph.
    """
    if p < 1:
        raise ValueError(f"p must be a positive int, got {p}")
    n_agents = laplacian.shape[0]
    smallest = np.inf
    for j in range(n_agents):
        grounded = np.array(laplacian, dtype=float)
        grounded[j, j] += 1.0
        smallest = min(smallest, float(np.linalg.eigvalsh(grounded)[0]))
    return smallest
