"""Interaction mode: internal-wrench estimation and regulation, eqs. (33)-(45), with G_i = I_6.

Representation. Every wrench and twist in this module is GEOMETRIC, expressed in world-aligned
axes, and referred to the object point p_o, which is the object's centre of mass:
    wrench h = [f; m]          [N; N m]   (force, moment about p_o)
    twist    = [v_o; omega]    [m/s; rad/s] (velocity of p_o, angular velocity)
    momentum p_o = [m_o v_o; I_world omega],  I_world = R I_body R^T   [N s; N m s]
h_i is the wrench robot i exerts ON the object. In these coordinates Newton-Euler reads exactly
p_o_dot = sum_j h_j + w_gravity with w_gravity = [m_o g; 0] (the angular momentum about the
centre of mass changes only by the applied moments), so the term alpha of (36) reduces to
gravity; in Euler-angle coordinates it would not. A controller whose Jacobian J_i is analytic
(Euler-angle rates) maps a wrench from this module to its dual with blkdiag(I_3, T(phi)^T)
before forming J_i^T h (docs/NOTES.md "Symbols"); that conversion lives with the kinematics,
not here.

With G = [I_6 ... I_6] (virtual-stick frames, Assumption 3.4), G^+ = (1/N) [I; ...; I] and
    h_int_i = h_i - (1/N) sum_j h_j                                          (34)
    theta_i_dot = K (sum_{j != i} h_j - theta_i)                             (37)
    h_int_hat_i = (1 - 1/N) h_i - theta_i / N                                (38)
    u_f_i = k_f int h_int_err_i dt,  h_int_err_i = h_int_d_i - h_int_hat_i   (41)
    Delta_tau_i = J_i^T [(h_i + theta_i)/N + h_int_d_i + k_f u_f_i] + kappa_i s_i   (43)
    kappa_i = ||Gamma_i J_sigma^+ gamma_hat_i - x_dot_i|| ||h_int_err_i + k_f u_f_i|| / d_i,
    d_i = ||s_i||^2 if ||s_i||^2 > eps else eps                              (44)-(45)
The momentum observer gain is K = k I_6 with a scalar k [1/s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

WRENCH_DIM = 6  # [f; m]


@dataclass(frozen=True)
class MomentumObserverState:
    """State of robot i's momentum observer (36).

    Attributes:
        integral: (6,) int_0^t (h_i + w_gravity + theta_i) dt [N s; N m s].
        theta: (6,) estimate of sum_{j != i} h_j [N; N m].
        momentum0: (6,) object momentum p_o(0) when the observer started [N s; N m s].
    """

    integral: FloatArray
    theta: FloatArray
    momentum0: FloatArray


@dataclass(frozen=True)
class ForceIntegralState:
    """State of the internal-force integral (41).

    Attributes:
        u_f: (6,) k_f int h_int_err dt. It enters v_ref_i of (26) as a velocity [m/s; rad/s]
            and, times k_f, the wrench of (43) [N; N m]: the paper lets k_f carry the units.
    """

    u_f: FloatArray


def momentum_observer_init(momentum0: FloatArray) -> MomentumObserverState:
    """Observer state at the start t_0: zero integral and theta = 0, p_o(t_0) = momentum0.

    Args:
        momentum0: (6,) object momentum p_o(t_0) (object_momentum) [N s; N m s].
    """
    return MomentumObserverState(
        integral=np.zeros(WRENCH_DIM),
        theta=np.zeros(WRENCH_DIM),
        momentum0=np.array(momentum0, dtype=float),
    )


def object_momentum(
    mass: float, inertia_body: FloatArray, R_world_object: FloatArray, twist: FloatArray
) -> FloatArray:
    """Object momentum p_o = [m v; R I_body R^T omega] in world-aligned axes at the centre of mass.

    Args:
        mass: object mass [kg].
        inertia_body: (3, 3) rotational inertia about the centre of mass, object axes [kg m^2].
        R_world_object: (3, 3) object orientation.
        twist: (6,) [v of the centre of mass; omega], world-aligned [m/s; rad/s].

    Returns:
        (6,) [linear momentum [N s]; angular momentum about the centre of mass [N m s]].
    """
    omega_object = R_world_object.T.dot(twist[3:])  # ndarray.dot: ~1 us against ~2 us for @
    return np.concatenate((mass * twist[:3], R_world_object.dot(inertia_body.dot(omega_object))))


def momentum_observer_step(
    state: MomentumObserverState,
    momentum: FloatArray,
    h_i: FloatArray,
    w_gravity: FloatArray,
    K: float,
    dt: float,
) -> MomentumObserverState:
    """Advance theta_i = K (p_o(t) - p_o(0) - int (h_i + w_gravity + theta_i) dt) by one period.

    Discretisation. Over a period the observer is the first-order lag (37) driven by
    u = sum_{j != i} h_j, which robot i does not know but whose step mean it obtains from the
    momentum change: u_mean = (p_{k+1} - p_k)/dt - h_i - w_gravity (exact when h_i is the mean of
    robot i's wrench over the step; the mean of the readings at both ends is second-order
    accurate). The lag is then advanced exactly for a step-constant input,
        theta_{k+1} = e^{-K dt} theta_k + (1 - e^{-K dt}) u_mean,
    which is stable for any K dt and matches the continuous filter at the samples; the integral
    is updated so that theta = K (p - p0 - integral) holds exactly after every step (the integral
    of theta over the step is taken from the exact lag solution, not by a rectangle rule).
    For K dt << 1 this is explicit Euler of (36). p_k is recovered from the state as
    p0 + integral + theta / K, so the caller passes only the newest momentum.

    Args:
        state: observer state at t_k.
        momentum: (6,) object momentum p_o(t_{k+1}) (object_momentum) [N s; N m s].
        h_i: (6,) robot i's wrench on the object over [t_k, t_{k+1}] [N; N m].
        w_gravity: (6,) gravity wrench on the object, [m_o g; 0] [N; N m].
        K: observer gain (K = K I_6), > 0 [1/s].
        dt: step t_{k+1} - t_k, > 0 [s].

    Returns:
        The state at t_{k+1}.
    """
    momentum_prev = state.momentum0 + state.integral + state.theta / K
    others_mean = (momentum - momentum_prev) / dt - h_i - w_gravity
    decay = math.exp(-K * dt)
    theta = decay * state.theta + (1.0 - decay) * others_mean
    integral = momentum - state.momentum0 - theta / K
    return MomentumObserverState(integral=integral, theta=theta, momentum0=state.momentum0)


def gravity_wrench(mass: float, gravity: FloatArray) -> FloatArray:
    """w_gravity = [m g; 0] at the centre of mass [N; N m]. gravity: (3,) [m/s^2]."""
    return np.concatenate((mass * np.asarray(gravity, dtype=float), np.zeros(3)))


def internal_wrench_estimate(h_i: FloatArray, theta_i: FloatArray, N: int) -> FloatArray:
    """Robot i's estimate of its internal wrench, eq. (38): (1 - 1/N) h_i - theta_i / N.

    Args:
        h_i: (6,) robot i's wrench on the object [N; N m].
        theta_i: (6,) its observer's estimate of sum_{j != i} h_j [N; N m].
        N: number of robots grasping the object.
    """
    return (1.0 - 1.0 / N) * h_i - theta_i / N


def true_internal_wrenches(h: FloatArray) -> FloatArray:
    """Internal wrenches (I - G^+ G) h of eqs. (33)-(34) with G = [I ... I]: h_i - mean_j h_j.

    Args:
        h: (N, 6) every robot's wrench on the object [N; N m].

    Returns:
        (N, 6) internal wrenches; they sum to zero (they lie in the null space of G).
    """
    return h - h.sum(axis=0) / h.shape[0]  # the mean; np.mean's wrapper costs ~8 us here


def force_integral_step(
    state: ForceIntegralState, h_int_err: FloatArray, k_f: float, dt: float
) -> ForceIntegralState:
    """One explicit-Euler step of eq. (41): u_f <- u_f + k_f h_int_err dt.

    Args:
        state: current integral.
        h_int_err: (6,) h_int_d_i - h_int_hat_i [N; N m].
        k_f: force gain (the paper: 0.01).
        dt: control period [s].
    """
    return ForceIntegralState(u_f=state.u_f + (k_f * dt) * h_int_err)


def kappa(
    v_ref_minus_x_dot: FloatArray,
    h_int_err: FloatArray,
    u_f: FloatArray,
    k_f: float,
    s: FloatArray,
    eps: float,
) -> float:
    """Damping gain kappa_i of eqs. (44)-(45).

    kappa = ||Gamma_i J_sigma^+ gamma_hat_i - x_dot_i|| ||h_int_err + k_f u_f|| / d,
    d = ||s||^2 if ||s||^2 > eps else eps.

    Args:
        v_ref_minus_x_dot: (6,) Gamma_i J_sigma^+ gamma_hat_i - x_dot_i, the task-velocity error
            of (44) (v_ref_i without u_f_i, minus x_dot_i) [m/s; rad/s].
        h_int_err: (6,) h_int_d_i - h_int_hat_i [N; N m].
        u_f: (6,) the integral of (41).
        k_f: force gain of (41).
        s: (n,) velocity error q_sigma_dot - q_dot [m/s, rad/s].
        eps: floor of the denominator, > 0 [rad^2/s^2].

    Returns:
        kappa_i >= 0, multiplying s_i in (43) [N m s/rad].
    """
    s_sq = float(s.dot(s))
    denominator = s_sq if s_sq > eps else eps
    force_error = h_int_err + k_f * u_f
    numerator = math.sqrt(float(v_ref_minus_x_dot.dot(v_ref_minus_x_dot))) * math.sqrt(
        float(force_error.dot(force_error))
    )
    return numerator / denominator


def interaction_wrench(
    h_i: FloatArray,
    theta_i: FloatArray,
    N: int,
    h_int_d: FloatArray,
    k_f: float,
    u_f: FloatArray,
) -> FloatArray:
    """The wrench inside J_i^T(.) of eq. (43): (h_i + theta_i)/N + h_int_d_i + k_f u_f_i.

    The caller forms Delta_tau_i = J_i^T (this, in J_i's coordinates) + kappa_i s_i.

    Args:
        h_i: (6,) robot i's wrench on the object [N; N m].
        theta_i: (6,) observer estimate of sum_{j != i} h_j [N; N m].
        N: number of robots.
        h_int_d: (6,) desired internal wrench of robot i [N; N m].
        k_f: force gain of (41).
        u_f: (6,) the integral of (41).
    """
    return (h_i + theta_i) / N + h_int_d + k_f * u_f
