"""The one module that converts orientation conventions.

- Rotation matrices R (3x3) map body-frame vectors to the world frame.
- Quaternions are (w, x, y, z), MuJoCo's order.
- Euler angles are ZYX, ordered as in the paper's x_i = [p; phi_1, phi_2, phi_3]:
  R = Rz(phi_1) Ry(phi_2) Rx(phi_3). The representation is singular at phi_2 = +-pi/2.
- T(phi) maps Euler-angle rates to the world-frame angular velocity: omega = T(phi) phi_dot.

The functions of single angles work on Python floats (math, tolist) and build their array once:
numpy's per-call overhead on 3-vectors (~1 us per operation) dominates their cost otherwise.
"""

from __future__ import annotations

import math

import numpy as np

_TWO_PI = 2.0 * math.pi


def euler_zyx_from_matrix(R: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
    """ZYX Euler angles [phi_1 (about z), phi_2 (about y), phi_3 (about x)] of R [rad].

    With `near`, each angle is the one equal to it modulo 2 pi within pi of `near`, as
    unwrap_near(euler_zyx_from_matrix(R), near)."""
    (r00, _, _), (r10, _, _), (r20, r21, r22) = np.asarray(R, dtype=float).tolist()
    phi = (math.atan2(r10, r00), math.atan2(-r20, math.hypot(r21, r22)), math.atan2(r21, r22))
    if near is not None:
        return np.array(list(map(_unwrap, phi, np.asarray(near, dtype=float).tolist())))
    return np.array(list(phi))


def matrix_from_euler_zyx(phi: np.ndarray) -> np.ndarray:
    """R = Rz(phi_1) Ry(phi_2) Rx(phi_3)."""
    c1, c2, c3 = np.cos(phi)
    s1, s2, s3 = np.sin(phi)
    return np.array(
        [
            [c1 * c2, c1 * s2 * s3 - s1 * c3, c1 * s2 * c3 + s1 * s3],
            [s1 * c2, s1 * s2 * s3 + c1 * c3, s1 * s2 * c3 - c1 * s3],
            [-s2, c2 * s3, c2 * c3],
        ]
    )


def unwrap_near(phi: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The angles equal to `phi` modulo 2 pi that lie within pi of `reference`, so that an
    Euler-angle trajectory stays continuous across the +-pi cut."""
    return np.array(
        list(
            map(
                _unwrap,
                np.asarray(phi, dtype=float).tolist(),
                np.asarray(reference, dtype=float).tolist(),
            )
        )
    )


def _unwrap(angle: float, reference: float) -> float:
    return reference + (angle - reference + math.pi) % _TWO_PI - math.pi


def euler_zyx_along(R: np.ndarray, near: np.ndarray) -> np.ndarray:
    """(steps, N, 3) euler_zyx_from_matrix(R[j, k], near=phi[j - 1, k]) of rotations R
    (steps, N, 3, 3), phi[-1] = `near` (N, 3): each robot's angles along a block of steps, each
    unwrapped near the previous one; the same math on the same floats (that function's ~4 us of
    array handling per call, once per block)."""
    out = []
    for rotations, (n1, n2, n3) in zip(R.swapaxes(0, 1).tolist(), near.tolist(), strict=True):
        phis = []
        for (r00, _, _), (r10, _, _), (r20, r21, r22) in rotations:
            n1 = _unwrap(math.atan2(r10, r00), n1)
            n2 = _unwrap(math.atan2(-r20, math.hypot(r21, r22)), n2)
            n3 = _unwrap(math.atan2(r21, r22), n3)
            phis.append((n1, n2, n3))
        out.append(phis)
    return np.array(out).swapaxes(0, 1)


def euler_rate_matrix(phi: np.ndarray) -> np.ndarray:
    """T(phi) with omega = T(phi) phi_dot, for ZYX angles."""
    c1, s1, c2, s2 = _cos_sin_12(phi)
    return np.array([[0.0, -s1, c1 * c2], [0.0, c1, s1 * c2], [1.0, 0.0, -s2]])


def euler_rate_matrix_inv(phi: np.ndarray) -> np.ndarray:
    """T(phi)^-1 in closed form (np.linalg.inv costs ~15 us on a 3x3; this ~2 us)."""
    c1, s1, c2, s2 = _cos_sin_12(phi)
    return np.array([[c1 * s2 / c2, s1 * s2 / c2, 1.0], [-s1, c1, 0.0], [c1 / c2, s1 / c2, 0.0]])


def euler_rate_matrix_inv_stacked(phi: np.ndarray) -> np.ndarray:
    """(..., 3, 3) euler_rate_matrix_inv of every phi (..., 3): its closed form elementwise
    (cos and sin by math, as there), bit for bit."""
    c1, s1, c2, s2 = (
        np.array([f(a) for a in angles]).reshape(phi.shape[:-1])
        for f, angles in (
            (math.cos, phi[..., 0].ravel().tolist()),
            (math.sin, phi[..., 0].ravel().tolist()),
            (math.cos, phi[..., 1].ravel().tolist()),
            (math.sin, phi[..., 1].ravel().tolist()),
        )
    )
    out = np.zeros((*phi.shape[:-1], 3, 3))
    out[..., 0, 0] = c1 * s2 / c2
    out[..., 0, 1] = s1 * s2 / c2
    out[..., 0, 2] = 1.0
    out[..., 1, 0] = -s1
    out[..., 1, 1] = c1
    out[..., 2, 0] = c1 / c2
    out[..., 2, 1] = s1 / c2
    return out


def euler_rate_matrix_inv_dot(phi: np.ndarray, phi_dot: np.ndarray) -> np.ndarray:
    """d/dt T(phi)^-1 along phi_dot, in closed form (= -T^-1 T_dot T^-1)."""
    c1, s1, c2, s2 = _cos_sin_12(phi)
    d1, d2 = float(phi_dot[0]), float(phi_dot[1])
    tan2, sec2 = s2 / c2, 1.0 / c2
    d_sec2 = sec2 * tan2 * d2  # d/dt sec(phi_2)
    d_tan2 = sec2 * sec2 * d2  # d/dt tan(phi_2)
    return np.array(
        [
            [c1 * d_tan2 - s1 * tan2 * d1, s1 * d_tan2 + c1 * tan2 * d1, 0.0],
            [-c1 * d1, -s1 * d1, 0.0],
            [c1 * d_sec2 - s1 * sec2 * d1, s1 * d_sec2 + c1 * sec2 * d1, 0.0],
        ]
    )


def euler_rate_matrix_dot(phi: np.ndarray, phi_dot: np.ndarray) -> np.ndarray:
    """d/dt T(phi) along phi_dot."""
    c1, s1, c2, s2 = _cos_sin_12(phi)
    d1, d2 = float(phi_dot[0]), float(phi_dot[1])
    return np.array(
        [
            [0.0, -c1 * d1, -s1 * c2 * d1 - c1 * s2 * d2],
            [0.0, -s1 * d1, c1 * c2 * d1 - s1 * s2 * d2],
            [0.0, 0.0, -c2 * d2],
        ]
    )


def _cos_sin_12(phi: np.ndarray) -> tuple[float, float, float, float]:
    """cos phi_1, sin phi_1, cos phi_2, sin phi_2: all that T(phi) depends on."""
    phi_1, phi_2 = float(phi[0]), float(phi[1])
    return math.cos(phi_1), math.sin(phi_1), math.cos(phi_2), math.sin(phi_2)


def matrix_from_quat(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = quat_wxyz / np.linalg.norm(quat_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's method)."""
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array(
            [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
        )
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array(
            [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
        )
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array(
            [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
        )
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array(
            [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
        )
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q
