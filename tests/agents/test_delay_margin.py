"""Layer 0's predicted delay margin (agents/delay_margin.py): against closed forms (no delay: one
2 x 2 block per eigenvalue of L + B; two leaders: a crossing condition solved by hand), against
the transition's own eigenvalues, and against the closed loop of agents/reference.py's step
functions with each neighbour's state d steps old."""

from __future__ import annotations

import cmath
import math
from pathlib import Path

import numpy as np
import pytest

from agents.delay_margin import (
    DELAY_BOUND,
    prediction_horizon_limit,
    robot_loop,
    spectral_radius,
    transition_matrix,
    unstable_roots,
)
from agents.gains import reference_delay_margin
from agents.prediction import predicted_reference
from agents.reference import ReferenceState, reference_input, reference_step
from coop.core.config import Gains
from coop.core.errors import ConfigError
from coop.scenario.topology import load_topology

TOPOLOGY_DIR = Path(__file__).resolve().parents[2] / "topologies"
DT = 1e-3  # [s]
LINEAR = Gains(reference_law="linear")
DAMPED = Gains(reference_law="damped")
# k_d = 30 with k_p = 1000: a margin of 38 steps on ring4, close enough to simulate across.
SHORT_MARGIN = Gains(reference_law="linear", k_p=1000.0, k_d=30.0)
GRAPHS = ("ring4", "mixed4", "ring8", "line4", "star4", "complete4")


def _graph(name: str) -> tuple[np.ndarray, np.ndarray]:
    topology = load_topology(TOPOLOGY_DIR / f"{name}.yaml")
    return topology.laplacian(), topology.leader_mask()


def _eigenvalues(matrix: np.ndarray) -> np.ndarray:
    return np.abs(np.linalg.eigvals(matrix))


@pytest.mark.parametrize("name", GRAPHS)
def test_without_delay_each_mode_of_L_plus_B_is_a_2x2_block(name):
    """d = 0: X(k+1) = (I (x) F - (L + B) (x) g h^T) X(k) decouples along the eigenvectors of
    L + B: for each eigenvalue mu the block [[1, dt], [-dt k_p mu, 1 - dt k_d mu]], whose roots
    solve z^2 - (2 - dt k_d mu) z + 1 - dt k_d mu + dt^2 k_p mu = 0 (linear law), and
    1 - dt k_d mu for the damping alone (damped law)."""
    L, b = _graph(name)
    mus = np.linalg.eigvalsh(L + np.diag(b.astype(float)))
    k_p, k_d = LINEAR.k_p, LINEAR.k_d
    blocks = [
        np.roots([1.0, -(2.0 - DT * k_d * mu), 1.0 - DT * k_d * mu + DT**2 * k_p * mu])
        for mu in mus
    ]
    expected = max(float(np.abs(r).max()) for r in blocks)
    got = spectral_radius(transition_matrix(L, b, robot_loop(LINEAR, DT), 0))
    assert got == pytest.approx(expected, rel=1e-12, abs=0.0)
    damping = max(abs(1.0 - DT * DAMPED.k_d * mu) for mu in mus)
    got = spectral_radius(transition_matrix(L, b, robot_loop(DAMPED, DT), 0))
    assert got == pytest.approx(damping, rel=1e-12, abs=0.0)


