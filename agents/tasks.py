"""The task library: constant task Jacobians J_sigma (m x N p), sigma = J_sigma x, Section VII.

- centroid (46): sigma_1 = (1/N) sum_i x_i.
- relative (47)-(48): sigma_2 = [x_2 - x_1; x_3 - x_2; ...; x_N - x_{N-1}].
- stacked (49): [J_sigma_1; J_sigma_2; ...], e.g. [centroid; relative], square for any N.
- synchronization (Remark 7.1): J_sigma = I, with sigma_d = 1_N (x) a_d.
- rendezvous (Remark 7.1): relative, with sigma_d = 0.
- custom: any validated constant matrix.

Also the Moore-Penrose pseudo-inverse (computed once per task) and the motion/force compatibility
condition J_sigma h_int_d = 0 of Theorem 6.1.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from numpy.typing import NDArray

from coop.core.errors import ConfigError

FloatArray = NDArray[np.float64]

POSE_SIZE = 6  # p: position [m] + ZYX Euler angles [rad] of one end-effector (Section VII)
COMPATIBILITY_TOL = 1e-9  # [N, N m] largest |J_sigma h_int_d| accepted as zero


def _check_sizes(N: int, p: int, minimum_agents: int = 1) -> None:
    if isinstance(N, bool) or not isinstance(N, int) or N < minimum_agents:
        raise ConfigError(f"task: number of robots N must be an int >= {minimum_agents}, got {N!r}")
    if isinstance(p, bool) or not isinstance(p, int) or p < 1:
        raise ConfigError(f"task: state size p must be a positive int, got {p!r}")


def centroid(N: int, p: int = POSE_SIZE) -> FloatArray:
    """J_sigma,1 of eq. (46): (p, N p) = (1/N) [I_p ... I_p], the mean of the x_i."""
    _check_sizes(N, p)
    return np.kron(np.full((1, N), 1.0 / N), np.eye(p))


def relative(N: int, p: int = POSE_SIZE) -> FloatArray:
    """J_sigma,2 of eqs. (47)-(48): ((N - 1) p, N p), block row k is x_{k+1} - x_k."""
    _check_sizes(N, p, minimum_agents=2)
    difference = np.eye(N - 1, N, k=1) - np.eye(N - 1, N)
    # the casts: numpy's stubs type kron and pinv of float64 arrays as of any float dtype
    return cast(FloatArray, np.kron(difference, np.eye(p)))


def stacked(*blocks: FloatArray) -> FloatArray:
    """Eq. (49): the task blocks stacked vertically; they must share their column count."""
    if not blocks:
        raise ConfigError("task: stacked() needs at least one task Jacobian")
    if any(np.ndim(block) != 2 for block in blocks) or len({np.shape(b)[1] for b in blocks}) != 1:
        shapes = ", ".join(str(np.shape(block)) for block in blocks)
        raise ConfigError(f"task: stacked() needs 2-D blocks with equal columns, got {shapes}")
    return np.vstack(blocks).astype(float)


def synchronization(N: int, p: int = POSE_SIZE) -> FloatArray:
    """Remark 7.1: J_sigma = I_{Np}; with sigma_d = 1_N (x) a_d every x_i tracks a_d."""
    _check_sizes(N, p)
    return np.eye(N * p)


def rendezvous(N: int, p: int = POSE_SIZE) -> FloatArray:
    """Remark 7.1: the relative task (47), to be used with sigma_d = 0."""
    return relative(N, p)


def custom(J: FloatArray, N: int, p: int = POSE_SIZE) -> FloatArray:
    """Validate a user-given constant task Jacobian and return it as a float array.

    Args:
        J: (m, N p) matrix with finite entries and full row rank m (so J_sigma J_sigma^+ = I_m).
        N: number of robots.
        p: size of one robot's state.

    Raises:
        ConfigError: one line naming the first violated requirement.
    """
    _check_sizes(N, p)
    try:
        matrix = np.asarray(J, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError("custom task: J_sigma is not a numeric matrix") from None
    if matrix.ndim != 2:
        raise ConfigError(f"custom task: J_sigma must be 2-D, got {matrix.ndim}-D")
    if matrix.shape[1] != N * p or matrix.shape[0] < 1:
        raise ConfigError(
            f"custom task: J_sigma must be (m, {N * p}) with 1 <= m for N = {N}, p = {p}, "
            f"got {matrix.shape}"
        )
    if not np.all(np.isfinite(matrix)):
        raise ConfigError("custom task: J_sigma has non-finite entries")
    rank = int(np.linalg.matrix_rank(matrix))
    if rank < matrix.shape[0]:
        raise ConfigError(
            f"custom task: J_sigma has rank {rank} < {matrix.shape[0]} rows; "
            "it must have full row rank"
        )
    return matrix


def pseudo_inverse(J_sigma: FloatArray) -> FloatArray:
    """Moore-Penrose pseudo-inverse J_sigma^+ (N p, m); J_sigma is constant, so compute it once."""
    return cast(FloatArray, np.linalg.pinv(J_sigma))


def check_compatibility(
    J_sigma: FloatArray, h_int_d_stacked: FloatArray, tol: float = COMPATIBILITY_TOL
) -> None:
    """Theorem 6.1's motion/force compatibility: J_sigma h_int_d = 0.

    Args:
        J_sigma: (m, N p) task Jacobian.
        h_int_d_stacked: (N p,) desired internal wrenches of all robots, stacked [N, N m].
        tol: largest accepted |(J_sigma h_int_d)_k| [N, N m].

    Raises:
        ConfigError: one line with the residual when some |(J_sigma h_int_d)_k| > tol.
    """
    residual = J_sigma @ np.asarray(h_int_d_stacked, dtype=float)
    worst = float(np.max(np.abs(residual))) if residual.size else 0.0
    if not worst <= tol:
        raise ConfigError(
            f"motion/force compatibility violated: max |J_sigma h_int_d| = {worst:.6g} > "
            f"tol {tol:g} (residual norm {np.linalg.norm(residual):.6g}); the desired internal "
            "wrenches must lie in the null space of J_sigma"
        )
