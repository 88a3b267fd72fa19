"""The delay margin of layer 0, linearised: the largest constant estimate delay d [steps] for
which the team's reference estimators (eqs. (14) and the law of Gains.reference_law) are stable
with each robot's own state current and every neighbour's state d steps old.

Model. Layer 0 decouples per component of zeta, so one scalar coordinate per robot suffices.
Robot i's linearised loop is x_i(k+1) = F x_i(k) + g w_i(k), w_i = h . e_i, with the consensus
error e_i = sum_j a_ij (x_j(k - d) - x_i(k)) + b_i (x_d - x_i(k)) (the reference x_d is an input
and drops out of stability). Stacked over the N robots with D = diag(deg_i + b_i) and the
adjacency A, and with the d delay taps X(k-1) ... X(k-d) as state,

    X(k+1) = (I (x) F - D (x) g h^T) X(k) + (A (x) g h^T) X(k - d)

whose transition (transition_matrix) is stable iff its spectral radius is < 1.

    law      x_i                           F                  g          h
    linear   (zeta_hat, zeta_hat_dot)      [[1, dt], [0, 1]]  (0, dt)    (k_p, k_d)
    damped   zeta_hat_dot (its linear      [[1]]              (dt)       (k_d)
             damping k_d e_v alone)
    paper    none: sig^0.5 and sign() have unbounded gain at 0, so (15) has no linearisation

For "damped" with k_p = 0 the zeta_hat part is a pure integrator of zeta_hat_dot (N eigenvalues
at 1 whatever d); the velocity consensus alone is what a delay can destabilise.

Computation. With T(lambda) = h^T (lambda I - F)^-1 g = c(lambda) / p(lambda) the characteristic
equation of the transition is det(p I + c (D - lambda^-d A)) = 0, of degree N (d + n) (n the size
of x_i; the transition's other eigenvalues are 0). On the unit circle lambda = e^{j theta} it is
det(M) det(I - e^{-j d theta} G(theta)), M = p I + c D (diagonal), G = c M^-1 A, so by the argument
principle the number of roots outside the unit circle at delay d is

    N n - wind(det M) - wind(det(I - e^{-j d theta} G)),

wind(det M) counted from the roots of p + c D_ii (one robot pinned alone) and the other winding
from G's eigenvalues on a frequency grid computed once for every d up to the bound. That count is
exact at every integer d (the transition's spectral radius is the curve's diagnostic, computed
on a few delays: a dense eigenvalue problem of size N n (d + 1)). A root reaches the unit circle
at e^{j theta} when an eigenvalue nu of G(theta) has |nu| = 1, at delay d = arg(nu) / theta
(mod 2 pi / theta): the smallest such d is crossing_delay. max_theta rho(G) < 1 makes the loop
stable at every delay (delay_independent): own state undelayed, the neighbours' terms then never
outweigh the pinning.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coop.core.config import Gains, ReferenceLaw
from coop.core.errors import ConfigError

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

DELAY_BOUND = 1000  # [steps] the largest delay searched
CURVE_POINTS = 12  # delays at which the spectral radius curve is computed by default
# The largest transition whose eigenvalues the default curve computes: a dense eigenvalue
# problem of this size takes ~0.3 s on a 2-core machine under load (more costs O(size^3)).
RADIUS_SIZE_MAX = 800
MIN_SAMPLES = 4096  # frequency samples on [0, pi] to start the root count from
CROSSING_SAMPLES = 16384  # and to find where an eigenvalue of G reaches the unit circle
MAX_SAMPLES = 1 << 21  # and at most, after refinement
MAX_PHASE_STEP = math.pi / 4  # [rad] the winding is counted from smaller phase steps only
BISECTIONS = 60  # of a crossing frequency (to ~pi 2^-60 rad after the grid's step)
WINDING_TOLERANCE = 1e-6  # a winding number is an integer to this many turns
CROSSING_TOLERANCE = 1e-6  # | |nu| - 1 | of an eigenvalue of G on the unit circle
MS_PER_S = 1e3  # [ms / s]


@dataclass(frozen=True)
class RobotLoop:
    """One robot's linearised layer 0 in one scalar coordinate: x(k+1) = F x(k) + g w(k),
    w = h . e (the consensus error of x). `state` names x's components."""

    F: FloatArray
    g: FloatArray
    h: FloatArray
    state: tuple[str, ...]
    law: str  # the linear law analysed, in words
    horizon: int = 0  # [steps] the receiver-side prediction's horizon (0: none)

    @property
    def n(self) -> int:
        return int(self.F.shape[0])

    def neighbour_h(self, d: int) -> FloatArray:
        """h of a neighbour's term at delay d [steps]. Within the prediction's horizon
        (0 < d <= horizon) its state d steps old is predicted by the free loop, x_j(k) ~
        F^d x_j(k - d) (agents/prediction.py), and enters as h . F^d x_j(k - d): h_d = (F^d)^T h.
        Beyond it the state is used as received: h."""
        if not 0 < d <= self.horizon:
            return self.h
        return np.linalg.matrix_power(self.F, d).T.dot(self.h)


