"""The controller step compiled with numba: the same equations as agents.controller's numpy
step (the readable reference), as four @njit kernels around the Pinocchio calls, which stay in
Python.

    prior_torque      the torque the Kalman prediction feeds the prior model (agents/estimator.py)
    [pin.aba]
    kalman_correct    the joint-state estimate of step k
    [pin kinematics: joint Jacobians and their time variation, the frame placement]
    control           kinematics in the paper's coordinates, layers 0 (its input:
                      reference_input_from_sums, under Gains.reference_law) and 1, the wrench
                      shift, the interaction estimator and regulator, J^+, its derivative, the
                      null space, the reference joint motion and s: everything before the
                      regressor
    [pin.computeJointTorqueRegressor x 2 (the Slotine-Li regressor), x 1 (gravity, telemetry)]
    finish            the torque, the adaptation, the telemetry's norms

Each kernel is the numpy code's formula written as loops (numba has no LAPACK here without
SciPy; the 6 x 6 Cholesky of J J^T is written out). The numpy step uses BLAS, whose summation
order differs: the two backends agree to rounding (tests/agents/test_compiled.py: 1e-12 step by
step on recorded inputs), not bit for bit; each backend is deterministic, so a run's distributed
and in-process hashes are equal per backend.

The kernels are compiled on first use and cached on disk (numba's cache=True: next to this file,
or under NUMBA_CACHE_DIR); `warm()` compiles them ahead (the launcher calls it once before it
spawns agents, the docker image at build). If numba cannot be imported or a kernel cannot be
compiled, `available()` is False with the reason, and the controller falls back to numpy with
one warning (agents.controller.resolve_backend).
"""

from __future__ import annotations

import math
import os
import threading
import warnings
from collections.abc import Callable
from types import ModuleType
from typing import Any, Literal

import numpy as np

from coop.core.errors import ConfigError
from coop.model import trajectory

Backend = Literal["numpy", "numba"]
BACKENDS: tuple[Backend, ...] = ("numpy", "numba")
BACKEND_ENV = "COOP_BACKEND"  # overrides the default backend (numba) of a run
SUM_SCALE = 1.0 / (2.0 * math.sqrt(2.0))  # agents.regressor: (v + w) / (2 sqrt 2)

# Layout of the scalar parameters passed to `control` as one float array (one argument, not ten).
P_K1, P_K2, P_BOUNDARY, P_K_O, P_K_SIGMA, P_K_N, P_K_F, P_EPS, P_K_MOMENTUM, P_DT = range(10)
P_MASS, P_N_AGENTS, P_N_NEIGHBOURS, P_INDEX, P_INTERACTING, P_LEADER = range(10, 16)
P_LAW, P_K_D, P_K_P = range(16, 19)  # layer 0's law (a code below) and its linear gains
P_SIZE = 19
# Gains.reference_law as the float the kernels read at P_LAW
LAW_PAPER, LAW_DAMPED, LAW_LINEAR = 0.0, 1.0, 2.0
REFERENCE_LAW_CODES = {"paper": LAW_PAPER, "damped": LAW_DAMPED, "linear": LAW_LINEAR}


# Helpers the kernels call; kernels() compiles them first (numba resolves a kernel's callees
# among the module's globals when it compiles it).
HELPERS = (
    "_smoothstep7",
    "_unwrap",
    "_matvec",
    "_matvec_t",
    "_matmul",
    "_matmul_nt",
    "_matmul_tn",
    "_right_pinv",
    "control_layout",
    "reference_input_from_sums",
)
# Helpers that mirror one numpy function each, which kernels() also returns (their tests call
# them alone, as tests/agents/test_compiled.py does)
MIRRORS = ("reference_input_from_sums",)
_smoothstep7 = trajectory.smoothstep7


