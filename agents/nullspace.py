"""Secondary task: keep the arm joints away from their limits, eq. (50) as corrected in
docs/NOTES.md.

    H(q)     = sum_{l in mask} (q_l - q_mid_l)^2 / (q_max_l - q_min_l)^2
    q_mid    = (q_min + q_max) / 2
    q0_dot   = -k_n grad H(q)              (DESCENDS the cost; the paper prints no minus sign)
    q_n_dot  = (I - J^+ J) q0_dot          (the paper prints I - J^T J)
    q_n_ddot = d/dt q_n_dot = P_dot q0_dot + P q0_ddot,
               P = I - J^+ J,  P_dot = -(J^+_dot J + J^+ J_dot),  q0_ddot = -k_n Hess(H) q_dot

The Hessian of H is diagonal and constant: 2 mask_l / (q_max_l - q_min_l)^2. With J^+ J q0 and
its derivative evaluated as matrix-vector products, no n x n projector is formed.

`mask` selects the joints that carry the cost (the arm joints; the mobile-base joints are
excluded and may have infinite limits, which are then ignored).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coop.core.errors import ConfigError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class JointLimits:
    """Precomputed form of the joint-limit cost: H(q) = sum_l weight_l (q_l - q_mid_l)^2.

    Build once per robot with joint_limits(); null_space_velocity_from_limits then skips the
    per-call masking (about a dozen vector operations, ~13 us of a ~37 us call).

    Attributes:
        q_mid: (n,) mid-range (q_min + q_max) / 2 on the mask, finite off it [m, rad].
        weight: (n,) 1 / (q_max - q_min)^2 on the mask, 0 off it [1/rad^2, 1/m^2].
    """

    q_mid: FloatArray
    weight: FloatArray


def joint_limits(q_min: FloatArray, q_max: FloatArray, mask: BoolArray) -> JointLimits:
    """JointLimits for limits q_min < q_max (finite on the mask) [m, rad]; `mask` (n,) bool
    selects the joints in the cost. Off the mask the limits may be infinite or huge.

    Raises:
        ConfigError: if q_min >= q_max on a masked joint.
    """
    mask = np.asarray(mask, dtype=bool)
    # Off the mask, substitute the range [0, 1] so that huge or infinite limits never enter.
    lower = np.where(mask, q_min, 0.0)
    upper = np.where(mask, q_max, 1.0)
    span = upper - lower
    if not np.all(span > 0.0):
        raise ConfigError(
            "joint limits need q_min < q_max on the masked joints; "
            f"not at {np.flatnonzero(span <= 0.0).tolist()}"
        )
    q_mid = 0.5 * (lower + upper)
    weight = mask / (span * span)
    return JointLimits(q_mid=q_mid, weight=weight)


def joint_limit_cost(q: FloatArray, q_min: FloatArray, q_max: FloatArray, mask: BoolArray) -> float:
    """Cost H(q) of eq. (50) (dimensionless).

    Args:
        q: (n,) joint positions [m, rad].
        q_min, q_max: (n,) lower and upper joint limits [m, rad], finite where mask is True.
        mask: (n,) bool, True for the joints in the cost (the arm joints).
    """
    limits = joint_limits(q_min, q_max, mask)
    e = q - limits.q_mid
    return float(limits.weight @ (e * e))


def joint_limit_q0_dot(
    q: FloatArray, q_min: FloatArray, q_max: FloatArray, mask: BoolArray, k_n: float
) -> FloatArray:
    """Joint velocity q0_dot = -k_n grad H(q) that descends the joint-limit cost.

    Args:
        q, q_min, q_max, mask: as in joint_limit_cost.
        k_n: gain [rad^2/s for revolute joints: q0_dot is k_n times a gradient in 1/rad].

    Returns:
        (n,) q0_dot [rad/s, m/s]; zero off the mask.
    """
    limits = joint_limits(q_min, q_max, mask)
    return (-2.0 * k_n) * limits.weight * (q - limits.q_mid)


def null_space_velocity(
    J: FloatArray,
    J_pinv: FloatArray,
    J_dot: FloatArray,
    J_pinv_dot: FloatArray,
    q: FloatArray,
    q_dot: FloatArray,
    q_min: FloatArray,
    q_max: FloatArray,
    mask: BoolArray,
    k_n: float,
) -> tuple[FloatArray, FloatArray]:
    """Null-space velocity q_n_dot = (I - J^+ J) q0_dot and its exact time derivative.

    Args:
        J: (p, n) full-row-rank task Jacobian.
        J_pinv: (n, p) its right pseudo-inverse.
        J_dot: (p, n) its time derivative along the motion.
        J_pinv_dot: (n, p) time derivative of J_pinv (agents.linalg.right_pinv_dot).
        q: (n,) joint positions [m, rad].
        q_dot: (n,) joint velocities of the motion along which q_n_ddot is taken [m/s, rad/s].
        q_min, q_max, mask, k_n: as in joint_limit_q0_dot.

    Returns:
        (q_n_dot, q_n_ddot): (n,) [m/s, rad/s] and (n,) [m/s^2, rad/s^2], with J q_n_dot = 0.
    """
    return null_space_velocity_from_limits(
        J, J_pinv, J_dot, J_pinv_dot, q, q_dot, joint_limits(q_min, q_max, mask), k_n
    )


def null_space_velocity_from_limits(
    J: FloatArray,
    J_pinv: FloatArray,
    J_dot: FloatArray,
    J_pinv_dot: FloatArray,
    q: FloatArray,
    q_dot: FloatArray,
    limits: JointLimits,
    k_n: float,
) -> tuple[FloatArray, FloatArray]:
    """null_space_velocity with the limits precomputed by joint_limits() (the per-step form)."""
    gain = (-2.0 * k_n) * limits.weight  # q0_dot = gain (q - q_mid); its Jacobian is diag(gain)
    q0_dot = gain * (q - limits.q_mid)
    q0_ddot = gain * q_dot
    J_q0 = J.dot(q0_dot)  # ndarray.dot: ~1 us on these sizes against ~2 us for @
    qn_dot = q0_dot - J_pinv.dot(J_q0)
    qn_ddot = q0_ddot - J_pinv.dot(J.dot(q0_ddot) + J_dot.dot(q0_dot)) - J_pinv_dot.dot(J_q0)
    return qn_dot, qn_ddot