@dataclass(frozen=True)
class DelayMargin:
    """The predicted delay margin of layer 0 on one graph.

    Attributes:
        law: Gains.reference_law.
        linearised: the linear law analysed ("" when there is none).
        margin: the largest d [steps] such that every constant delay 0..d is stable; bound when
            none up to the bound is unstable; -1 when unstable without delay; None when the law
            has no linearisation (paper).
        bound: the largest delay searched [steps].
        dt: the step [s].
        crossing_delay: the smallest real delay [steps] at which a root of the characteristic
            equation reaches the unit circle (the margin is the integer below it); None if none.
        crossing_frequency: that root's frequency theta / dt [rad/s]; None if none.
        delay_independent: stable at every delay (max over the unit circle of rho(G) < 1).
        delays, radius: the transition's spectral radius at these delays [steps] (the curve).
        note: what is known where no margin can be computed, or what the margin covers.
    """

    law: ReferenceLaw
    linearised: str
    margin: int | None
    bound: int
    dt: float
    crossing_delay: float | None
    crossing_frequency: float | None
    delay_independent: bool
    delays: tuple[int, ...]
    radius: tuple[float, ...]
    note: str

    @property
    def margin_seconds(self) -> float | None:
        """The margin as a time [s], None when there is none."""
        return None if self.margin is None else self.margin * self.dt

    def describe(self) -> str:
        """One line: the law, what was linearised, and the margin in steps and ms."""
        if self.margin is None:
            return f"{self.law}: no linear margin: {self.note}"
        head = f"{self.law} ({self.linearised})"
        if self.margin < 0:
            return f"{head}: unstable without delay"
        if self.delay_independent:
            verdict = "stable at every delay"
        elif self.margin >= self.bound:
            verdict = f"stable to the search bound, {self.bound} steps"
        else:
            verdict = f"{self.margin} steps ({self.margin * self.dt * MS_PER_S:g} ms)"
            if self.crossing_delay is not None and self.crossing_frequency is not None:
                verdict += (
                    f": a root reaches the unit circle at {self.crossing_delay:.1f} steps, "
                    f"{self.crossing_frequency:.3g} rad/s"
                )
        return f"{head}: {verdict}" + (f"; {self.note}" if self.note else "")


