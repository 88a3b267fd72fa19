"""Layer 0: distributed estimate of the task reference zeta_d, eqs. (14)-(15).

zeta_d = sigma_d_dot + k_sigma sigma_d is known only to the robots with b_i = 1. Every robot
integrates a double integrator (zeta_hat_i, zeta_hat_dot_i) driven by

    u_i = k1 sign[sum_j a_ij (zeta_hat_dot_j - zeta_hat_dot_i) + b_i (zeta_d_dot - zeta_hat_dot_i)]
        + k2 sig^0.5[sum_j a_ij (zeta_hat_j - zeta_hat_i) + b_i (zeta_d - zeta_hat_i)]

with the docs/NOTES.md correction: the sign() term is the velocity-consensus term and uses the
derivatives, so neighbours exchange both zeta_hat_j and zeta_hat_dot_j.

Behaviour worth knowing (measured in tests/agents/test_reference.py): the sign() term acts like dry
friction on the position-level error. Whenever |zeta_d_ddot - k2 sig^0.5(e)| <= k1 componentwise,
the Filippov solution can slide on e_dot = 0 with a constant e != 0, so zeta_hat stops in a band
of size about ((k1 + sup|zeta_d_ddot|) / k2)^2 rather than at zeta_d. A large k2 / k1 ratio makes
the band small. In discrete time zeta_hat_dot chatters by a few k1 dt. A boundary layer
(clip(e / boundary_layer, -1, 1) in place of sign(e)) removes both the chattering and the stiction.

The printed law is delay-fragile: with each neighbour's state d steps old, the sig^0.5 spring (of
unbounded gain near e = 0) feeds energy into an oscillation that the damping, capped at k1 by the
sign(), cannot take out (case 2 is lost from a constant 5 ms on every estimate link). Two
delay-robust laws are offered beside it (Gains.reference_law; docs/NOTES.md, layer 0):

    paper    u_i = k1 sign(e_v) + k2 sig^0.5(e_p)                       (15) as printed
    damped   u_i = k1 sign(e_v) + k2 sig^0.5(e_p) + k_d e_v             (15) + linear damping
    linear   u_i = k_p e_p + k_d e_v                                    second-order consensus

with e_v = sum_j a_ij (zeta_hat_dot_j - zeta_hat_dot_i) + b_i (zeta_d_dot - zeta_hat_dot_i) and
e_p = sum_j a_ij (zeta_hat_j - zeta_hat_i) + b_i (zeta_d - zeta_hat_i): the robot's own state
current, its neighbours' as received.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coop.core.config import ReferenceLaw

FloatArray = NDArray[np.float64]

SIG_EXPONENT = 0.5  # the exponent of sig(.)^0.5 in eq. (15)


@dataclass(frozen=True)
class ReferenceState:
    """One robot's estimate of the task reference.

    Attributes:
        zeta_hat: (m,) estimate of zeta_d [units of sigma per second].
        zeta_hat_dot: (m,) estimate of zeta_d_dot [units of sigma per second^2].
    """

    zeta_hat: FloatArray
    zeta_hat_dot: FloatArray

    def __post_init__(self) -> None:
        if self.zeta_hat.ndim != 1 or self.zeta_hat.shape != self.zeta_hat_dot.shape:
            raise ValueError(
                f"zeta_hat {self.zeta_hat.shape} and zeta_hat_dot {self.zeta_hat_dot.shape} "
                "must be 1-D of equal length"
            )

    @classmethod
    def zeros(cls, m: int) -> ReferenceState:
        """The estimate at rest at the origin, in R^m x R^m."""
        return cls(zeta_hat=np.zeros(m), zeta_hat_dot=np.zeros(m))


def sig(x: FloatArray, exponent: float) -> FloatArray:
    """Componentwise sig(x)^a = sign(x) |x|^a."""
    # sqrt is several times faster than a float power, and 0.5 is the exponent eq. (15) uses.
    magnitude = np.sqrt(np.abs(x)) if exponent == SIG_EXPONENT else np.abs(x) ** exponent
    return np.copysign(magnitude, x)


def reference_input(
    own: ReferenceState,
    neighbour_zeta_hat: FloatArray,
    neighbour_zeta_hat_dot: FloatArray,
    leader_reference: tuple[FloatArray, FloatArray] | None,
    k1: float,
    k2: float,
    boundary_layer: float = 0.0,
    law: ReferenceLaw = "paper",
    k_d: float = 0.0,
    k_p: float = 0.0,
) -> FloatArray:
    """The input u_i of layer 0 (eq. (15) for law "paper"), with a_ij = 1 for every neighbour j.

    Args:
        own: this robot's state (zeta_hat_i, zeta_hat_dot_i).
        neighbour_zeta_hat: (n_neighbours, m) the neighbours' zeta_hat_j (n_neighbours may be 0).
        neighbour_zeta_hat_dot: (n_neighbours, m) the neighbours' zeta_hat_dot_j.
        leader_reference: (zeta_d, zeta_d_dot), each (m,), when b_i = 1; None when b_i = 0.
        k1: gain of the sign() velocity-consensus term [units of sigma per second^3].
        k2: gain of the sig^0.5 position-consensus term [units of sigma^0.5 per second^2.5].
        boundary_layer: 0 for the paper's sign(); phi > 0 replaces sign(e) by clip(e / phi, -1, 1)
            [units of zeta_hat_dot].
        law: "paper" (15), "damped" ((15) + k_d e_v) or "linear" (k_p e_p + k_d e_v; k1, k2 and
            boundary_layer unused).
        k_d: linear damping on the velocity-consensus error e_v, laws damped and linear [1/s].
        k_p: gain on the position-consensus error e_p, law linear [1/s^2].

    Returns:
        (m,) u_i = zeta_hat_ddot_i [units of sigma per second^3].
    """
    return reference_input_from_sums(
        own,
        neighbour_zeta_hat.sum(axis=0),
        neighbour_zeta_hat_dot.sum(axis=0),
        neighbour_zeta_hat.shape[0],
        leader_reference,
        k1,
        k2,
        boundary_layer,
        law,
        k_d,
        k_p,
    )


def consensus_errors(
    own: ReferenceState,
    zeta_hat_sum: FloatArray,
    zeta_hat_dot_sum: FloatArray,
    n_neighbours: int,
    leader_reference: tuple[FloatArray, FloatArray] | None,
) -> tuple[FloatArray, FloatArray]:
    """(e_v, e_p), each (m,): the velocity- and position-consensus errors of layer 0,
    e_v = sum_j (zeta_hat_dot_j - zeta_hat_dot_i) + b_i (zeta_d_dot - zeta_hat_dot_i) and
    e_p = sum_j (zeta_hat_j - zeta_hat_i) + b_i (zeta_d - zeta_hat_i), from the neighbours'
    sums [units of zeta_hat_dot, of zeta_hat]."""
    # sum_j a_ij (v_j - v_i) + b_i (v_d - v_i) = sum_j v_j + b_i v_d - (n_neighbours + b_i) v_i
    weight = n_neighbours
    velocity_error = zeta_hat_dot_sum
    position_error = zeta_hat_sum
    if leader_reference is not None:
        zeta_d, zeta_d_dot = leader_reference
        velocity_error = velocity_error + zeta_d_dot
        position_error = position_error + zeta_d
        weight += 1
    velocity_error = velocity_error - weight * own.zeta_hat_dot
    position_error = position_error - weight * own.zeta_hat
    return velocity_error, position_error


def reference_input_from_sums(
    own: ReferenceState,
    zeta_hat_sum: FloatArray,
    zeta_hat_dot_sum: FloatArray,
    n_neighbours: int,
    leader_reference: tuple[FloatArray, FloatArray] | None,
    k1: float,
    k2: float,
    boundary_layer: float = 0.0,
    law: ReferenceLaw = "paper",
    k_d: float = 0.0,
    k_p: float = 0.0,
) -> FloatArray:
    """reference_input given only sum_j zeta_hat_j, sum_j zeta_hat_dot_j (each (m,)) and the
    number of neighbours: all that layer 0 needs of them (the per-step form)."""
    velocity_error, position_error = consensus_errors(
        own, zeta_hat_sum, zeta_hat_dot_sum, n_neighbours, leader_reference
    )
    if law == "linear":
        return k_p * position_error + k_d * velocity_error
    if boundary_layer > 0.0:
        switching = (velocity_error / boundary_layer).clip(-1.0, 1.0)
    else:
        switching = np.sign(velocity_error)
    u = k1 * switching + k2 * sig(position_error, SIG_EXPONENT)
    if law == "damped":
        return u + k_d * velocity_error
    if law != "paper":
        raise ValueError(f"unknown reference law {law!r} (valid: paper, damped, linear)")
    return u


def reference_step(own: ReferenceState, u: FloatArray, dt: float) -> ReferenceState:
    """Advance the double integrator (14) by one explicit-Euler step of length dt [s].

    zeta_hat += dt * zeta_hat_dot (the value before the step); zeta_hat_dot += dt * u. Both
    updates use the state at the start of the step, so a robot's step depends only on what it
    and its neighbours published at that step.
    """
    return ReferenceState(
        zeta_hat=own.zeta_hat + dt * own.zeta_hat_dot,
        zeta_hat_dot=own.zeta_hat_dot + dt * u,
    )


def zeta_reference(
    sigma_d: FloatArray,
    sigma_d_dot: FloatArray,
    sigma_d_ddot: FloatArray,
    k_sigma: float,
) -> tuple[FloatArray, FloatArray]:
    """The reference the leaders know: zeta_d = sigma_d_dot + k_sigma sigma_d and its derivative.

    Args:
        sigma_d, sigma_d_dot, sigma_d_ddot: (m,) desired task value and its first two time
            derivatives [units of sigma, per second, per second^2].
        k_sigma: task gain [1/s].

    Returns:
        (zeta_d, zeta_d_dot) = (sigma_d_dot + k_sigma sigma_d, sigma_d_ddot + k_sigma sigma_d_dot).
    """
    return sigma_d_dot + k_sigma * sigma_d, sigma_d_ddot + k_sigma * sigma_d_dot