def _two_leaders_crossing(k_p: float, k_d: float, dt: float) -> float:
    """The smallest delay [steps] at which a root reaches the unit circle for two linked robots
    that both know zeta_d (D = 2 I, A's eigenvalues a = +-1), solved by hand.

    Each mode obeys p + c (2 - a lambda^-d) = 0, p = (lambda - 1)^2, c = alpha + beta (lambda - 1),
    alpha = dt^2 k_p, beta = dt k_d. On the circle |p + 2c| = |a c|; with w = lambda - 1 and
    q = |w|^2 = 2 - 2 cos(theta) (Re w = -q/2, Re w^2 = q^2/2 - q, Re w^2 conj(w) = -q^2/2):
        q^2 (1 - 2 beta + 2 alpha) + q (3 beta^2 - 4 alpha - 3 alpha beta) + 3 alpha^2 = 0,
    and there lambda^d = a c / (p + 2c) gives d = arg(a c / (p + 2c)) / theta (mod 2 pi / theta).
    """
    alpha, beta = dt**2 * k_p, dt * k_d
    qs = np.roots(
        [1 - 2 * beta + 2 * alpha, 3 * beta**2 - 4 * alpha - 3 * alpha * beta, 3 * alpha**2]
    )
    delays = []
    for q in qs:
        if abs(q.imag) > 1e-12 or not 0.0 < q.real <= 4.0:
            continue
        theta = math.acos(1.0 - q.real / 2.0)
        lam = cmath.exp(1j * theta)
        p, c = (lam - 1.0) ** 2, alpha + beta * (lam - 1.0)
        for a in (1.0, -1.0):
            delays.append((cmath.phase(a * c / (p + 2.0 * c)) % (2.0 * math.pi)) / theta)
    return min(delays)


def _two_leaders_continuous(k_p: float, k_d: float) -> float:
    """The same in continuous time [s]: s^2 + (k_d s + k_p)(2 - a e^{-s tau}) = 0 reaches
    s = j omega where omega^4 + (3 k_d^2 - 4 k_p) omega^2 + 3 k_p^2 = 0, at
    omega tau = arg(a (k_p + j k_d omega) / (2 (k_p + j k_d omega) - omega^2))."""
    taus = []
    for w2 in np.roots([1.0, 3 * k_d**2 - 4 * k_p, 3 * k_p**2]):
        if abs(w2.imag) > 1e-9 or w2.real <= 0.0:
            continue
        omega = math.sqrt(w2.real)
        spring = complex(k_p, k_d * omega)
        for a in (1.0, -1.0):
            ratio = a * spring / (2.0 * spring - omega**2)
            taus.append((cmath.phase(ratio) % (2.0 * math.pi)) / omega)
    return min(taus)


# k_d = 10: little damping, a margin of 27 steps (with k_d = 100 the pair is stable at every
# delay: 3 k_d^2 > 4 k_p leaves no crossing frequency).
TWO_LEADERS = Gains(reference_law="linear", k_p=1000.0, k_d=10.0)
TWO_ROBOTS = np.array([[1.0, -1.0], [-1.0, 1.0]])
# Explicit Euler converges to continuous time to first order in dt: the crossing (27.4 steps
# at dt = 1 ms against 31.4 ms in continuous time) is 4.2e-4 s short at dt = 1e-4 s and
# 4.2e-5 s at 1e-5 s (measured: the error ratio 9.9 per decade of dt).
FIRST_ORDER = (8.0, 12.0)  # the error ratio for dt / 10


def test_two_leaders_cross_where_the_closed_form_says():
    expected = _two_leaders_crossing(TWO_LEADERS.k_p, TWO_LEADERS.k_d, DT)
    margin = reference_delay_margin(TWO_ROBOTS, [True, True], TWO_LEADERS, DT, curve=())
    assert margin.crossing_delay == pytest.approx(expected, rel=1e-9)
    assert margin.margin == math.floor(expected) and not margin.delay_independent
    fine = reference_delay_margin(TWO_ROBOTS, [True, True], TWO_LEADERS, DT / 10, curve=())
    assert fine.crossing_delay == pytest.approx(
        _two_leaders_crossing(TWO_LEADERS.k_p, TWO_LEADERS.k_d, DT / 10), rel=1e-9
    )
    tau = _two_leaders_continuous(TWO_LEADERS.k_p, TWO_LEADERS.k_d)
    errors = [
        tau - _two_leaders_crossing(TWO_LEADERS.k_p, TWO_LEADERS.k_d, dt) * dt
        for dt in (DT / 10, DT / 100)
    ]
    assert FIRST_ORDER[0] <= errors[0] / errors[1] <= FIRST_ORDER[1], errors
    stiff = reference_delay_margin(TWO_ROBOTS, [True, True], LINEAR, DT, curve=())
    assert stiff.delay_independent and stiff.margin == DELAY_BOUND