def robot_loop(gains: Gains, dt: float) -> RobotLoop | None:
    """The linearised layer 0 of gains.reference_law (module docstring), None for "paper"."""
    if gains.reference_law == "linear":
        return RobotLoop(
            F=np.array([[1.0, dt], [0.0, 1.0]]),
            g=np.array([0.0, dt]),
            h=np.array([gains.k_p, gains.k_d]),
            state=("zeta_hat", "zeta_hat_dot"),
            law=f"k_p e_p + k_d e_v, k_p = {gains.k_p:g}, k_d = {gains.k_d:g}"
            + (
                f", neighbours predicted up to {gains.prediction_horizon} steps"
                if gains.prediction_horizon
                else ""
            ),
            horizon=gains.prediction_horizon,
        )
    if gains.reference_law == "damped":
        return RobotLoop(
            F=np.ones((1, 1)),
            g=np.array([dt]),
            h=np.array([gains.k_d]),
            state=("zeta_hat_dot",),
            law=f"k_d e_v alone, k_d = {gains.k_d:g}",
        )
    return None


def transition_matrix(
    laplacian: FloatArray, leaders: Sequence[bool] | NDArray[np.bool_], loop: RobotLoop, d: int
) -> FloatArray:
    """The transition of [X(k), X(k-1), ..., X(k-d)] (X stacks the N robots' x_i), size
    N n (d + 1): robot i's own state current, its neighbours' d steps old."""
    D, A = _pinning(laplacian, leaders)
    N, n = D.shape[0], loop.n
    gain = np.outer(loop.g, loop.h)
    size = N * n
    T = np.zeros((size * (d + 1), size * (d + 1)))
    T[:size, :size] = np.kron(np.eye(N), loop.F) - np.kron(D, gain)
    T[:size, size * d : size * (d + 1)] += np.kron(A, np.outer(loop.g, loop.neighbour_h(d)))
    T[size:, :-size] = np.eye(size * d)
    return T


def spectral_radius(matrix: FloatArray) -> float:
    """max |eigenvalue| of a square matrix."""
    return float(np.abs(np.linalg.eigvals(matrix)).max(initial=0.0))


def unstable_roots(
    laplacian: FloatArray,
    leaders: Sequence[bool] | NDArray[np.bool_],
    loop: RobotLoop,
    bound: int,
) -> NDArray[np.int64]:
    """(bound + 1,) the number of the transition's eigenvalues outside the unit circle at each
    constant delay d = 0..bound [steps] (module docstring: the argument principle).

    Raises:
        ArithmeticError: the frequency grid does not resolve the phase (a root on the circle).
    """
    D, A = _pinning(laplacian, leaders)
    counts = _root_counts(D, A, loop)
    return np.array([next(counts) for _ in range(bound + 1)], dtype=np.int64)


def _root_counts(D: FloatArray, A: FloatArray, loop: RobotLoop) -> Iterator[int]:
    """The number of roots outside the unit circle at d = 0, 1, 2, ...

    The winding of det(I - e^{-j d theta} G(theta)) over theta in [0, pi] (the other half circle
    is its mirror image) is summed from phase steps below MAX_PHASE_STEP: the frequency grid is
    refined where a step is larger, for increasing d (a larger delay turns the phase faster), up
    to MAX_SAMPLES samples.
    """
    N, n = D.shape[0], loop.n
    p, c = _loop_polynomials(loop)
    inside_alone = _roots_inside(p, c, np.diag(D))
    theta = np.linspace(0.0, math.pi, MIN_SAMPLES)
    mu = _coupling_eigenvalues(p, c, D, A, np.exp(1j * theta))
    c_nu = c  # the numerator nu = c_d mu is computed with: every delay's beyond the horizon
    nu = np.polyval(c_nu, np.exp(1j * theta))[:, None] * mu
    d = 0
    while True:
        c_d = _neighbour_numerator(loop, p, d)
        if not np.array_equal(c_d, c_nu):  # within the prediction's horizon, and just past it
            c_nu = c_d
            nu = np.polyval(c_nu, np.exp(1j * theta))[:, None] * mu
        while True:
            factor = np.prod(1.0 - np.exp(-1j * d * theta)[:, None] * nu, axis=1)
            step = np.angle(factor[1:] * np.conj(factor[:-1]))
            coarse = np.flatnonzero(np.abs(step) > MAX_PHASE_STEP)
            if coarse.size == 0:
                break
            if theta.size + coarse.size > MAX_SAMPLES:
                raise ArithmeticError(
                    f"delay {d}: {MAX_SAMPLES} frequency samples do not resolve the phase of "
                    "the characteristic equation (a root on the unit circle?)"
                )
            middle = 0.5 * (theta[coarse] + theta[coarse + 1])
            theta = np.insert(theta, coarse + 1, middle)
            mu_middle = _coupling_eigenvalues(p, c, D, A, np.exp(1j * middle))
            mu = np.insert(mu, coarse + 1, mu_middle, axis=0)
            nu_middle = np.polyval(c_nu, np.exp(1j * middle))[:, None] * mu_middle
            nu = np.insert(nu, coarse + 1, nu_middle, axis=0)
        turns = step.sum() / math.pi  # [0, pi] and its mirror image: twice the half turn
        if abs(turns - round(turns)) > WINDING_TOLERANCE:
            raise ArithmeticError(f"delay {d}: winding {turns} turns is not an integer")
        count = N * n - inside_alone - round(turns)
        if count < 0:
            raise ArithmeticError(f"delay {d}: {count} roots outside the unit circle")
        yield count
        d += 1


