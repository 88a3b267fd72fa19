"""Each robot's estimate of its own joint state from its noisy sensing, before the controller
uses it. The paper (Section VII) adds noise to the sensing but states no estimator; fed raw, the
noisy q_dot drives kappa (44)-(45) and the momentum observer (36) (docs/NOTES.md, "Facts measured
on the built project"). The physics server sends raw sensing: filtering is the robot's job.

Kinds (coop.core.config.EstimatorConfig.kind):

- "kalman" (default): a Kalman filter per joint on x = [q, q_dot, d],

      q_dot_dot = a_model + d + w_a,   d_dot = w_j     (w_a, w_j white)

  d is an acceleration disturbance modelled as a random walk, so that a constant model error
  (gravity, friction, the inertias' prior error, a contact force) leaves no steady bias.
  a_model is the acceleration the robot's OWN prior model predicts from the torque it commanded
  over the last period (`PriorDynamics`): inertias, viscous friction and armature from the
  controller's initial parameter estimate pi_hat(0) (`param_error` off the plant: never the
  plant's parameters), the torque clipped to the actuator limits, and the sensed tool wrench
  through the tool Jacobian. With `dynamics=False`, a_model = 0: a kinematic
  (constant-acceleration) filter.
  Readings y = [q; q_dot] each step, white, sd q_sd and q_dot_sd (the paper's 0.02). Discrete
  model over one period dt with a_model held (`joint_model`); process noise from the continuous
  intensities (`process_noise`): w_j of intensity jerk_psd, and w_a of intensity accel_psd plus,
  joint by joint, the share of the wrench reading's noise (sd wrench_sd) that the prediction
  passes on, diag(M_hat^-1 J^T J M_hat^-1) wrench_sd^2 dt at the robot's planned start
  configuration (`PriorDynamics.wrench_noise_acceleration`; for a UR5 from 1e-8 on the base
  joints to 2.2e-3 (rad/s^2)^2 s on wrist 3).
  The gains depend on these intensities only, not on the data: they are computed once at
  construction (`kalman_gains`), time-varying from the covariance of the first reading
  P0 = diag(q_sd^2, q_dot_sd^2, d0_sd^2) until every gain is within 1 % of the steady-state one
  (~2900 steps: a start or a rejoin converges as fast as the noise allows), then the steady
  state (the Riccati equation's solution, `steady_state_prior_covariance`).
- "lowpass": a first-order low-pass on q_dot alone, cutoff `lowpass_cutoff` [rad/s], exact
  discretisation alpha = 1 - exp(-w_c dt); q is passed through raw.
- "none": the raw sensing (identity).

Why these defaults (measured on case 2, K_pi = 1, the paper's noise; tests/agents/
test_estimator.py checks the filter statements below on seeded synthetic data):
- the prediction needs the sensed wrench: without it (d left to absorb the contact force) the
  internal-force error is ~48 N, the welded box couples the robots too fast for d to follow;
  the true contact share -M^-1 J^T h fluctuates (wrist 3: PSD ~0.2 (rad/s^2)^2 s at 30-100
  rad/s) far above the wrench noise's share (2e-3), so the reading must not be filtered either;
- with the true wrench, a_true - a_model at steady state is white at up to 4e-5 (rad/s^2)^2 s
  (wrist 3; ~5e-6 elbow and wrist 1, < 1e-6 the base): accel_psd = 1e-5; its slow part
  drifts as a random walk of intensity Var(d(t + T) - d(t)) / T <= 3e-2 (wrist 3), 6e-3
  (wrist 1), 3e-3 (elbow), < 1e-3 the others for T = 0.3 s: jerk_psd = 1e-2 (case 2, 20 s:
  kappa_final 31.2 with 3e-3, 30.8 with 1e-2, 36 with 3e-2; 1e-3 lags the start transient,
  task error 3.1e-3 against 2.2e-3 at 4 s);
- a filter over all 8 joints with the wrench noise's correlations (24 states) gives the same
  velocity error as these per-joint filters, to 3 digits.

What the filters do, dt = 1 ms (`velocity_response`, `ramp_lag` compute it from the gains):
- kalman, defaults, a joint whose prediction error is accel_psd alone (the base, shoulder and
  elbow joints), for the motion the model does NOT predict (q_dot -> q_dot_hat with
  a_model = 0): -3 dB bandwidth 26 rad/s; a resonance of gain 1.25 (+2 dB) near 10 rad/s;
  phase lag 0.04 deg at 1 rad/s (0.7 ms), 23 deg at 10 rad/s (40 ms). Readings of sd 0.02 give
  q_dot_hat sd 0.0023 (-19 dB) and q_hat sd 0.00063. A velocity ramp (constant unmodelled
  acceleration) leaves no steady error in q or q_dot; a constant unmodelled jerk j leaves
  q_dot_hat behind by 0.0063 s^2 j. On wrist 3 (the wrench noise's share): bandwidth 78 rad/s,
  7 deg at 10 rad/s, q_dot_hat sd 0.0040.
  For the motion the model predicts there is no lag at all: the error obeys
  e_k = (I - L C) A e_{k-1} + noise whatever a_model is, so a known acceleration (the torque
  through the model) is followed without delay at any frequency. That is why the filter may sit
  in the fast velocity loop (k_q / M_jj ~ 700 rad/s on the wrist): a low-pass with the same
  noise reduction (cutoff ~26 rad/s) adds ~80 deg of phase near the crossover it leaves
  (~130 rad/s).
- lowpass 60 rad/s: -3 dB at 60 rad/s, phase lag 9.2 deg at 10 rad/s (a 16 ms delay at low
  frequency), q_dot_hat sd 0.0035 from 0.02; a velocity ramp of slope a leaves a steady lag
  a (1 - alpha) dt / alpha = 0.0162 s a.

Time line of step k: the agent receives (q_k, q_dot_k, wrench_k), where wrench_k is the contact
wrench at t_k under tau_{k-1} (physics_server.workcell: the readings are evaluated with the last
torques still applied), so the prediction t_{k-1} -> t_k uses tau_{k-1} and wrench_k; the
correction uses (q_k, q_dot_k). The controller then computes tau_k from the estimate.

Pure math: numpy and pinocchio, no IO.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from coop.core.config import EstimatorConfig

FloatArray = NDArray[np.float64]
# (q, q_dot, tau, wrench_tool) -> predicted joint acceleration; PriorDynamics is the one used
AccelerationModel = Callable[[FloatArray, FloatArray, FloatArray, FloatArray], FloatArray]

ESTIMATORS = ("kalman", "lowpass", "none")
_INERTIAL = 10  # inertial parameters per body (coop.model.regressor, toDynamicParameters order)
_C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # y = C [q; q_dot; d]
SCHEDULE_REL_TOL = 1e-2  # time-varying gains until each is within 1 % of the steady one
SCHEDULE_MAX_STEPS = 20_000  # at most this many time-varying gains (~3000 for the defaults)
DOUBLING_TOL = 1e-13  # relative change at which the Riccati doubling has converged
DOUBLING_MAX_STEPS = 100


class JointStateEstimate(NamedTuple):
    """One robot's estimate of its joint state.

    Attributes:
        q: (nv,) joint positions [m, rad].
        q_dot: (nv,) joint velocities [m/s, rad/s].
        d: (nv,) acceleration disturbance (kalman; zeros otherwise) [m/s^2, rad/s^2].
        n: readings absorbed so far (0: none yet); the index into the gain schedule.
    """

    q: FloatArray
    q_dot: FloatArray
    d: FloatArray
    n: int

    def as_array(self) -> FloatArray:
        """Every number of the estimate, for a state hash."""
        return np.concatenate((self.q, self.q_dot, self.d, [float(self.n)]))


def joint_model(dt: float) -> tuple[FloatArray, FloatArray]:
    """(A, B) of one joint over one period: [q; q_dot; d]_k = A [.]_{k-1} + B a_{k-1}, exact for
    q_dot_dot = a + d with a and d held over the period.

    Args:
        dt: period [s].
    """
    A = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    B = np.array([0.5 * dt * dt, dt, 0.0])
    return A, B


def process_noise(dt: float, accel_psd: float, jerk_psd: float) -> FloatArray:
    """Covariance (3, 3) over one period of white acceleration noise of intensity accel_psd
    [(m/s^2)^2 s or (rad/s^2)^2 s] on q_dot_dot and white jerk of intensity jerk_psd
    [(m/s^3)^2 s or (rad/s^3)^2 s] driving d: int_0^dt e^{F t} G S G^T e^{F^T t} dt, closed form.
    """
    t2, t3, t4, t5 = dt**2, dt**3, dt**4, dt**5
    Q_accel = accel_psd * np.array([[t3 / 3, t2 / 2, 0.0], [t2 / 2, dt, 0.0], [0.0, 0.0, 0.0]])
    Q_jerk = jerk_psd * np.array(
        [[t5 / 20, t4 / 8, t3 / 6], [t4 / 8, t3 / 3, t2 / 2], [t3 / 6, t2 / 2, dt]]
    )
    return Q_accel + Q_jerk


def steady_state_prior_covariance(A: FloatArray, Q: FloatArray, R: FloatArray) -> FloatArray:
    """The stabilising solution P of the filter's discrete algebraic Riccati equation
    P = A P A^T - A P C^T (C P C^T + R)^-1 C P A^T + Q (the a-priori covariance at steady
    state), C = [I_2 0], by the structure-preserving doubling algorithm (quadratic
    convergence: a few tens of iterations; no SciPy):
        A_0 = A^T, G_0 = C^T R^-1 C, H_0 = Q,  W = (I + G_k H_k)^-1,
        A_{k+1} = A_k W A_k,  G_{k+1} = G_k + A_k W G_k A_k^T,  H_{k+1} = H_k + A_k^T H_k W A_k,
    H_k -> P.

    Args:
        A: (3, 3) transition (joint_model); Q: (3, 3) process noise per period;
        R: (2, 2) reading covariance.
    """
    Ak = A.T.copy()
    G = _C.T @ np.linalg.solve(R, _C)
    H = np.array(Q, dtype=float)
    eye = np.eye(3)
    for _ in range(DOUBLING_MAX_STEPS):
        W = np.linalg.inv(eye + G @ H)
        H_next = H + Ak.T @ H @ W @ Ak
        G = G + Ak @ W @ G @ Ak.T
        Ak = Ak @ W @ Ak
        if np.max(np.abs(H_next - H)) <= DOUBLING_TOL * np.max(np.abs(H_next)):
            return 0.5 * (H_next + H_next.T)
        H = H_next
    raise ValueError("the Riccati doubling did not converge")


def gain_from_prior(P_prior: FloatArray, R: FloatArray) -> FloatArray:
    """(..., 3, 2) Kalman gain P^- C^T (C P^- C^T + R)^-1 from the a-priori covariance."""
    return P_prior[..., :, :2] @ np.linalg.inv(P_prior[..., :2, :2] + R)


def kalman_gains(
    A: FloatArray,
    Q: FloatArray,
    R: FloatArray,
    P0: FloatArray,
    rel_tol: float = SCHEDULE_REL_TOL,
    max_steps: int = SCHEDULE_MAX_STEPS,
) -> FloatArray:
    """Every joint's Kalman gains from a first estimate of covariance P0 (the first reading,
    absorbed whole): the time-varying gains L_1, L_2, ... of the predict/correct recursion
    while any differs from the steady-state gain by more than `rel_tol` of it (entrywise),
    then the steady-state gain itself (steady_state_prior_covariance), the last entry.

    The recursion, batched over joints: P^- = A P A^T + Q, S = C P^- C^T + R,
    L = P^- C^T S^-1, P = P^- - L C P^- (= P^- - L S L^T). At most max_steps time-varying
    gains (the defaults need ~2900).

    Args:
        A: (3, 3) transition of one joint (joint_model).
        Q: (nv, 3, 3) process noise per period (process_noise) of each joint.
        R: (2, 2) covariance of one reading [q; q_dot].
        P0: (3, 3) covariance of the first estimate (every joint).

    Returns:
        (n, nv, 3, 2) gains; entry j is used at the (j + 1)-th prediction, the last one ever
        after.
    """
    Q = np.asarray(Q, dtype=float)
    steady = np.array([gain_from_prior(steady_state_prior_covariance(A, Qj, R), R) for Qj in Q])
    scale = rel_tol * np.abs(steady)
    P = np.broadcast_to(np.asarray(P0, dtype=float), Q.shape)
    A_T = A.T
    gains = []
    for _ in range(max_steps):
        P_prior = A @ P @ A_T + Q
        S = P_prior[:, :2, :2] + R
        L = P_prior[:, :, :2] @ _inverse_2x2(S)
        if np.all(np.abs(L - steady) <= scale):
            break
        gains.append(L)
        P = P_prior - L @ P_prior[:, :2, :]
    gains.append(steady)
    return np.array(gains)


@functools.lru_cache(maxsize=64)
def _gain_schedule(cfg: EstimatorConfig, dt: float, accel_psd: tuple[float, ...]) -> FloatArray:
    """kalman_gains of a JointStateEstimator: a function of its configuration alone, computed
    once per process for each (the robots of a sweep's runs share them). Shared: never written.
    """
    A, _ = joint_model(dt)
    Q = np.array([process_noise(dt, a, cfg.jerk_psd) for a in accel_psd])
    R = np.diag([cfg.q_sd**2, cfg.q_dot_sd**2])
    P0 = np.diag([cfg.q_sd**2, cfg.q_dot_sd**2, cfg.d0_sd**2])
    return kalman_gains(A, Q, R, P0)


def _inverse_2x2(S: FloatArray) -> FloatArray:
    """(..., 2, 2) inverses in closed form: np.linalg.inv's per-call overhead (~90 us here)
    made most of the ~2900-step gain schedule's cost (1.4 s per robot)."""
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    inverse = np.empty_like(S)
    inverse[..., 0, 0] = d / det
    inverse[..., 0, 1] = -b / det
    inverse[..., 1, 0] = -c / det
    inverse[..., 1, 1] = a / det
    return inverse


def velocity_response(L: FloatArray, A: FloatArray, omega: float, dt: float) -> complex:
    """q_dot_hat / q_dot of the steady-state filter with gain L for a sinusoid of angular
    frequency omega [rad/s] that the model does not predict (a_model = 0), read consistently
    (q = e^{j w t}, q_dot = j w e^{j w t}): |.| is the gain, -angle the phase lag.

    The filter x_k = F x_{k-1} + L y_k, F = (I - L C) A, answers e^{j w k dt} with
    (I - F z^-1)^-1 L y, z = e^{j w dt}.
    """
    F = (np.eye(3) - L @ _C) @ A
    z_inv = np.exp(-1j * omega * dt)
    y = np.array([1.0, 1j * omega])
    x = np.linalg.solve(np.eye(3) - F * z_inv, L @ y)
    return complex(x[1] / (1j * omega))


def lowpass_alpha(cutoff: float, dt: float) -> float:
    """Smoothing factor 1 - exp(-w_c dt) of a first-order low-pass of cutoff w_c [rad/s]."""
    return 1.0 - math.exp(-cutoff * dt)


def lowpass_response(alpha: float, omega: float, dt: float) -> complex:
    """Response alpha / (1 - (1 - alpha) z^-1) of the low-pass at omega [rad/s]."""
    return complex(alpha / (1.0 - (1.0 - alpha) * np.exp(-1j * omega * dt)))


def ramp_lag(L: FloatArray, A: FloatArray, jerk: float, dt: float) -> FloatArray:
    """Steady error x_hat - x [q, q_dot, d] of the steady-state filter on a trajectory of
    constant unmodelled jerk [m/s^3 or rad/s^3] read without noise. Zero jerk (a velocity ramp,
    a constant acceleration) leaves no error: the filter holds a constant d exactly.

    The error obeys e_k = F e_{k-1} - (I - L C) w with w = x_k - A x_{k-1} the model's miss per
    period, [j dt^3 / 6, j dt^2 / 2, j dt] for the jerk j; at steady state
    e = -(I - F)^-1 (I - L C) w.
    """
    I_LC = np.eye(3) - L @ _C
    F = I_LC @ A
    w = jerk * np.array([dt**3 / 6.0, dt**2 / 2.0, dt])
    return -np.linalg.solve(np.eye(3) - F, I_LC @ w)


def prior_model(model: pin.Model, pi_prior: FloatArray) -> tuple[pin.Model, FloatArray]:
    """A copy of `model` with the inertias, armature and viscous friction of the parameter
    vector `pi_prior` (coop.model.regressor.parameter_vector layout), and the friction (nv,).

    The bodies of a prior with independently perturbed parameters need not be physical one by
    one (m c and I off in opposite directions); what the prediction inverts is the joint-space
    M(q), which for the 15 % prior stays within [0.61, 1.37] of the plant's in the sense of
    generalised eigenvalues over random configurations (positive definite).
    """
    nb = model.njoints - 1
    nv = model.nv
    pi_prior = np.asarray(pi_prior, dtype=float)
    if pi_prior.shape != (_INERTIAL * nb + 2 * nv,):
        raise ValueError(
            f"pi_prior must have shape ({_INERTIAL * nb + 2 * nv},), got {pi_prior.shape}"
        )
    prior = model.copy()
    for j in range(1, model.njoints):
        prior.inertias[j] = pin.Inertia.FromDynamicParameters(
            pi_prior[_INERTIAL * (j - 1) : _INERTIAL * j]
        )
    friction = pi_prior[_INERTIAL * nb : _INERTIAL * nb + nv].copy()
    prior.armature = pi_prior[_INERTIAL * nb + nv :].copy()
    return prior, friction


class PriorDynamics:
    """The acceleration the robot's prior model predicts:

        a = M_hat(q)^-1 (clip(tau) - C_hat(q, q_dot) q_dot - F_hat q_dot - g_hat(q)
                         - J_tool(q)^T wrench_tool)

    with wrench_tool the wrench the tool exerts ON the object (world axes, moment about the tool
    point: its reaction acts on the robot), J_tool the tool's geometric Jacobian
    (LOCAL_WORLD_ALIGNED) and tau clipped to the actuators' effort limits, as the plant clips it.
    Owns its Pinocchio Data.
    """

    def __init__(self, model: pin.Model, pi_prior: FloatArray, tool_frame: int):
        """Args: model: the robot's model (its kinematics and effort limits are used);
        pi_prior: the controller's prior parameters; tool_frame: frame id of the tool point."""
        self.model, self.friction = prior_model(model, pi_prior)
        self.data = self.model.createData()
        self.tool_frame = tool_frame
        self.effort = np.asarray(model.effortLimit, dtype=float).copy()

    def __call__(
        self, q: FloatArray, q_dot: FloatArray, tau: FloatArray, wrench_tool: FloatArray
    ) -> FloatArray:
        """(nv,) predicted joint acceleration [m/s^2, rad/s^2]."""
        model, data = self.model, self.data
        J_tool = pin.computeFrameJacobian(model, data, q, self.tool_frame, pin.LOCAL_WORLD_ALIGNED)
        tau_net = np.clip(tau, -self.effort, self.effort)
        tau_net = tau_net - self.friction * q_dot - J_tool.T.dot(wrench_tool)
        return pin.aba(model, data, q, q_dot, tau_net)

    def wrench_noise_acceleration(self, q: FloatArray, wrench_sd: float) -> FloatArray:
        """(nv,) sd of the predicted acceleration that white wrench-reading noise of sd
        `wrench_sd` [N, N m] (each of the 6 components) causes at configuration q:
        sqrt(diag(M_hat^-1 J^T J M_hat^-1)) wrench_sd [m/s^2, rad/s^2]."""
        model, data = self.model, self.data
        J_tool = pin.computeFrameJacobian(model, data, q, self.tool_frame, pin.LOCAL_WORLD_ALIGNED)
        M_inv = pin.computeMinverse(model, data, q)
        M_inv = np.triu(M_inv) + np.triu(M_inv, 1).T
        G = M_inv.dot(J_tool.T)
        return np.sqrt(np.einsum("ij,ij->i", G, G)) * wrench_sd


class JointStateEstimator:
    """A robot's estimator of its own joint state, configured by an EstimatorConfig.

    `initial(q, q_dot)` starts from a first reading; `step(estimate, q, q_dot, wrench_tool,
    tau_prev)` absorbs the reading of the next step. Both return a new JointStateEstimate (the
    arrays are never written in place)."""

    def __init__(
        self,
        cfg: EstimatorConfig,
        dt: float,
        nv: int,
        dynamics: AccelerationModel | None = None,
        q_nominal: FloatArray | None = None,
    ):
        """Args:
        cfg: the estimator's configuration.
        dt: control period [s].
        nv: number of joints.
        dynamics: the acceleration the model predicts (used by kalman with cfg.dynamics;
            None: a_model = 0), normally a PriorDynamics.
        q_nominal: (nv,) configuration at which a PriorDynamics evaluates the wrench noise's
            share of the process noise (the robot's planned start); None: none is added.
        """
        if cfg.kind not in ESTIMATORS:
            raise ValueError(f"unknown estimator '{cfg.kind}' (valid: {', '.join(ESTIMATORS)})")
        self.cfg = cfg
        self.dt = dt
        self.nv = nv
        self.dynamics = dynamics if (cfg.kind == "kalman" and cfg.dynamics) else None
        self.A, self.B = joint_model(dt)
        self.alpha = lowpass_alpha(cfg.lowpass_cutoff, dt)
        # Per joint: white acceleration the prediction misses [(m/s^2)^2 s, (rad/s^2)^2 s].
        self.accel_psd = np.full(nv, cfg.accel_psd)
        if isinstance(self.dynamics, PriorDynamics) and q_nominal is not None:
            sd = self.dynamics.wrench_noise_acceleration(np.asarray(q_nominal), cfg.wrench_sd)
            self.accel_psd = self.accel_psd + sd**2 * dt  # per-period white: variance * dt
        if cfg.kind == "kalman":
            self.gains = _gain_schedule(cfg, dt, tuple(self.accel_psd.tolist()))
        else:
            self.gains = np.zeros((1, nv, 3, 2))

    @property
    def steady_gain(self) -> FloatArray:
        """(nv, 3, 2) the steady-state Kalman gain of every joint (zeros for the other
        kinds)."""
        return self.gains[-1]

    def initial(self, q: FloatArray, q_dot: FloatArray) -> JointStateEstimate:
        """The estimate from a first reading alone: the reading, d = 0."""
        q = np.array(q, dtype=float)
        return JointStateEstimate(q, np.array(q_dot, dtype=float), np.zeros(q.size), 1)

    def step(
        self,
        estimate: JointStateEstimate | None,
        q: FloatArray,
        q_dot: FloatArray,
        wrench_tool: FloatArray,
        tau_prev: FloatArray | None,
    ) -> JointStateEstimate:
        """Absorb the reading of step k.

        Args:
            estimate: the estimate of step k-1 (None: this is the first reading).
            q, q_dot: the readings of step k [m, rad], [m/s, rad/s].
            wrench_tool: (6,) the sensed wrench the tool exerts on the object at t_k, world
                axes, moment about the tool point [N, N m] (the prediction's contact force).
            tau_prev: (nv,) the torque commanded at step k-1, held over [t_{k-1}, t_k] [N, N m]
                (None: not known, a_model = 0 for this step).

        Returns:
            The estimate of step k.
        """
        kind = self.cfg.kind
        if kind == "none":
            return JointStateEstimate(q, q_dot, np.zeros(q.size), 0)
        if estimate is None:
            return self.initial(q, q_dot)
        if kind == "lowpass":
            v = estimate.q_dot + self.alpha * (q_dot - estimate.q_dot)
            return JointStateEstimate(q, v, estimate.d, estimate.n + 1)
        x = np.stack((estimate.q, estimate.q_dot, estimate.d))  # (3, nv)
        x_prior = self.A.dot(x)
        if self.dynamics is not None and tau_prev is not None:
            a = self.dynamics(estimate.q, estimate.q_dot, tau_prev, wrench_tool)
            x_prior += np.outer(self.B, a)
        L = self.gains[min(estimate.n - 1, len(self.gains) - 1)]  # (nv, 3, 2)
        innovation = np.stack((q, q_dot)) - x_prior[:2]  # (2, nv)
        x_post = x_prior + np.einsum("jab,bj->aj", L, innovation)
        return JointStateEstimate(x_post[0], x_post[1], x_post[2], estimate.n + 1)