@pytest.mark.slow
def test_the_root_count_is_the_number_of_the_transitions_eigenvalues_outside_the_circle():
    """Across the margin of SHORT_MARGIN on ring4 (38 steps) and on the two-leader pair."""
    for (L, b), gains in (
        (_graph("ring4"), SHORT_MARGIN),
        ((TWO_ROBOTS, [True, True]), TWO_LEADERS),
    ):
        loop = robot_loop(gains, DT)
        margin = reference_delay_margin(L, b, gains, DT, curve=()).margin
        assert margin is not None and 0 < margin < DELAY_BOUND
        counts = unstable_roots(L, b, loop, margin + 4)
        assert not counts[: margin + 1].any() and counts[margin + 1] > 0
        for d in (*range(4), *range(margin - 3, margin + 5)):
            outside = int(np.count_nonzero(_eigenvalues(transition_matrix(L, b, loop, d)) > 1.0))
            assert counts[d] == outside, f"delay {d}"


@pytest.mark.slow
def test_the_radius_curve_is_below_one_to_the_margin_and_above_after():
    L, b = _graph("ring4")
    margin = reference_delay_margin(L, b, SHORT_MARGIN, DT)
    assert margin.margin in margin.delays and margin.margin + 1 in margin.delays
    for d, radius in zip(margin.delays, margin.radius, strict=True):
        assert (radius < 1.0) == (d <= margin.margin), f"delay {d}: radius {radius}"
    assert margin.crossing_delay is not None and margin.crossing_frequency is not None
    assert margin.margin == math.floor(margin.crossing_delay)
    # the root that left the circle turns at about the crossing frequency
    eigenvalues = np.linalg.eigvals(
        transition_matrix(L, b, robot_loop(SHORT_MARGIN, DT), margin.margin + 1)
    )
    outside = eigenvalues[np.abs(eigenvalues) > 1.0]
    frequency = np.abs(np.angle(outside)).max() / DT
    assert frequency == pytest.approx(margin.crossing_frequency, rel=FREQUENCY_TOLERANCE)


FREQUENCY_TOLERANCE = 0.02  # one step past the crossing delay the root has moved: measured 0.3 %


# Predicted margins of the shipped topologies with the default linear gains (k_p = 1000,
# k_d = 100; module agents.delay_margin): ring4 and mixed4 share their Laplacian and leader.
PREDICTED = {"ring4": DELAY_BOUND, "mixed4": DELAY_BOUND, "ring8": 87}


@pytest.mark.parametrize("name", sorted(PREDICTED))
def test_the_shipped_topologies_margins_with_the_default_linear_gains(name):
    L, b = _graph(name)
    margin = reference_delay_margin(L, b, LINEAR, DT, curve=())
    assert margin.margin == PREDICTED[name]
    assert margin.delay_independent == (PREDICTED[name] == DELAY_BOUND)
    line = margin.describe()
    assert (
        line.startswith("linear (k_p e_p + k_d e_v, k_p = 1000, k_d = 100): ") and "\n" not in line
    )
    if margin.delay_independent:
        assert line.endswith(": stable at every delay")
    else:
        assert f": {PREDICTED[name]} steps ({PREDICTED[name]:g} ms): a root reaches" in line


def test_the_printed_law_has_no_linear_margin():
    L, b = _graph("ring4")
    margin = reference_delay_margin(L, b, Gains(reference_law="paper"), DT)
    assert margin.margin is None and margin.margin_seconds is None and margin.linearised == ""
    assert "sig^0.5" in margin.note and "unbounded gain" in margin.note
    assert margin.describe() == f"paper: no linear margin: {margin.note}"


def test_the_damping_alone_is_stable_at_every_delay_while_dt_k_d_D_stays_below_one():
    """The velocity consensus v(k+1) = (I - dt k_d D) v(k) + dt k_d A v(k - d) has a
    non-negative transition with row sums 1 - dt k_d b_i when dt k_d (deg_i + b_i) <= 1: stable
    at every delay (a leader in each connected graph). Past 2 / (dt D_ii) it is unstable even
    without delay."""
    for name in GRAPHS:
        L, b = _graph(name)
        margin = reference_delay_margin(L, b, DAMPED, DT, curve=())
        assert margin.delay_independent and margin.margin == DELAY_BOUND, name
        assert "k_d e_v" in margin.linearised and "sig^0.5" in margin.note
    L, b = _graph("ring4")
    unstable = Gains(reference_law="damped", k_d=2.5 / (DT * (L.diagonal() + b).max()))
    margin = reference_delay_margin(L, b, unstable, DT, curve=())
    assert margin.margin == -1 and margin.describe().endswith(": unstable without delay")