def reference_delay_margin(
    laplacian: FloatArray,
    leaders: Sequence[bool] | NDArray[np.bool_],
    gains: Gains,
    dt: float,
    bound: int = DELAY_BOUND,
    curve: Sequence[int] | None = None,
) -> DelayMargin:
    """The delay margin of layer 0 under gains.reference_law on the graph (laplacian, leaders).

    Args:
        laplacian: (N, N) graph Laplacian (undirected, a_ij in {0, 1}).
        leaders: (N,) b_i: which robots know zeta_d (at least one).
        gains: reference_law and its gains (k_p, k_d) are used.
        dt: the control step [s].
        bound: the largest delay searched [steps].
        curve: the delays [steps] of the spectral radius curve; None: up to CURVE_POINTS from 0
            to about twice the margin whose transitions have at most RADIUS_SIZE_MAX states, and
            the margin and the delay after it (() for none: the margin alone is fast).

    Raises:
        ConfigError: a Laplacian that is not square and symmetric, a leader mask of another
            size or with no leader, dt not > 0 or bound < 0.
    """
    if not (math.isfinite(dt) and dt > 0.0) or bound < 0:
        raise ConfigError(f"delay margin: dt must be > 0 and bound >= 0, got {dt!r}, {bound!r}")
    D, A = _pinning(laplacian, leaders)
    loop = robot_loop(gains, dt)
    if loop is None:
        return DelayMargin(
            law=gains.reference_law,
            linearised="",
            margin=None,
            bound=bound,
            dt=dt,
            crossing_delay=None,
            crossing_frequency=None,
            delay_independent=False,
            delays=(),
            radius=(),
            note=PAPER_NOTE,
        )
    crossing = _first_crossing(D, A, loop)
    counts = _root_counts(D, A, loop)
    stable_at_zero = next(counts) == 0
    margin = -1
    if stable_at_zero:
        # Without a crossing of G no delay beyond the prediction's horizon is unstable (module
        # docstring): the delays up to it are counted, the others need not be.
        last = bound if crossing is not None else min(loop.horizon, bound)
        margin = next((d - 1 for d in range(1, last + 1) if next(counts) > 0), bound)
    delays = (
        _curve_delays(margin, bound, laplacian.shape[0] * loop.n)
        if curve is None
        else tuple(int(d) for d in curve)
    )
    radius = tuple(spectral_radius(transition_matrix(laplacian, leaders, loop, d)) for d in delays)
    return DelayMargin(
        law=gains.reference_law,
        linearised=loop.law,
        margin=margin,
        bound=bound,
        dt=dt,
        crossing_delay=None if crossing is None else crossing[0],
        crossing_frequency=None if crossing is None else crossing[1] / dt,
        delay_independent=stable_at_zero and crossing is None and margin == bound,
        delays=delays,
        radius=radius,
        note=DAMPED_NOTE if gains.reference_law == "damped" else "",
    )


