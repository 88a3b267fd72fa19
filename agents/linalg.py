"""Right pseudo-inverse of a full-row-rank Jacobian and its exact time derivative.

For J in R^{p x n}, p <= n, rank p (Assumption 3.2 of the paper: no singular configurations),

    J^+      = J^T (J J^T)^{-1}
    d/dt J^+ = J_dot^T A^{-1} - J^+ (J_dot J^T + J J_dot^T) A^{-1},   A = J J^T,

obtained by differentiating A^{-1}: d/dt A^{-1} = -A^{-1} A_dot A^{-1}. Since
(J^+)^T J^+ = A^{-1} J J^T A^{-1} = A^{-1}, the derivative needs no second factorisation.
Equivalently d/dt J^+ = -J^+ J_dot J^+ + (I - J^+ J) J_dot^T A^{-1}: the second term lies in the
null space of J and is what a "row-space only" differentiation misses.

A Cholesky solve (Eigen's LLT through eigenpy, which Pinocchio ships) is used instead of
np.linalg.pinv (an SVD, ~80 us here) or np.linalg.solve (~14 us, mostly numpy's wrapper): about
4 us on a 6 x 8 matrix, and exact for full row rank. Near a singularity both are
ill-conditioned; this module does not regularise (the caller keeps away from singularities,
eq. (50)). Products use ndarray.dot, ~1 us on these sizes against ~2 us for the @ operator.
"""

from __future__ import annotations

import eigenpy
import numpy as np
from numpy.typing import NDArray

from coop.core.errors import SingularityError

FloatArray = NDArray[np.float64]

_SUCCESS = eigenpy.ComputationInfo.Success
RANK_DEFICIENT = (
    "rank-deficient Jacobian (J J^T is not positive definite: a singular configuration)"
)


def right_pinv(J: FloatArray) -> FloatArray:
    """Right pseudo-inverse J^+ = J^T (J J^T)^{-1} of a full-row-rank matrix.

    Args:
        J: (p, n) matrix with p <= n and rank p (e.g. a task Jacobian, [m/rad] or [-]).

    Returns:
        (n, p) matrix J^+ with J J^+ = I_p; it equals the Moore-Penrose pseudo-inverse.

    Raises:
        SingularityError: if J J^T is not positive definite (J rank deficient).
    """
    # (J J^T)^{-1} is symmetric, so J^+ = (solve(J J^T, J))^T.
    llt = eigenpy.LLT(J.dot(J.T))
    if llt.info() != _SUCCESS:
        raise SingularityError(RANK_DEFICIENT)
    return llt.solve(J).T


def right_pinv_dot(J: FloatArray, J_pinv: FloatArray, J_dot: FloatArray) -> FloatArray:
    """Exact time derivative of the right pseudo-inverse of a full-row-rank matrix J(t).

    Args:
        J: (p, n) full-row-rank matrix at time t.
        J_pinv: (n, p) its right pseudo-inverse, right_pinv(J).
        J_dot: (p, n) time derivative of J at t [units of J per second].

    Returns:
        (n, p) matrix d/dt J^+ = (J_dot^T - J^+ (J_dot J^T + J J_dot^T)) (J J^T)^{-1}
        [units of J^+ per second].
    """
    A_inv = J_pinv.T.dot(J_pinv)  # = (J J^T)^{-1} for full row rank
    D = J_dot.dot(J.T)
    return (J_dot.T - J_pinv.dot(D + D.T)).dot(A_inv)
