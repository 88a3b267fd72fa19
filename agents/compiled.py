"""The controller step compiled with numba (backend "numba"): the kernels of agents.kernels,
one per equation and each compared with its numpy twin (tests/agents/test_kernels.py), composed
here into two fused drivers around the Pinocchio calls, which stay in Python
(agents.compiled_step):

    prior_torque      the torque the Kalman prediction feeds the prior model (agents/estimator.py)
    [pin.aba]
    kalman_correct    the joint-state estimate of step k
    [pin kinematics: joint Jacobians and their time variation, the frame placement]
    control           the kinematics in the paper's coordinates, layers 0 and 1, the wrench
                      shift, the interaction estimator and regulator, J^+, its derivative, the
                      null space, the reference joint motion and s: everything before the
                      regressor, in agents.numpy_step's order
    [pin.computeJointTorqueRegressor x 2 (the Slotine-Li regressor)]
    finish            the torque and the adaptation

Why fused: a kernel called from Python costs ~1-3 us of argument boxing; `control` calls 16
kernels, which inside one compiled driver cost nothing of the sort (measured on the 2-core AMD
EPYC VM, case 2, load ~2: `control` 15.6 us per call against 40.9 us for its kernels called one
by one from Python with the same arguments, the Python between them not counted). Each array a
kernel returns costs ~0.4 us more than a float (~0.95 against ~0.59 us for np.empty passed in
and written): numba boxes it with its Python type, which it embeds as a pickle and looks up
through numba.core.serialize._numba_unpickle (memoised) on every call; that is the
`_numba_unpickle` in profiles, once per kernel call of a step (each returns one array).

The two backends agree to rounding (BLAS against loops), not bit for bit (tests/agents/
test_compiled.py: the whole step, 1e-12 step by step on recorded inputs); each backend is
deterministic, so a run's distributed and in-process hashes are equal per backend.

The kernels are compiled on first use and cached on disk (numba's cache=True: next to this file,
or under NUMBA_CACHE_DIR); `warm()` compiles them ahead (the launcher calls it once before it
spawns agents, the docker image at build). If numba cannot be imported or a kernel cannot be
compiled, `available()` is False with the reason, and `resolve_backend` falls back to numpy
with one warning.

`resolve_backend` is the one place that decides a run's backend: None asks for the default
($COOP_BACKEND, else numba).
"""

from __future__ import annotations

import os
import threading
import warnings
from collections.abc import Callable
from types import ModuleType
from typing import Any, get_args

import numpy as np

from agents import kernels as kn
from agents.kernels import REFERENCE_LAW_CODES as REFERENCE_LAW_CODES
from coop.core.errors import ConfigError
from coop.core.types import Backend

BACKENDS: tuple[Backend, ...] = get_args(Backend)
BACKEND_ENV = "COOP_BACKEND"  # overrides the default backend (numba) of a run