def prediction_horizon_limit(
    laplacian: FloatArray,
    leaders: Sequence[bool] | NDArray[np.bool_],
    gains: Gains,
    dt: float,
    bound: int = DELAY_BOUND,
) -> int | None:
    """The largest Gains.prediction_horizon [steps] the graph allows: the largest d such that
    layer 0 with every neighbour predicted (agents/prediction.py) is stable at every constant
    delay 0..d (bound when none up to it is unstable; -1 when unstable without delay), for the
    gains' k_p and k_d. Within it the prediction keeps the margin of the loop without one
    (reference_delay_margin). None for the laws without a linearisation."""
    predicted = gains.model_copy(update={"prediction_horizon": bound})
    if robot_loop(predicted, dt) is None:
        return None
    return reference_delay_margin(laplacian, leaders, predicted, dt, bound, curve=()).margin


PAPER_NOTE = (
    "eq. (15) has no linearisation (sig^0.5 and sign() have unbounded gain at 0); it is "
    "delay-fragile: case 2 on ring4 is lost from a constant 5 steps (docs/NOTES.md)"
)
DAMPED_NOTE = (
    "the k1 sign() and k2 sig^0.5 terms have no linearisation (unbounded gain at 0): under "
    "delay the law keeps a small oscillation rather than converging (docs/NOTES.md)"
)


def _pinning(
    laplacian: FloatArray, leaders: Sequence[bool] | NDArray[np.bool_]
) -> tuple[FloatArray, FloatArray]:
    """(D, A): D = diag(deg_i + b_i), A the adjacency, from a checked Laplacian and mask."""
    L = np.asarray(laplacian, dtype=float)
    b = np.asarray(leaders, dtype=bool)
    if L.ndim != 2 or L.shape[0] != L.shape[1] or not np.allclose(L, L.T):
        raise ConfigError(f"delay margin: the Laplacian must be square and symmetric, {L.shape}")
    if b.shape != (L.shape[0],) or not b.any():
        raise ConfigError(
            f"delay margin: the leader mask must have {L.shape[0]} entries and at least one "
            f"leader (b_i = 1, Theorem 4.2), got {b.tolist()}"
        )
    A = np.diag(np.diag(L)) - L
    return np.diag(np.diag(L) + b), A


def _loop_polynomials(loop: RobotLoop) -> tuple[FloatArray, FloatArray]:
    """(p, c), coefficients highest first: T(lambda) = h^T (lambda I - F)^-1 g = c / p, with
    p = det(lambda I - F) and p + c = det(lambda I - F + g h^T) (the determinant lemma)."""
    p = np.asarray(np.poly(loop.F), dtype=float)
    c = np.asarray(np.poly(loop.F - np.outer(loop.g, loop.h)), dtype=float) - p
    return p, c


def _roots_inside(p: FloatArray, c: FloatArray, pinning: FloatArray) -> int:
    """The number of roots of p + c D_ii inside the unit circle, summed over the robots."""
    inside = 0
    for weight in pinning:
        roots = np.roots(p + weight * c)
        if np.any(np.abs(np.abs(roots) - 1.0) < WINDING_TOLERANCE):
            raise ArithmeticError("a robot's loop has a root on the unit circle")
        inside += int(np.count_nonzero(np.abs(roots) < 1.0))
    return inside


def _neighbour_numerator(loop: RobotLoop, p: FloatArray, d: int) -> FloatArray:
    """c_d: h_d^T adj(lambda I - F) g of a neighbour's term at delay d (RobotLoop.neighbour_h),
    from the determinant lemma det(lambda I - F + g h_d^T) = p + c_d; c_0 = c without a
    prediction."""
    return np.asarray(np.poly(loop.F - np.outer(loop.g, loop.neighbour_h(d))), dtype=float) - p