def piecewise_zeta(t, k_sigma, sigma0, t0, duration, delta):  # type: ignore[no-untyped-def]
    """[zeta_d; zeta_d_dot] of coop.model.trajectory.PiecewiseReference(t) (its `arrays()`), as
    agents.reference.zeta_reference forms them."""
    m = sigma0.shape[0]
    sigma = sigma0.copy()
    sigma_dot = np.zeros(m)
    sigma_ddot = np.zeros(m)
    for k in range(t0.shape[0]):
        T = duration[k]
        s, ds, dds = _smoothstep7((t - t0[k]) / T)
        for r in range(m):
            sigma[r] += delta[k, r] * s
            sigma_dot[r] += delta[k, r] * (ds / T)
            sigma_ddot[r] += delta[k, r] * (dds / T**2)
    out = np.empty(2 * m)
    out[:m] = sigma_dot + k_sigma * sigma
    out[m:] = sigma_ddot + k_sigma * sigma_dot
    return out


def prior_torque(tau_prev, effort, friction, q_dot_prev, J_tool, wrench_tool):  # type: ignore[no-untyped-def]
    """clip(tau, +-effort) - F_hat q_dot - J_tool^T wrench_tool (agents.estimator.PriorDynamics)."""
    nv = tau_prev.shape[0]
    out = np.empty(nv)
    for j in range(nv):
        t = min(max(tau_prev[j], -effort[j]), effort[j])
        t = t - friction[j] * q_dot_prev[j]
        acc = 0.0
        for r in range(6):
            acc += J_tool[r, j] * wrench_tool[r]
        out[j] = t - acc
    return out


def kalman_correct(q_prev, q_dot_prev, d_prev, a_model, dt, L, q, q_dot):  # type: ignore[no-untyped-def]
    """The Kalman step of agents.estimator.JointStateEstimator.step per joint: predict with
    (A, B) of joint_model(dt) and the acceleration a_model, correct with gain L (nv, 3, 2).
    Returns [q; q_dot; d] (3 nv,)."""
    nv = q.shape[0]
    out = np.empty(3 * nv)
    q_post = out[:nv]
    q_dot_post = out[nv : 2 * nv]
    d_post = out[2 * nv :]
    half_dt2 = 0.5 * dt * dt
    for j in range(nv):
        x0 = q_prev[j] + dt * q_dot_prev[j] + half_dt2 * d_prev[j]
        x1 = q_dot_prev[j] + dt * d_prev[j]
        x2 = d_prev[j]
        x0 += half_dt2 * a_model[j]
        x1 += dt * a_model[j]
        e0 = q[j] - x0
        e1 = q_dot[j] - x1
        q_post[j] = x0 + (L[j, 0, 0] * e0 + L[j, 0, 1] * e1)
        q_dot_post[j] = x1 + (L[j, 1, 0] * e0 + L[j, 1, 1] * e1)
        d_post[j] = x2 + (L[j, 2, 0] * e0 + L[j, 2, 1] * e1)
    return out


def _unwrap(angle, reference):  # type: ignore[no-untyped-def]
    return reference + (angle - reference + math.pi) % (2.0 * math.pi) - math.pi


def _matvec(A, x):  # type: ignore[no-untyped-def]
    rows, cols = A.shape
    y = np.empty(rows)
    for r in range(rows):
        acc = 0.0
        for c in range(cols):
            acc += A[r, c] * x[c]
        y[r] = acc
    return y


def _matvec_t(A, x):  # type: ignore[no-untyped-def]
    """A^T x."""
    rows, cols = A.shape
    y = np.zeros(cols)
    for r in range(rows):
        xr = x[r]
        for c in range(cols):
            y[c] += A[r, c] * xr
    return y


def _matmul(A, B):  # type: ignore[no-untyped-def]
    """A B (numba's @ needs SciPy's BLAS, which is not a dependency)."""
    rows, inner = A.shape
    cols = B.shape[1]
    C = np.zeros((rows, cols))
    for r in range(rows):
        for k in range(inner):
            a = A[r, k]
            for c in range(cols):
                C[r, c] += a * B[k, c]
    return C