# Layout of the scalar parameters passed to `control` as one float array (one argument, not ten).
P_K1, P_K2, P_BOUNDARY, P_K_O, P_K_SIGMA, P_K_N, P_K_F, P_EPS, P_K_MOMENTUM, P_DT = range(10)
P_MASS, P_N_AGENTS, P_N_NEIGHBOURS, P_INDEX, P_INTERACTING, P_LEADER = range(10, 16)
P_LAW, P_K_D, P_K_P = range(16, 19)  # layer 0's law (kernels.REFERENCE_LAW_CODES), its gains
P_SIZE = 19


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
    """Everything of agents.numpy_step before the regressor, in its order, from the kernels
    of agents.kernels.

    zeta_ref: (2 m,) [zeta_d; zeta_d_dot] (leaders; zeros otherwise). momentum_state: (18,)
    [integral, theta, momentum0] of the momentum observer, or (0,) before its first step.
    Returns (out, kappa, pinv_ok, screen): out holds the arrays of control_layout (one array:
    each returned array costs ~0.7 us of boxing), screen the sum of kappa and the squares of
    out (not finite: some output is NaN or inf)."""
    k_f = params[P_K_F]
    dt = params[P_DT]
    n_agents = params[P_N_AGENTS]
    n_neighbours = params[P_N_NEIGHBOURS]
    interacting = params[P_INTERACTING] != 0.0
    nv = q.shape[0]

    x, x_dot, twist, E, E_dot, J, J_dot = kn.end_effector(
        T_world_frame, J_geo, J_geo_dot, q_dot, phi_prev
    )

    # Layer 0.
    u_zeta = kn.reference_input_from_sums(
        zeta_hat,
        zeta_hat_dot,
        zeta_hat_sum,
        zeta_hat_dot_sum,
        n_neighbours,
        params[P_LEADER] != 0.0,
        zeta_ref,
        params[P_K1],
        params[P_K2],
        params[P_BOUNDARY],
        params[P_LAW],
        params[P_K_D],
        params[P_K_P],
    )

    # Layer 1 and the task-space reference velocity.
    k_sigma = params[P_K_SIGMA]
    m = zeta_hat.shape[0]
    n_state = x_hat.shape[0]
    x_hat_dot, gamma_hat = kn.observer_rate_from_sum(
        x_hat,
        x_hat_sum,
        n_neighbours,
        int(params[P_INDEX]),
        x,
        zeta_hat,
        J_sigma,
        J_sigma_pinv,
        params[P_K_O],
        k_sigma,
    )
    Jxd = kn.matvec(J_sigma, x_hat_dot)
    gamma_hat_dot = np.empty(m)
    for r in range(m):
        gamma_hat_dot[r] = zeta_hat_dot[r] - k_sigma * Jxd[r]
    v_task = kn.matvec(task_rows, gamma_hat)
    v_task_dot = kn.matvec(task_rows, gamma_hat_dot)

    # The sensed wrench at the controlled frame's origin.
    p_tool = np.empty(3)
    for r in range(3):
        acc = 0.0
        for c in range(3):
            acc += T_world_frame[r, c] * p_frame_tool[c]
        p_tool[r] = x[r] + acc
    h_geo = kn.shift_wrench(wrench_tool, p_tool, x[:3])

    # Interaction mode.
    layout = control_layout(nv, n_state, m)
    out = np.zeros(layout[-1])
    o_phi, o_s, o_qsd, o_qsdd, o_v1, o_v2, o_dtau, o_x, o_z, o_zd, o_mo, o_h, o_uf, _ = layout
    h_int_hat = out[o_h : o_h + 6]
    h_int_err = np.zeros(6)
    theta = np.zeros(6)
    v_ref = v_task
    v_ref_dot = v_task_dot
    if interacting:
        momentum = kn.object_momentum(params[P_MASS], inertia_body, T_world_frame[:3, :3], twist)
        mo = out[o_mo : o_mo + 18]
        if momentum_state.shape[0] == 0:
            mo[12:] = momentum
        else:
            mo[:] = kn.momentum_observer_step(
                momentum_state, momentum, h_geo, w_gravity, params[P_K_MOMENTUM], dt
            )
        theta[:] = mo[6:12]
        h_int_hat[:] = kn.internal_wrench_estimate(h_geo, theta, n_agents)
        for r in range(6):
            h_int_err[r] = h_int_d[r] - h_int_hat[r]
        u_f_dot = k_f * h_int_err
        v_ref = v_task + kn.matvec(E, u_f)
        v_ref_dot = v_task_dot + kn.matvec(E, u_f_dot) + kn.matvec(E_dot, u_f)

    # The estimators integrated for t_k+1.
    out[o_phi : o_phi + 3] = x[3:]
    for r in range(n_state):
        out[o_x + r] = x_hat[r] + dt * x_hat_dot[r]
    zeta_next, zeta_dot_next = kn.reference_step(zeta_hat, zeta_hat_dot, u_zeta, dt)
    out[o_z : o_z + m] = zeta_next
    out[o_zd : o_zd + m] = zeta_dot_next

    # Layer 2: J^+ and its derivative, the null space, the reference joint motion.
    J_pinv = kn.right_pinv(J)
    if J_pinv.shape[0] == 0:
        return out, 0.0, False, 0.0
    J_pinv_dot = kn.right_pinv_dot(J, J_pinv, J_dot)
    qn_dot, qn_ddot = kn.null_space_velocity_from_limits(
        J, J_pinv, J_dot, J_pinv_dot, q, q_dot, q_mid, limit_weight, params[P_K_N]
    )
    q_sigma_dot = kn.reference_joint_velocity(J_pinv, v_ref, qn_dot)
    q_sigma_ddot = kn.reference_joint_acceleration(J_pinv, J_pinv_dot, v_ref, v_ref_dot, qn_ddot)
    s = q_sigma_dot - q_dot
    out[o_s : o_s + nv] = s
    out[o_qsd : o_qsd + nv] = q_sigma_dot
    out[o_qsdd : o_qsdd + nv] = q_sigma_ddot
    out[o_v1 : o_v1 + nv] = (q_dot + q_sigma_dot) * kn.SUM_SCALE
    out[o_v2 : o_v2 + nv] = (q_dot - q_sigma_dot) * 0.5

    u_f_next = out[o_uf : o_uf + 6]
    if interacting:
        kappa = kn.kappa(v_task - x_dot, h_int_err, u_f, k_f, s, params[P_EPS])
        wrench = kn.interaction_wrench(h_geo, theta, n_agents, h_int_d, k_f, u_f)
        out[o_dtau : o_dtau + nv] = kn.matvec_t(J_geo, wrench) + kappa * s
        u_f_next[:] = kn.force_integral_step(u_f, h_int_err, k_f, dt)
    else:
        kappa = 0.0
        out[o_dtau : o_dtau + nv] = kn.matvec_t(J_geo, h_geo)
        u_f_next[:] = u_f
    # NaN or inf anywhere in the outputs (the numpy step's screen; the caller adds its own parts)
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