def _coupling_eigenvalues(
    p: FloatArray, c: FloatArray, D: FloatArray, A: FloatArray, z: ComplexArray
) -> ComplexArray:
    """(len(z), N) the eigenvalues of M(z)^-1 A, M = p(z) I + c(z) D: G(z) = c_d(z) M(z)^-1 A at
    delay d (the neighbours' numerator c_d is a scalar common to every robot)."""
    pz, cz = np.polyval(p, z), np.polyval(c, z)
    weight = 1.0 / (pz[:, None] + cz[:, None] * np.diag(D)[None, :])
    return np.linalg.eigvals(weight[:, :, None] * A[None, :, :])


def _g_eigenvalues(
    p: FloatArray, c: FloatArray, D: FloatArray, A: FloatArray, z: ComplexArray
) -> ComplexArray:
    """(len(z), N) the eigenvalues of G(z) = c(z) M(z)^-1 A: every delay's without a
    prediction, the delays beyond its horizon with one."""
    return np.polyval(c, z)[:, None] * _coupling_eigenvalues(p, c, D, A, z)


def _first_crossing(D: FloatArray, A: FloatArray, loop: RobotLoop) -> tuple[float, float] | None:
    """(d, theta): the smallest real delay d [steps] at which a root reaches the unit circle and
    its angle theta [rad]; None when no eigenvalue of G reaches modulus 1 on the circle (on a
    grid of CROSSING_SAMPLES angles: rho(G) < 1 there)."""
    p, c = _loop_polynomials(loop)

    def moduli(theta: FloatArray) -> FloatArray:
        nu = _g_eigenvalues(p, c, D, A, np.exp(1j * theta))
        return np.sort(np.abs(nu), axis=1)

    theta = np.linspace(0.0, math.pi, CROSSING_SAMPLES)
    above = moduli(theta) > 1.0
    best: tuple[float, float] | None = None
    for row, branch in zip(*np.nonzero(above[1:] != above[:-1]), strict=True):
        lo, hi = theta[row], theta[row + 1]
        lo_above = above[row, branch]
        for _ in range(BISECTIONS):
            mid = 0.5 * (lo + hi)
            if (moduli(np.array([mid]))[0, branch] > 1.0) == lo_above:
                lo = mid
            else:
                hi = mid
        crossing = 0.5 * (lo + hi)
        nu = _g_eigenvalues(p, c, D, A, np.exp(1j * np.array([crossing])))[0]
        # every eigenvalue on the circle there (a bipartite graph's come in pairs nu, -nu)
        on_circle = nu[np.abs(np.abs(nu) - 1.0) < CROSSING_TOLERANCE]
        phase = np.angle(on_circle) % (2.0 * math.pi)
        # the first delay beyond the prediction's horizon with that phase (G is theirs)
        turns = np.maximum(np.ceil((loop.horizon * crossing - phase) / (2.0 * math.pi)), 0.0)
        delay = float((phase + 2.0 * math.pi * turns).min()) / crossing
        if best is None or delay < best[0]:
            best = (delay, crossing)
    return best


def _curve_delays(margin: int, bound: int, state_size: int) -> tuple[int, ...]:
    """Up to CURVE_POINTS delays from 0 to about twice the margin whose transitions have at most
    RADIUS_SIZE_MAX states, and the margin and the first unstable delay whatever their size."""
    top = min(bound, max(2 * (margin + 1), CURVE_POINTS), RADIUS_SIZE_MAX // state_size - 1)
    picked = set(np.round(np.linspace(0, top, CURVE_POINTS - 2)).astype(int).tolist())
    if 0 <= margin < bound:
        picked |= {margin, margin + 1}
    return tuple(sorted(picked))
