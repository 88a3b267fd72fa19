"""Layer 1 observer, eqs. (16)-(23): exactness against the matrix form, the spectrum of L~*,
and closed-loop convergence of all robots' observers on several graphs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents import tasks
from agents.observer import lambda_L, observer_error_matrix, observer_rate
from coop.core.config import Gains
from coop.scenario.topology import Topology, load_topology

TOPOLOGY_DIR = Path(__file__).resolve().parents[2] / "topologies"
P = 6
DT = 1e-3  # [s] the 1 kHz control period
X_TILDE_TARGET = 1e-6  # ||x_tilde*|| bound after the stated time
HOLD = 0.5  # [s] the bound must hold over this window after the stated time
SIGMA_TRACKING_TARGET = 1e-3  # ||sigma - sigma_d|| once the observers have converged
AMPLITUDE, OMEGA = 0.1, 1.0  # moving sigma_d: [m or rad], [rad/s]
X_SCALE = 0.2  # [m, rad] standard deviation of the random initial x; x_hat(0) = 0
PAPER = Gains()  # k_o = 10, k_sigma = 4


def _topology(name: str) -> Topology:
    return load_topology(TOPOLOGY_DIR / f"{name}.yaml")


def _task(name: str, N: int) -> np.ndarray:
    if name == "centroid":
        return tasks.centroid(N, P)
    return tasks.stacked(tasks.centroid(N, P), tasks.relative(N, P))


def _gamma(i: int, N: int) -> np.ndarray:
    """Gamma_i: (p, N p) selector of block i."""
    G = np.zeros((P, N * P))
    G[:, i * P : (i + 1) * P] = np.eye(P)
    return G


def test_observer_rate_equals_matrix_form_of_eq_17():
    rng = np.random.default_rng(3)
    topology = _topology("ring4")
    N, A = topology.n, topology.adjacency()
    J_sigma = _task("centroid+relative", N)
    J_pinv = tasks.pseudo_inverse(J_sigma)
    x = rng.normal(size=N * P)
    x_hat = rng.normal(size=(N, N * P))
    zeta_hat = rng.normal(size=(N, J_sigma.shape[0]))
    k_o, k_sigma = PAPER.k_o, PAPER.k_sigma
    x_hat_before = x_hat.copy()
    for i in range(N):
        Pi_i = _gamma(i, N).T @ _gamma(i, N)
        consensus = sum(A[i, j] * (x_hat[j] - x_hat[i]) for j in range(N))
        gamma_expected = zeta_hat[i] - k_sigma * J_sigma @ x_hat[i]
        expected = k_o * (consensus + Pi_i @ (x - x_hat[i])) + J_pinv @ gamma_expected
        neighbours = x_hat[A[i] > 0]
        rate, gamma_hat = observer_rate(
            x_hat[i],
            neighbours,
            i,
            x[i * P : (i + 1) * P],
            zeta_hat[i],
            J_sigma,
            J_pinv,
            k_o,
            k_sigma,
        )
        assert np.allclose(rate, expected, atol=1e-12), f"eq. (17) mismatch for robot {i}"
        assert np.allclose(gamma_hat, gamma_expected, atol=1e-12), f"eq. (18) mismatch, robot {i}"
    assert np.array_equal(x_hat, x_hat_before), "observer_rate must not modify its inputs"


def test_stacked_rates_equal_eq_21_with_own_state_term():
    """x_hat*_dot = -k_o L~* x_hat* + k_o Pi* (1 (x) x) + u_hat*. (The extracted (21) drops the
    Pi* (1 (x) x) term and flips the sign of Pi* x_hat*.)"""
    rng = np.random.default_rng(4)
    topology = _topology("line4")
    N = topology.n
    J_sigma = _task("centroid", N)
    J_pinv = tasks.pseudo_inverse(J_sigma)
    x = rng.normal(size=N * P)
    x_hat = rng.normal(size=(N, N * P))
    zeta_hat = rng.normal(size=(N, P))
    A = topology.adjacency()
    stacked_rate = np.concatenate(
        [
            observer_rate(
                x_hat[i],
                x_hat[A[i] > 0],
                i,
                x[i * P : (i + 1) * P],
                zeta_hat[i],
                J_sigma,
                J_pinv,
                PAPER.k_o,
                PAPER.k_sigma,
            )[0]
            for i in range(N)
        ]
    )
    L_tilde = observer_error_matrix(topology.laplacian(), P)
    Pi_star = L_tilde - np.kron(topology.laplacian(), np.eye(N * P))
    u_hat = np.concatenate(
        [J_pinv @ (zeta_hat[i] - PAPER.k_sigma * J_sigma @ x_hat[i]) for i in range(N)]
    )
    expected = -PAPER.k_o * L_tilde @ x_hat.ravel() + PAPER.k_o * Pi_star @ np.tile(x, N) + u_hat
    assert np.allclose(stacked_rate, expected, atol=1e-11)


@pytest.mark.parametrize("graph", ["ring4", "line4", "star4", "complete4", "ring8", "mixed4"])
def test_L_tilde_is_symmetric_positive_definite(graph: str):
    topology = _topology(graph)
    L_tilde = observer_error_matrix(topology.laplacian(), P)
    N = topology.n
    assert L_tilde.shape == (N * N * P, N * N * P)
    assert np.array_equal(L_tilde, L_tilde.T), "L~* symmetric for an undirected graph"
    eigenvalues = np.linalg.eigvalsh(L_tilde)
    assert eigenvalues[0] > 1e-6, f"-L~* must be Hurwitz: lambda_min = {eigenvalues[0]}"
    assert lambda_L(topology.laplacian(), P) == pytest.approx(eigenvalues[0], abs=1e-10), (
        "the per-component decomposition must give lambda_min of the full matrix"
    )


@pytest.mark.parametrize("graph, expected", [("ring4", 0.186), ("line4", 0.121)])
def test_lambda_L_matches_notes(graph: str, expected: float):
    value = lambda_L(_topology(graph).laplacian(), P)
    assert round(value, 3) == expected, f"lambda_L({graph}) = {value:.5f}, NOTES: {expected}"


@pytest.mark.parametrize("graph", ["ring4", "line4", "star4", "complete4", "ring8"])
@pytest.mark.parametrize("task", ["centroid", "centroid+relative"])
def test_closed_loop_error_dynamics_hurwitz_with_paper_gains(graph: str, task: str):
    """Agents moving as commanded, x_i_dot = Gamma_i J^+ gamma_hat_i, with exact zeta_hat: the
    error obeys x_tilde*_dot = (-k_o L~* + k_sigma B) x_tilde*, block i of B x_tilde* being
    sum_k Pi_k J^+ J (x_tilde^k - x_tilde^i). It is Hurwitz with the paper's gains although they
    violate the sufficient condition (31)."""
    topology = _topology(graph)
    N = topology.n
    J_sigma = _task(task, N)
    projector = tasks.pseudo_inverse(J_sigma) @ J_sigma
    row = np.hstack([_gamma(k, N).T @ _gamma(k, N) @ projector for k in range(N)])
    B = np.kron(np.ones((N, 1)), row) - np.kron(np.eye(N), projector)
    M = -PAPER.k_o * observer_error_matrix(topology.laplacian(), P) + PAPER.k_sigma * B
    slowest = np.linalg.eigvals(M).real.max()
    assert slowest < -0.5, f"closed-loop observer error must decay: max Re(eig) = {slowest:.3f}"


def _simulate(
    topology: Topology, J_sigma: np.ndarray, motion: str, duration: float, rng: np.random.Generator
) -> tuple[np.ndarray, float]:
    """All robots' observers with exact zeta_hat = zeta_d, explicit Euler at DT.

    motion: "static" (x held, sigma_d = sigma(x0)), "commanded" (x_i_dot = Gamma_i J^+
    gamma_hat_i, sigma_d sinusoidal), "centralized" (x_dot = J^+ (zeta_d - k_sigma J x)).
    Returns ||x_tilde*|| at every step and the final ||sigma - sigma_d||.
    """
    N, k_o, k_sigma = topology.n, PAPER.k_o, PAPER.k_sigma
    J_pinv = tasks.pseudo_inverse(J_sigma)
    neighbours = [[topology.index_of(j) for j in topology.neighbours(i)] for i in topology.ids]
    blocks = [slice(i * P, (i + 1) * P) for i in range(N)]
    x = rng.normal(scale=X_SCALE, size=N * P)
    x_hat = np.zeros((N, N * P))
    sigma_0 = J_sigma @ x
    steps = int(round(duration / DT))
    t = DT * np.arange(steps)[:, None]
    phase = np.linspace(0.0, np.pi, J_sigma.shape[0])[None, :]
    if motion == "static":
        sigma_d = np.broadcast_to(sigma_0, (steps, sigma_0.size))
        zeta_d = k_sigma * sigma_d
    else:
        sigma_d = sigma_0 + AMPLITUDE * np.sin(OMEGA * t + phase)
        zeta_d = AMPLITUDE * OMEGA * np.cos(OMEGA * t + phase) + k_sigma * sigma_d
    errors = np.empty(steps)
    rates = np.empty_like(x_hat)
    x_dot = np.zeros_like(x)
    for k in range(steps):
        for i in range(N):
            rates[i], gamma_hat = observer_rate(
                x_hat[i],
                x_hat[neighbours[i]],
                i,
                x[blocks[i]],
                zeta_d[k],
                J_sigma,
                J_pinv,
                k_o,
                k_sigma,
            )
            if motion == "commanded":
                x_dot[blocks[i]] = J_pinv[blocks[i]] @ gamma_hat
        if motion == "centralized":
            x_dot = J_pinv @ (zeta_d[k] - k_sigma * (J_sigma @ x))
        errors[k] = np.linalg.norm(x - x_hat)
        x_hat += DT * rates
        x += DT * x_dot
    sigma_d = (
        sigma_d[-1]
        if motion == "static"
        else sigma_0 + AMPLITUDE * np.sin(OMEGA * steps * DT + phase[0])
    )
    return errors, float(np.linalg.norm(J_sigma @ x - sigma_d))


# Stated times [s] to reach ||x_tilde*|| < 1e-6 from x_hat = 0, ||x_tilde*(0)|| = 1.7 (seed 0).
# Measured: 2.44, 10.06, 7.22, 4.93, 2.44. The centroid task is slowest: its null-space directions
# are corrected by consensus alone, at the rate k_o lambda_L.
CONVERGENCE_CASES = [
    ("ring4", "centroid+relative", "static", 3.0),
    ("line4", "centroid", "static", 11.0),
    ("ring4", "centroid", "commanded", 8.0),
    ("line4", "centroid+relative", "commanded", 6.0),
    ("ring4", "centroid+relative", "centralized", 3.0),
]


@pytest.mark.parametrize("graph, task, motion, stated_time", CONVERGENCE_CASES)
def test_observers_converge(graph: str, task: str, motion: str, stated_time: float):
    topology = _topology(graph)
    J_sigma = _task(task, topology.n)
    errors, sigma_error = _simulate(
        topology, J_sigma, motion, stated_time + HOLD, np.random.default_rng(0)
    )
    after = errors[int(round(stated_time / DT)) :]
    assert after.max() < X_TILDE_TARGET, (
        f"||x_tilde*|| = {after.max():.2e} after {stated_time} s, must be < {X_TILDE_TARGET}"
    )
    if motion != "static":
        assert sigma_error < SIGMA_TRACKING_TARGET, (
            f"||sigma - sigma_d|| = {sigma_error:.2e} must be < {SIGMA_TRACKING_TARGET}"
        )