def _matmul_nt(A, B):  # type: ignore[no-untyped-def]
    """A B^T."""
    rows, inner = A.shape
    cols = B.shape[0]
    C = np.empty((rows, cols))
    for r in range(rows):
        for c in range(cols):
            acc = 0.0
            for k in range(inner):
                acc += A[r, k] * B[c, k]
            C[r, c] = acc
    return C


def _matmul_tn(A, B):  # type: ignore[no-untyped-def]
    """A^T B."""
    inner, rows = A.shape
    cols = B.shape[1]
    C = np.zeros((rows, cols))
    for k in range(inner):
        for r in range(rows):
            a = A[k, r]
            for c in range(cols):
                C[r, c] += a * B[k, c]
    return C


def _right_pinv(J):  # type: ignore[no-untyped-def]
    """J^+ = J^T (J J^T)^-1 by a Cholesky factorisation of J J^T (agents.linalg.right_pinv);
    a zero-size result (0, 0) if J J^T is not positive definite."""
    p, n = J.shape
    A = _matmul_nt(J, J)
    Lc = np.zeros((p, p))
    for i in range(p):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= Lc[i, k] * Lc[j, k]
            if i == j:
                if not acc > 0.0:
                    return np.empty((0, 0))
                Lc[i, i] = math.sqrt(acc)
            else:
                Lc[i, j] = acc / Lc[j, j]
    # Solve (L L^T) X = J for X (p, n), column by column; J^+ = X^T.
    X = np.empty((p, n))
    y = np.empty(p)
    for c in range(n):
        for i in range(p):
            acc = J[i, c]
            for k in range(i):
                acc -= Lc[i, k] * y[k]
            y[i] = acc / Lc[i, i]
        for i in range(p - 1, -1, -1):
            acc = y[i]
            for k in range(i + 1, p):
                acc -= Lc[k, i] * X[k, c]
            X[i, c] = acc / Lc[i, i]
    return X.T.copy()


def reference_input_from_sums(  # type: ignore[no-untyped-def]
    params, zeta_hat, zeta_hat_dot, zeta_hat_sum, zeta_hat_dot_sum, zeta_ref
):
    """agents.reference.reference_input_from_sums: layer 0's input u_i (m,) under the law at
    params[P_LAW], from the neighbours' sums (m,) and, for a leader (params[P_LEADER] != 0),
    zeta_ref = [zeta_d; zeta_d_dot] (2 m,) (zeros otherwise)."""
    k1 = params[P_K1]
    k2 = params[P_K2]
    boundary = params[P_BOUNDARY]
    law = params[P_LAW]
    k_d = params[P_K_D]
    k_p = params[P_K_P]
    leader = params[P_LEADER] != 0.0
    m = zeta_hat.shape[0]
    weight = params[P_N_NEIGHBOURS] + (1.0 if leader else 0.0)
    u_zeta = np.empty(m)
    for r in range(m):
        ve = zeta_hat_dot_sum[r]
        pe = zeta_hat_sum[r]
        if leader:
            ve = ve + zeta_ref[m + r]
            pe = pe + zeta_ref[r]
        ve = ve - weight * zeta_hat_dot[r]
        pe = pe - weight * zeta_hat[r]
        if law == LAW_LINEAR:
            u_zeta[r] = k_p * pe + k_d * ve
            continue
        if boundary > 0.0:
            sw = min(max(ve / boundary, -1.0), 1.0)
        else:
            sw = 0.0 if ve == 0.0 else math.copysign(1.0, ve)
        u_zeta[r] = k1 * sw + k2 * math.copysign(math.sqrt(abs(pe)), pe)
        if law == LAW_DAMPED:
            u_zeta[r] = u_zeta[r] + k_d * ve
    return u_zeta