def test_bad_graphs_are_refused_with_what_is_wrong():
    L, _ = _graph("ring4")
    with pytest.raises(ConfigError, match="at least one leader"):
        reference_delay_margin(L, np.zeros(4, dtype=bool), LINEAR, DT)
    with pytest.raises(ConfigError, match="square and symmetric"):
        reference_delay_margin(np.triu(L), np.ones(4, dtype=bool), LINEAR, DT)
    with pytest.raises(ConfigError, match="dt must be > 0"):
        reference_delay_margin(L, np.ones(4, dtype=bool), LINEAR, 0.0)


# The closed loop: agents/reference.py's reference_input and reference_step, robot i's own state
# current, each neighbour's as it was d steps before, leaders tracking a zeta_d at rest.
CLOSED_LOOP_STEPS = 20000  # [steps] the growth rate is fitted on the second half
# The fitted growth rate per step against log(spectral radius): measured 1.25x at the margin
# (38, decaying: the next modes have not died out) and 1.10x after it (39, growing).
RATE_RATIO = (0.7, 1.5)


def _closed_loop_norms(L: np.ndarray, b: np.ndarray, gains: Gains, d: int) -> np.ndarray:
    """||(zeta_hat, zeta_hat_dot)|| of the team at each step from a random start (m = 1); with
    gains.prediction_horizon >= d > 0 each neighbour's zeta_hat predicted by its age d
    (agents/prediction.py)."""
    h = d * DT if 0 < d <= gains.prediction_horizon else 0.0
    N = L.shape[0]
    neighbours = [np.flatnonzero(L[i] < 0.0) for i in range(N)]
    rng = np.random.default_rng(0)
    states = [ReferenceState(rng.normal(size=1), rng.normal(size=1)) for _ in range(N)]
    history = [states] * (d + 1)  # history[0]: the states d steps ago
    at_rest = (np.zeros(1), np.zeros(1))
    norms = np.empty(CLOSED_LOOP_STEPS)
    for k in range(CLOSED_LOOP_STEPS):
        old = history[0]
        states = [
            reference_step(
                own,
                reference_input(
                    own,
                    np.array(
                        [
                            predicted_reference(old[j].zeta_hat, old[j].zeta_hat_dot, h)
                            for j in neighbours[i]
                        ]
                    ),
                    np.array([old[j].zeta_hat_dot for j in neighbours[i]]),
                    at_rest if b[i] else None,
                    gains.k1,
                    gains.k2,
                    gains.boundary_layer,
                    gains.reference_law,
                    gains.k_d,
                    gains.k_p,
                ),
                DT,
            )
            for i, own in enumerate(states)
        ]
        history = [*history[1:], states]
        norms[k] = math.sqrt(
            sum(float(s.zeta_hat @ s.zeta_hat + s.zeta_hat_dot @ s.zeta_hat_dot) for s in states)
        )
    return norms


def _growth_rates(L: np.ndarray, b: np.ndarray, gains: Gains, d: int) -> tuple[float, float]:
    """(the closed loop's growth rate per step, fitted on the second half of the run; log of
    the transition's spectral radius, the linearisation's) at delay d."""
    norms = _closed_loop_norms(L, b, gains, d)
    half = CLOSED_LOOP_STEPS // 2
    rate = math.log(norms[-1] / norms[half]) / (CLOSED_LOOP_STEPS - 1 - half)
    loop = robot_loop(gains, DT)
    assert loop is not None
    return rate, math.log(spectral_radius(transition_matrix(L, b, loop, d)))