def finish(regressor_1, regressor_2, pi_hat, control_out, n_state, m, k_q, adaptation_rate):  # type: ignore[no-untyped-def]
    """The torque and the adaptation (kernels.slotine_li_torque_and_adaptation) from the
    regressor's parts and `control`'s output (s, q_sigma_dot, q_sigma_ddot, delta_tau).
    Returns ([tau; pi_hat at t_k+1], the sum of its squares (the screen), ||s||^2)."""
    nv = regressor_1.shape[0]
    layout = control_layout(nv, n_state, m)
    s = control_out[layout[1] : layout[1] + nv]
    out, out_sq = kn.slotine_li_torque_and_adaptation(
        regressor_1,
        regressor_2,
        pi_hat,
        s,
        control_out[layout[2] : layout[2] + nv],
        control_out[layout[3] : layout[3] + nv],
        control_out[layout[6] : layout[6] + nv],
        k_q,
        adaptation_rate,
    )
    s_sq = 0.0
    for j in range(nv):
        s_sq += s[j] * s[j]
    return out, out_sq, s_sq


# agents.kernels' functions: the helpers first (numba resolves a function's callees when it
# compiles it), then the equations, each also returned by kernels() for its test
KERNEL_HELPERS = ("unwrap", "matvec", "matvec_t", "matmul", "matmul_nt", "matmul_tn", "smoothstep7")
EQUATIONS = (
    "piecewise_zeta",
    "prior_torque",
    "kalman_correct",
    "end_effector",
    "reference_input_from_sums",
    "reference_step",
    "observer_rate_from_sum",
    "shift_wrench",
    "object_momentum",
    "momentum_observer_step",
    "internal_wrench_estimate",
    "force_integral_step",
    "kappa",
    "interaction_wrench",
    "right_pinv",
    "right_pinv_dot",
    "null_space_velocity_from_limits",
    "reference_joint_velocity",
    "reference_joint_acceleration",
    "slotine_li_torque_and_adaptation",
)
DRIVERS = ("control", "finish")  # this module's (control_layout: also called from Python)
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
    jit = numba.njit(cache=True, nogil=True)
    equations = vars(kn)
    for name in KERNEL_HELPERS + EQUATIONS:  # replaced in place: their callers find them there
        if not hasattr(equations[name], "py_func"):  # compiled by an earlier attempt
            equations[name] = jit(equations[name])
    module = globals()
    module["control_layout"] = jit(module["control_layout"])
    compiled = {name: equations[name] for name in EQUATIONS}
    compiled.update((name, jit(module[name])) for name in DRIVERS)
    _warm(compiled)
    _compiled.update(compiled)


def _warm(k: dict[str, Callable[..., Any]]) -> None:
    """Call each driver once with arguments of the types the controller passes (the kernels
    they call compile with them)."""
    nv, n_state, m = 2, 12, 12
    z = np.zeros
    J = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    k["piecewise_zeta"](0.5, 1.0, z(m), np.zeros(1), np.ones(1), z((1, m)))
    k["prior_torque"](z(nv), np.ones(nv), z(nv), z(nv), z((6, nv)), z(6))
    k["kalman_correct"](z(nv), z(nv), z(nv), z(nv), 1e-3, z((nv, 3, 2)), z(nv), z(nv))
    params = z(P_SIZE)
    params[P_DT] = 1e-3
    params[P_K_MOMENTUM] = 1.0
    params[P_N_AGENTS] = 2.0
    params[P_INTERACTING] = 1.0
    for state in (z(0), z(18)):
        out, *_ = k["control"](params, z(nv), z(nv), np.eye(4), J, z((6, nv)), z(3), z(n_state),
                               z(n_state), z(m), z(m), z(m), z(m), z(2 * m), z((m, n_state)),
                               z((n_state, m)), z((6, m)), z(3), z(6), np.eye(3), z(6), state,
                               z(6), z(6), z(nv), z(nv))  # fmt: skip
    k["finish"](z((nv, 4)), z((nv, 4)), z(4 + 2 * nv), out, n_state, m, 1.0, 1e-3)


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


def resolve_backend(requested: Backend | None = None) -> Backend:
    """The backend that runs when `requested` is asked for (None: default_backend()): numba
    falls back to numpy, with one warning per process, where its kernels cannot load."""
    global _fallback_warned
    if requested is None:
        requested = default_backend()
    if requested not in BACKENDS:
        raise ConfigError(f"unknown backend '{requested}' (valid: {', '.join(BACKENDS)})")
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