def control(  # type: ignore[no-untyped-def]
    params,
    q,
    q_dot,
    T_world_frame,
    J_geo,
    J_geo_dot,
    phi_prev,
    x_hat,
    x_hat_sum,
    zeta_hat,
    zeta_hat_dot,
    zeta_hat_sum,
    zeta_hat_dot_sum,
    zeta_ref,
    J_sigma,
    J_sigma_pinv,
    task_rows,
    p_frame_tool,
    wrench_tool,
    inertia_body,
    w_gravity,
    momentum_state,
    h_int_d,
    u_f,
    q_mid,
    limit_weight,
):
    """Everything of agents.controller.Agent.step before the regressor (see there).

    zeta_ref: (2 m,) [zeta_d; zeta_d_dot] (leaders; zeros otherwise). momentum_state: (18,)
    [integral, theta, momentum0] of the momentum observer, or (0,) before its first step.
    Returns (out, kappa, pinv_ok, screen): out holds the arrays of control_layout (one array:
    each returned array costs ~0.7 us of boxing), screen the sum of kappa and the squares of
    out (not finite: some output is NaN or inf)."""
    k_o = params[P_K_O]
    k_sigma = params[P_K_SIGMA]
    k_n = params[P_K_N]
    k_f = params[P_K_F]
    eps = params[P_EPS]
    K = params[P_K_MOMENTUM]
    dt = params[P_DT]
    n_agents = params[P_N_AGENTS]
    n_neighbours = params[P_N_NEIGHBOURS]
    index = int(params[P_INDEX])
    interacting = params[P_INTERACTING] != 0.0
    nv = q.shape[0]

    # End-effector kinematics (agents.kinematics.EndEffectorKinematics.update).
    r00 = T_world_frame[0, 0]
    r10 = T_world_frame[1, 0]
    r20 = T_world_frame[2, 0]
    r21 = T_world_frame[2, 1]
    r22 = T_world_frame[2, 2]
    phi = np.empty(3)
    phi[0] = _unwrap(math.atan2(r10, r00), phi_prev[0])
    phi[1] = _unwrap(math.atan2(-r20, math.hypot(r21, r22)), phi_prev[1])
    phi[2] = _unwrap(math.atan2(r21, r22), phi_prev[2])
    twist = _matvec(J_geo, q_dot)
    c1 = math.cos(phi[0])
    s1 = math.sin(phi[0])
    c2 = math.cos(phi[1])
    s2 = math.sin(phi[1])
    E = np.eye(6)  # blkdiag(I_3, T^-1) (coop.core.rotations.euler_rate_matrix_inv)
    E[3, 3] = c1 * s2 / c2
    E[3, 4] = s1 * s2 / c2
    E[3, 5] = 1.0
    E[4, 3] = -s1
    E[4, 4] = c1
    E[4, 5] = 0.0
    E[5, 3] = c1 / c2
    E[5, 4] = s1 / c2
    E[5, 5] = 0.0
    x_dot = _matvec(E, twist)
    d1 = x_dot[3]
    d2 = x_dot[4]
    tan2 = s2 / c2
    sec2 = 1.0 / c2
    d_sec2 = sec2 * tan2 * d2
    d_tan2 = sec2 * sec2 * d2
    E_dot = np.zeros((6, 6))  # blkdiag(0, d/dt T^-1) (euler_rate_matrix_inv_dot)
    E_dot[3, 3] = c1 * d_tan2 - s1 * tan2 * d1
    E_dot[3, 4] = s1 * d_tan2 + c1 * tan2 * d1
    E_dot[4, 3] = -c1 * d1
    E_dot[4, 4] = -s1 * d1
    E_dot[5, 3] = c1 * d_sec2 - s1 * sec2 * d1
    E_dot[5, 4] = s1 * d_sec2 + c1 * sec2 * d1
    J = _matmul(E, J_geo)
    J_dot = _matmul(E, J_geo_dot) + _matmul(E_dot, J_geo)
    x = np.empty(6)
    for r in range(3):
        x[r] = T_world_frame[r, 3]
        x[3 + r] = phi[r]

    # Layer 0 (agents.reference.reference_input_from_sums).
    m = zeta_hat.shape[0]
    u_zeta = reference_input_from_sums(
        params, zeta_hat, zeta_hat_dot, zeta_hat_sum, zeta_hat_dot_sum, zeta_ref
    )

    # Layer 1 (agents.observer.observer_rate_from_sum) and the task-space reference velocity.
    n_state = x_hat.shape[0]
    innovation = np.empty(n_state)
    for r in range(n_state):
        innovation[r] = x_hat_sum[r] - n_neighbours * x_hat[r]
    start = index * 6
    for r in range(6):
        innovation[start + r] += x[r] - x_hat[start + r]
    Jx = _matvec(J_sigma, x_hat)
    gamma_hat = np.empty(m)
    for r in range(m):
        gamma_hat[r] = zeta_hat[r] - k_sigma * Jx[r]
    x_hat_dot = _matvec(J_sigma_pinv, gamma_hat)
    for r in range(n_state):
        x_hat_dot[r] += k_o * innovation[r]
    Jxd = _matvec(J_sigma, x_hat_dot)
    gamma_hat_dot = np.empty(m)
    for r in range(m):
        gamma_hat_dot[r] = zeta_hat_dot[r] - k_sigma * Jxd[r]
    v_task = _matvec(task_rows, gamma_hat)
    v_task_dot = _matvec(task_rows, gamma_hat_dot)

    # The sensed wrench at the controlled frame's origin (agents.kinematics.shift_wrench).
    rx = 0.0
    ry = 0.0
    rz = 0.0
    for c in range(3):
        rx += T_world_frame[0, c] * p_frame_tool[c]
        ry += T_world_frame[1, c] * p_frame_tool[c]
        rz += T_world_frame[2, c] * p_frame_tool[c]
    # r = tool point - frame origin = R p_frame_tool (computed as (x + R p) - x in numpy)
    rx = (x[0] + rx) - x[0]
    ry = (x[1] + ry) - x[1]
    rz = (x[2] + rz) - x[2]
    fx, fy, fz = wrench_tool[0], wrench_tool[1], wrench_tool[2]
    h_geo = np.empty(6)
    h_geo[0] = fx
    h_geo[1] = fy
    h_geo[2] = fz
    h_geo[3] = wrench_tool[3] + ry * fz - rz * fy
    h_geo[4] = wrench_tool[4] + rz * fx - rx * fz
    h_geo[5] = wrench_tool[5] + rx * fy - ry * fx

    # Interaction mode (agents.interaction).
    n_out = control_layout(nv, n_state, m)
    out = np.zeros(n_out[-1])
    o_phi, o_s, o_qsd, o_qsdd, o_v1, o_v2, o_dtau, o_x, o_z, o_zd, o_mo, o_h, o_uf, _ = n_out
    h_int_hat = out[o_h : o_h + 6]
    h_int_err = np.zeros(6)
    theta = np.zeros(6)
    v_ref = v_task
    v_ref_dot = v_task_dot
    if interacting:
        R = T_world_frame[:3, :3]
        omega_body = _matvec_t(R, twist[3:])
        momentum = np.empty(6)
        for r in range(3):
            momentum[r] = params[P_MASS] * twist[r]
        momentum[3:] = _matvec(R, _matvec(inertia_body, omega_body))
        mo = out[o_mo : o_mo + 18]
        if momentum_state.shape[0] == 0:
            mo[12:] = momentum
        else:
            decay = math.exp(-K * dt)
            for r in range(6):
                integral = momentum_state[r]
                th = momentum_state[6 + r]
                m0 = momentum_state[12 + r]
                momentum_prev = m0 + integral + th / K
                others = (momentum[r] - momentum_prev) / dt - h_geo[r] - w_gravity[r]
                th = decay * th + (1.0 - decay) * others
                mo[r] = momentum[r] - m0 - th / K
                mo[6 + r] = th
                mo[12 + r] = m0
        theta[:] = mo[6:12]
        for r in range(6):
            h_int_hat[r] = (1.0 - 1.0 / n_agents) * h_geo[r] - theta[r] / n_agents
            h_int_err[r] = h_int_d[r] - h_int_hat[r]
        u_f_dot = k_f * h_int_err
        v_ref = v_task + _matvec(E, u_f)
        v_ref_dot = v_task_dot + _matvec(E, u_f_dot) + _matvec(E_dot, u_f)

    # The estimators integrated for t_k+1 (Agent.step's last lines, agents.reference).
    out[o_phi : o_phi + 3] = phi
    for r in range(n_state):
        out[o_x + r] = x_hat[r] + dt * x_hat_dot[r]
    for r in range(m):
        out[o_z + r] = zeta_hat[r] + dt * zeta_hat_dot[r]
        out[o_zd + r] = zeta_hat_dot[r] + dt * u_zeta[r]

    # Layer 2: J^+ and its derivative (agents.linalg), the null space (agents.nullspace).
    J_pinv = _right_pinv(J)
    if J_pinv.shape[0] == 0:
        return out, 0.0, False, 0.0
    A_inv = _matmul_tn(J_pinv, J_pinv)
    D = _matmul_nt(J_dot, J)
    J_pinv_dot = _matmul(J_dot.T - _matmul(J_pinv, D + D.T), A_inv)
    q0_dot = np.empty(nv)
    q0_ddot = np.empty(nv)
    for j in range(nv):
        gain = (-2.0 * k_n) * limit_weight[j]
        q0_dot[j] = gain * (q[j] - q_mid[j])
        q0_ddot[j] = gain * q_dot[j]
    J_q0 = _matvec(J, q0_dot)
    qn_dot = q0_dot - _matvec(J_pinv, J_q0)
    qn_ddot = (
        q0_ddot
        - _matvec(J_pinv, _matvec(J, q0_ddot) + _matvec(J_dot, q0_dot))
        - _matvec(J_pinv_dot, J_q0)
    )
    q_sigma_dot = _matvec(J_pinv, v_ref) + qn_dot
    q_sigma_ddot = _matvec(J_pinv, v_ref_dot) + _matvec(J_pinv_dot, v_ref) + qn_ddot
    s = q_sigma_dot - q_dot
    out[o_s : o_s + nv] = s
    out[o_qsd : o_qsd + nv] = q_sigma_dot
    out[o_qsdd : o_qsdd + nv] = q_sigma_ddot
    out[o_v1 : o_v1 + nv] = (q_dot + q_sigma_dot) * SUM_SCALE
    out[o_v2 : o_v2 + nv] = (q_dot - q_sigma_dot) * 0.5

    u_f_next = out[o_uf : o_uf + 6]
    if interacting:
        s_sq = 0.0
        for j in range(nv):
            s_sq += s[j] * s[j]
        denominator = s_sq if s_sq > eps else eps
        e_sq = 0.0
        f_sq = 0.0
        wrench = np.empty(6)
        for r in range(6):
            e = v_task[r] - x_dot[r]
            e_sq += e * e
            f = h_int_err[r] + k_f * u_f[r]
            f_sq += f * f
            wrench[r] = (h_geo[r] + theta[r]) / n_agents + h_int_d[r] + k_f * u_f[r]
        kappa = math.sqrt(e_sq) * math.sqrt(f_sq) / denominator
        out[o_dtau : o_dtau + nv] = _matvec_t(J_geo, wrench) + kappa * s
        u_f_next[:] = u_f + (k_f * dt) * h_int_err
    else:
        kappa = 0.0
        out[o_dtau : o_dtau + nv] = _matvec_t(J_geo, h_geo)
        u_f_next[:] = u_f
    # NaN or inf anywhere in the outputs (Agent.step's screen; the caller adds its own parts)
    screen = kappa
    for r in range(out.shape[0]):
        screen += out[r] * out[r]
    return out, kappa, True, screen