@pytest.mark.slow
def test_the_closed_loop_decays_at_the_margin_and_grows_one_step_after():
    L, b = _graph("ring4")
    margin = reference_delay_margin(L, b, SHORT_MARGIN, DT, curve=()).margin
    assert margin is not None
    for d in (margin, margin + 1):
        rate, predicted = _growth_rates(L, b, SHORT_MARGIN, d)
        assert (rate < 0.0) == (d <= margin), f"delay {d}: growth rate {rate:.3g} per step"
        assert RATE_RATIO[0] <= rate / predicted <= RATE_RATIO[1], (
            f"delay {d}: growth rate {rate:.3g} per step, predicted {predicted:.3g}"
        )


# ---- the receiver-side prediction (agents/prediction.py) ---------------------------------------
EVERY_DELAY_PREDICTED = LINEAR.model_copy(
    update={"prediction_horizon": DELAY_BOUND}
)  # at every delay


def test_a_predicted_neighbour_enters_with_h_of_the_free_loop_d_steps_on():
    """Within the horizon x_j(k) ~ F^d x_j(k - d): h . F^d x = k_p (z + d dt z') + k_d z', so
    h_d = (k_p, k_d + d dt k_p); beyond the horizon (and at d = 0) h itself."""
    loop = robot_loop(LINEAR.model_copy(update={"prediction_horizon": 20}), DT)
    assert loop is not None
    np.testing.assert_allclose(loop.neighbour_h(7), [LINEAR.k_p, LINEAR.k_d + 7 * DT * LINEAR.k_p])
    np.testing.assert_array_equal(loop.neighbour_h(0), loop.h)
    np.testing.assert_array_equal(loop.neighbour_h(21), loop.h)


def test_the_prediction_costs_margin_and_within_its_limit_keeps_the_margin_without_it():
    """ring4: the predicted loop is stable to 20 steps (the unpredicted one at every delay), so a
    horizon of 20 keeps every delay stable and 21 leaves 20; ring8: 17 against 87."""
    for name, limit, unpredicted in (("ring4", 20, DELAY_BOUND), ("ring8", 17, 87)):
        L, b = _graph(name)
        assert prediction_horizon_limit(L, b, LINEAR, DT) == limit, name
        for horizon, margin in ((limit, unpredicted), (limit + 1, limit)):
            gains = LINEAR.model_copy(update={"prediction_horizon": horizon})
            got = reference_delay_margin(L, b, gains, DT, curve=()).margin
            assert got == margin, f"{name}, horizon {horizon}"
    assert prediction_horizon_limit(*_graph("ring4"), Gains(reference_law="paper"), DT) is None


@pytest.mark.slow
def test_with_prediction_the_root_count_is_the_transitions_and_the_closed_loop_agrees():
    """ring4, every neighbour predicted: the root count equals the transition's eigenvalues
    outside the circle around the margin (20 steps), and the closed loop of reference_input with
    predicted_reference decays at the margin and grows one step after, at the predicted rate."""
    L, b = _graph("ring4")
    loop = robot_loop(EVERY_DELAY_PREDICTED, DT)
    assert loop is not None
    margin = reference_delay_margin(L, b, EVERY_DELAY_PREDICTED, DT, curve=()).margin
    assert margin == 20
    counts = unstable_roots(L, b, loop, margin + 3)
    for d in (*range(3), *range(margin - 2, margin + 4)):
        outside = int(np.count_nonzero(_eigenvalues(transition_matrix(L, b, loop, d)) > 1.0))
        assert counts[d] == outside, f"delay {d}"
    # At the margin the slowest mode decays by 4.4e-5 per step: over the fitted 10 000 steps the
    # next modes' beating still doubles the fitted rate (measured -8.8e-5), so only its sign is
    # checked there; one step after, the growth is fitted to 0.96x the prediction.
    for d in (margin, margin + 1):
        rate, predicted = _growth_rates(L, b, EVERY_DELAY_PREDICTED, d)
        assert (rate < 0.0) == (d <= margin), f"delay {d}: growth rate {rate:.3g} per step"
        assert d <= margin or RATE_RATIO[0] <= rate / predicted <= RATE_RATIO[1], (
            f"delay {d}: growth rate {rate:.3g} per step, predicted {predicted:.3g}"
        )