def control_layout(nv, n_state, m):  # type: ignore[no-untyped-def]
    """Offsets into `control`'s output of phi (3), s, q_sigma_dot, q_sigma_ddot, the two
    regressor velocities, delta_tau (nv each), x_hat (n_state), zeta_hat, zeta_hat_dot (m each)
    at t_k+1, the momentum observer's [integral, theta, momentum0] (18), h_int_hat (6) and
    u_f at t_k+1 (6), and its size."""
    o_s = 3
    o_qsd = o_s + nv
    o_qsdd = o_qsd + nv
    o_v1 = o_qsdd + nv
    o_v2 = o_v1 + nv
    o_dtau = o_v2 + nv
    o_x = o_dtau + nv
    o_z = o_x + n_state
    o_zd = o_z + m
    o_mo = o_zd + m
    o_h = o_mo + 18
    o_uf = o_h + 6
    return (0, o_s, o_qsd, o_qsdd, o_v1, o_v2, o_dtau, o_x, o_z, o_zd, o_mo, o_h, o_uf, o_uf + 6)


def finish(  # type: ignore[no-untyped-def]
    regressor_1,
    regressor_2,
    regressor_gravity,
    pi_hat,
    pi_true,
    identifiable_T,
    control_out,
    n_state,
    m,
    k_q,
    adaptation_rate,
):
    """The torque tau = Y pi_hat + k_q s + delta_tau and pi_hat + adaptation_rate Y^T s
    (adaptation_rate = dt / k_pi; agents.adaptive) without forming Y: its inertial block is
    2 R_1 - R_2 (agents.regressor), its friction and armature blocks diag(q_sigma_dot) and
    diag(q_sigma_ddot); s, q_sigma_dot, q_sigma_ddot and delta_tau are read from `control`'s
    output. Returns ([tau; pi_hat at t_k+1], the sum of its squares (the screen), ||pi_hat -
    pi||^2, ||Y_g (pi_hat - pi)||^2, ||B^T (pi_hat - pi)||^2, ||s||^2), the last four for the
    telemetry."""
    nv, n_inertial = regressor_1.shape
    n_params = pi_hat.shape[0]
    layout = control_layout(nv, n_state, m)
    s = control_out[layout[1] : layout[1] + nv]
    q_sigma_dot = control_out[layout[2] : layout[2] + nv]
    q_sigma_ddot = control_out[layout[3] : layout[3] + nv]
    delta_tau = control_out[layout[6] : layout[6] + nv]
    out = np.empty(nv + n_params)
    Y_T_s = np.zeros(n_params)
    deviation = pi_hat - pi_true
    gravity_sq = 0.0
    s_sq = 0.0
    for j in range(nv):
        acc = 0.0
        grav = 0.0
        sj = s[j]
        for c in range(n_inertial):
            y = 2.0 * regressor_1[j, c] - regressor_2[j, c]
            acc += y * pi_hat[c]
            Y_T_s[c] += y * sj
            grav += regressor_gravity[j, c] * deviation[c]
        cf = n_inertial + j
        ca = n_inertial + nv + j
        acc += q_sigma_dot[j] * pi_hat[cf] + q_sigma_ddot[j] * pi_hat[ca]
        Y_T_s[cf] = q_sigma_dot[j] * sj
        Y_T_s[ca] = q_sigma_ddot[j] * sj
        out[j] = acc + k_q * sj + delta_tau[j]
        gravity_sq += grav * grav
        s_sq += sj * sj
    deviation_sq = 0.0
    for c in range(n_params):
        out[nv + c] = pi_hat[c] + adaptation_rate * Y_T_s[c]
        deviation_sq += deviation[c] * deviation[c]
    out_sq = 0.0
    for c in range(out.shape[0]):
        out_sq += out[c] * out[c]
    seen_sq = 0.0
    for r in range(identifiable_T.shape[0]):
        acc = 0.0
        for c in range(n_params):
            acc += identifiable_T[r, c] * deviation[c]
        seen_sq += acc * acc
    return out, out_sq, deviation_sq, gravity_sq, seen_sq, s_sq


KERNELS = ("piecewise_zeta", "prior_torque", "kalman_correct", "control", "finish")
# control_layout is also called from Python (agents.controller): offsets, once per agent
_compiled: dict[str, Callable[..., Any]] = {}


def import_numba() -> ModuleType | None:
    """numba, or None (and the reason in `_import_error`) where it cannot be imported."""
    global _import_error
    try:
        import numba
    except Exception as exc:  # not installed, or broken (e.g. against this numpy)
        _import_error = f"numba cannot be imported ({type(exc).__name__}: {exc})"
        return None
    return numba


_import_error = ""


def kernels() -> dict[str, Callable[..., Any]]:
    """The compiled kernels by name. numba specialises each on its arguments' types; the
    controller passes only writable C-order float64 arrays and floats (agents.controller copies
    the read-only views of decoded messages), so each kernel has one specialisation, which is
    compiled (or loaded from numba's cache) here, once per process."""
    with _compile_lock:  # threads of one process (run_distributed in threads) compile once
        if not _compiled:
            _compile()
    return _compiled


_compile_lock = threading.Lock()


def _compile() -> None:
    numba = import_numba()
    if numba is None:
        raise RuntimeError(_import_error)
    module = globals()
    jit = numba.njit(cache=True, nogil=True)
    for name in HELPERS:
        module[name] = jit(module[name])
    compiled = {name: jit(module[name]) for name in KERNELS}
    compiled.update((name, module[name]) for name in MIRRORS)
    _warm(compiled)
    _compiled.update(compiled)


def _warm(k: dict[str, Callable[..., Any]]) -> None:
    """Call each kernel once with arguments of the types the controller passes."""
    nv, n_state, m = 2, 12, 12
    z = np.zeros
    J = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    control_layout(nv, n_state, m)
    k["piecewise_zeta"](0.5, 1.0, z(m), np.zeros(1), np.ones(1), z((1, m)))
    k["prior_torque"](z(nv), np.ones(nv), z(nv), z(nv), z((6, nv)), z(6))
    k["kalman_correct"](z(nv), z(nv), z(nv), z(nv), 1e-3, z((nv, 3, 2)), z(nv), z(nv))
    params = z(P_SIZE)
    params[P_DT] = 1e-3
    params[P_K_MOMENTUM] = 1.0
    params[P_N_AGENTS] = 2.0
    for state in (z(0), z(18)):
        out, *_ = k["control"](params, z(nv), z(nv), np.eye(4), J, z((6, nv)), z(3), z(n_state),
                               z(n_state), z(m), z(m), z(m), z(m), z(2 * m), z((m, n_state)),
                               z((n_state, m)), z((6, m)), z(3), z(6), np.eye(3), z(6), state,
                               z(6), z(6), z(nv), z(nv))  # fmt: skip
    k["reference_input_from_sums"](params, z(m), z(m), z(m), z(m), z(2 * m))
    k["finish"](z((nv, 4)), z((nv, 4)), z((nv, 4)), z(4 + 2 * nv), z(4 + 2 * nv),
                z((1, 4 + 2 * nv)), out, n_state, m, 1.0, 1e-3)  # fmt: skip


def available() -> tuple[bool, str]:
    """(True, "") if the compiled kernels can run here, else (False, why)."""
    try:
        kernels()
    except Exception as exc:  # not importable, or a compile or cache failure: say why
        return False, _import_error or f"the numba kernels do not compile ({exc})"
    return True, ""


def warm() -> None:
    """Compile the kernels (or load them from the cache) now, e.g. before spawning agents."""
    kernels()


_fallback_warned = False


def resolve_backend(requested: str) -> str:
    """The backend that runs when `requested` is asked for: numba falls back to numpy, with one
    warning per process, where its kernels cannot load."""
    global _fallback_warned
    if requested != "numba":
        return requested
    ok, why = available()
    if ok:
        return "numba"
    if not _fallback_warned:
        warnings.warn(f"{why}: the numpy backend runs instead", RuntimeWarning, stacklevel=2)
        _fallback_warned = True
    return "numpy"


def default_backend() -> Backend:
    """The backend a run uses when none is asked for: $COOP_BACKEND, else numba."""
    value = os.environ.get(BACKEND_ENV, "numba")
    if value not in BACKENDS:
        raise ConfigError(f"${BACKEND_ENV} is '{value}' (valid: {', '.join(BACKENDS)})")
    return value
