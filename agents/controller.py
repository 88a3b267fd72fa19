"""One robot's controller step: layers 0, 1 and 2 and, in interaction mode, the internal-wrench
estimator and regulator, composed from the pure pieces of this package.

The step is synchronous: at step k robot i uses its own sensing of step k and its neighbours'
estimates published at step k-1 (their values at t_k), and publishes its own estimate for t_k+1.
It has no IO: the in-process engine and the Zenoh agent process both call `Agent.step`.

The step runs every control period, so it is written for numpy's per-call overhead (~1 us per
operation on these small arrays): constants are formed once in `Agent.__init__`, the neighbours'
estimates enter only through their sums, and the estimator states are replaced, never written in
place, so that the published estimate and the telemetry share them without copies.

Representations (docs/NOTES.md): x_i = [p; ZYX angles]; v_ref, u_f, J are analytic. Measured
wrenches arrive as world-frame [f; m] at the tool point, are shifted to the controlled frame's
origin (the tool in case 1, the object point p_o in case 2) and used there in geometric form:
J^T h_A = J_geo^T h_geo, so the torque is the same in either.

Numerical faults. Every step ends with one cheap screen of its outputs (tau, the estimates it
publishes, h_int_hat, u_f, kappa, pi_hat, the telemetry's norms): one concatenation and one dot
product, a few us. If any is NaN or inf, the step raises coop.core.errors.NumericalFault naming the
robot, the first non-finite quantity (its inputs first: a fault that arrives in the sensing or
a neighbour's estimate is named there) and the step, e.g. "robot 3: non-finite tau at step
1234". There is no recovery: a non-finite estimate would reach every neighbour within a step.
Torques beyond the actuators' limits are not an error here: the physics server clips and counts
them.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from agents import compiled, interaction
from agents.adaptive import (
    adapt_parameters,
    reference_joint_acceleration,
    reference_joint_velocity,
    slotine_li_torque,
)
from agents.estimator import JointStateEstimate, JointStateEstimator, PriorDynamics
from agents.kinematics import EndEffectorKinematics, EndEffectorState, shift_wrench
from agents.linalg import RANK_DEFICIENT, right_pinv, right_pinv_dot
from agents.nullspace import joint_limits, null_space_velocity_from_limits
from agents.observer import observer_rate_from_sum
from agents.prediction import predicted_reference, predicted_state
from agents.reference import (
    ReferenceState,
    reference_input_from_sums,
    reference_step,
    zeta_reference,
)
from agents.regressor import SlotineLiRegressor, identifiable_basis, parameter_vector
from agents.tasks import pseudo_inverse
from coop.core.config import EstimatorConfig, Gains
from coop.core.errors import ConfigError, NumericalFault, SingularityError
from coop.core.robots import get_robot_type
from coop.core.types import POSE as POSE  # agents.node reads it here
from coop.core.types import BasePose, ControlMode
from coop.model.robot import add_offset_frame, build_model, tool_frame_id
from coop.model.trajectory import PiecewiseReference

IDENTIFIABLE_SEED = 0  # the states sampled for the identifiable directions (telemetry only)

Reference = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class AgentConfig:
    """Everything robot i knows before the run starts."""

    agent_id: int
    index: int  # 0-based position of x_i in the stacked x
    n_agents: int
    robot: str
    base: BasePose
    neighbours: tuple[int, ...]
    J_sigma: np.ndarray  # (m, N p)
    gains: Gains
    control: ControlMode
    dt: float  # [s]
    q_start: np.ndarray  # planned initial joint configuration of this robot
    x_prior: np.ndarray  # (N, p) the team's planned initial x_j: the prior of x_hat^i(0)
    phi_reference: np.ndarray  # (3,) Euler angles near which x_i is unwrapped
    T_tool_frame: pin.SE3 | None = None  # the controlled frame in the tool frame (None: tool)
    reference: Reference | None = None  # sigma_d(t) and derivatives: leaders only (b_i = 1)
    h_int_d: np.ndarray = field(default_factory=lambda: np.zeros(POSE))  # [N, N m]
    object_mass: float = 3.0  # [kg] (Assumption 3.4: the object is known)
    object_inertia: tuple[float, float, float] = (0.05, 0.05, 0.1)  # [kg m^2] principal
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)  # [m/s^2]
    param_error: float = 0.15  # pi_hat(0) = pi (1 +- param_error), signs drawn from `seed`
    prior_error: float = 0.05  # sd of the error of the prior on the others' x_j [m, rad]
    seed: int = 0
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)  # own joint state
    # "numpy": this module's step, the readable reference; "numba": the same equations compiled
    # (agents.compiled), with a fall back to numpy and one warning where numba cannot load
    backend: str = "numpy"

    def __post_init__(self) -> None:
        if self.control not in ("kinematic", "interaction"):
            raise ConfigError(
                f"agent {self.agent_id}: unknown control mode '{self.control}' "
                "(valid: kinematic, interaction)"
            )
        if self.backend not in compiled.BACKENDS:
            raise ConfigError(
                f"agent {self.agent_id}: unknown backend '{self.backend}' "
                f"(valid: {', '.join(compiled.BACKENDS)})"
            )


@functools.lru_cache(maxsize=32)
def _identifiable_T(robot: str, base: BasePose) -> np.ndarray:
    """B^T (r, n_params) of agents.regressor.identifiable_basis for a robot type on its base:
    the same in every run (seeded), computed once per process (an SVD of 480 x 96: ~0.2-0.8 s).
    Shared: never written."""
    regressor = SlotineLiRegressor(build_model(get_robot_type(robot), base))
    return identifiable_basis(regressor, np.random.default_rng(IDENTIFIABLE_SEED)).T.copy()


@dataclass(frozen=True)
class Telemetry:
    """What robot i reports each step besides its torque (for records and metrics)."""

    x_hat: np.ndarray  # (N p,) estimate used at this step
    zeta_hat: np.ndarray  # (m,)
    h_int_hat: np.ndarray  # (6,) estimated internal wrench [N, N m] (zeros in kinematic mode)
    u_f: np.ndarray  # (6,)
    kappa: float
    pi_error: float  # ||pi_hat - pi|| / ||pi||
    s_norm: float  # ||q_sigma_dot - q_dot||
    # ||Y_g(q) (pi_hat - pi)|| [N m, N]: the gravity torque the adaptation still gets wrong
    gravity_mismatch: float = 0.0
    # ||B^T (pi_hat - pi)|| / ||B^T pi||, B a basis of the identifiable directions
    # (agents.regressor.identifiable_basis): the part of pi_error the adaptation can work off
    pi_error_identifiable: float = 0.0


@dataclass(frozen=True)
class EstimateOut:
    """What robot i sends its neighbours: its estimates for the next step."""

    x_hat: np.ndarray
    zeta_hat: np.ndarray
    zeta_hat_dot: np.ndarray


class Agent:
    """The controller of one robot; owns one Pinocchio Model and its Data."""

    def __init__(self, cfg: AgentConfig):
        self.cfg = cfg
        rt = get_robot_type(cfg.robot)
        self.model = build_model(rt, cfg.base)
        fid = tool_frame_id(self.model)
        if cfg.T_tool_frame is not None:
            fid = add_offset_frame(self.model, "controlled_frame", cfg.T_tool_frame)
        self.kin = EndEffectorKinematics(self.model, fid, cfg.phi_reference)
        T_frame_tool = (
            pin.SE3.Identity() if cfg.T_tool_frame is None else cfg.T_tool_frame.inverse()
        )
        self._p_frame_tool = T_frame_tool.translation.copy()
        self.regressor = SlotineLiRegressor(self.model)
        self.limits = joint_limits(
            self.model.lowerPositionLimit, self.model.upperPositionLimit, rt.arm_mask
        )
        g = cfg.gains
        self.J_sigma = np.asarray(cfg.J_sigma, float)
        self.J_sigma_pinv = pseudo_inverse(self.J_sigma)
        i0 = cfg.index * POSE
        self._task_rows = self.J_sigma_pinv[i0 : i0 + POSE].copy()  # Gamma_i J_sigma^+
        self._k_sigma_J_sigma = g.k_sigma * self.J_sigma
        self.pi_true = parameter_vector(self.model, rt.damping)
        self._pi_true_norm = float(np.linalg.norm(self.pi_true))
        # Telemetry of the adaptation (not used by the control law); the basis is the robot
        # type's, the same in every run.
        self._identifiable_T = _identifiable_T(cfg.robot, cfg.base)
        self._pi_true_identifiable_norm = float(
            np.linalg.norm(self._identifiable_T.dot(self.pi_true))
        )
        rng = np.random.default_rng([cfg.seed, cfg.agent_id])
        signs = rng.choice([-1.0, 1.0], size=self.pi_true.size)
        self.pi_hat = self.pi_true * (1.0 + cfg.param_error * signs)
        # The robot's own joint state from its sensing (agents/estimator.py). Its model is the
        # controller's prior pi_hat(0), not the plant's parameters.
        dynamics = None
        if cfg.estimator.kind == "kalman" and cfg.estimator.dynamics:
            dynamics = PriorDynamics(self.model, self.pi_hat, tool_frame_id(self.model))
        self.state_estimator = JointStateEstimator(
            cfg.estimator, cfg.dt, self.model.nv, dynamics, cfg.q_start
        )
        self.joint_estimate: JointStateEstimate | None = None
        self.tau_prev: np.ndarray | None = None  # the torque of the last step [N, N m]

        # Priors. Robot i knows its own start pose; of the others it knows only the plan of the
        # work-cell, wrong by `prior_error` (so x_tilde*(0) != 0, as in the paper); the task
        # reference is assumed to hold still at the prior (zeta_hat = k_sigma sigma(x_hat)).
        x0 = (
            EndEffectorKinematics(self.model, fid, cfg.phi_reference)
            .update(cfg.q_start, np.zeros(self.model.nv))
            .x
        )
        x_prior = np.array(cfg.x_prior, dtype=float).reshape(cfg.n_agents, POSE)
        x_prior = x_prior + rng.normal(0.0, cfg.prior_error, x_prior.shape)
        x_prior[cfg.index] = x0
        self.x_hat = x_prior.ravel()
        m = self.J_sigma.shape[0]
        if cfg.reference is not None:
            zeta_d, zeta_d_dot = zeta_reference(*cfg.reference(0.0), g.k_sigma)
            self.ref = ReferenceState(zeta_d.copy(), zeta_d_dot.copy())
        else:
            self.ref = ReferenceState(g.k_sigma * (self.J_sigma @ self.x_hat), np.zeros(m))
        self.momentum_observer: interaction.MomentumObserverState | None = None
        self.force_integral = interaction.ForceIntegralState(u_f=np.zeros(POSE))
        self.w_gravity = interaction.gravity_wrench(cfg.object_mass, np.asarray(cfg.gravity))
        self.object_inertia = np.diag(cfg.object_inertia)
        self._no_neighbours = (np.zeros(self.x_hat.size), np.zeros(m), np.zeros(m))
        self.backend = compiled.resolve_backend(cfg.backend)
        if self.backend == "numba":
            self._compiled = _CompiledStep(self)

    def estimate(self) -> EstimateOut:
        """The estimates this robot would publish now (before its first step: the priors)."""
        return EstimateOut(
            self.x_hat.copy(), self.ref.zeta_hat.copy(), self.ref.zeta_hat_dot.copy()
        )

    def step(
        self,
        k: int,
        q: np.ndarray,
        q_dot: np.ndarray,
        wrench_tool: np.ndarray,
        neighbours: Sequence[EstimateOut],
        ages: Sequence[int] | None = None,
    ) -> tuple[np.ndarray, EstimateOut, Telemetry]:
        """One control period.

        Args:
            k: step index (t = k dt).
            q, q_dot: sensed joint positions and velocities [m, rad, m/s, rad/s]; the
                controller uses its estimate of them (cfg.estimator, agents/estimator.py).
            wrench_tool: sensed wrench the tool exerts on the object, world frame [f; m] about
                the tool point [N, N m].
            neighbours: the neighbours' estimates published at step k-1, in `cfg.neighbours`
                order.
            ages: each neighbour's estimate's extra age [steps]: k - 1 - the step it was sent
                at (0 when it is current; a late or lost message leaves an older one in use).
                Used by the receiver-side prediction (gains.prediction_horizon > 0) only; None:
                every estimate current.

        Returns:
            (tau, estimate for step k+1, telemetry).
        """
        if self.backend == "numba":
            return self._compiled.step(k, q, q_dot, wrench_tool, neighbours, ages)
        cfg, g = self.cfg, self.cfg.gains
        dt = cfg.dt
        ref = self.ref
        q_sensed, q_dot_sensed = q, q_dot
        joint = self.state_estimator.step(self.joint_estimate, q, q_dot, wrench_tool, self.tau_prev)
        self.joint_estimate = joint
        q, q_dot = joint.q, joint.q_dot
        ee = self.kin.update(q, q_dot)

        # Layer 0: the task reference.
        n_neighbours = len(neighbours)
        x_hat_sum, zeta_hat_sum, zeta_hat_dot_sum = self._neighbour_sums(neighbours, ages)
        leader_ref = None
        if cfg.reference is not None:
            leader_ref = zeta_reference(*cfg.reference(k * dt), g.k_sigma)
        u_zeta = reference_input_from_sums(
            ref,
            zeta_hat_sum,
            zeta_hat_dot_sum,
            n_neighbours,
            leader_ref,
            g.k1,
            g.k2,
            g.boundary_layer,
            g.reference_law,
            g.k_d,
            g.k_p,
        )

        # Layer 1: the state observer and the task-space reference velocity.
        x_hat_dot, gamma_hat = observer_rate_from_sum(
            self.x_hat,
            x_hat_sum,
            n_neighbours,
            cfg.index,
            ee.x,
            ref.zeta_hat,
            self.J_sigma,
            self.J_sigma_pinv,
            g.k_o,
            g.k_sigma,
        )
        gamma_hat_dot = ref.zeta_hat_dot - self._k_sigma_J_sigma.dot(x_hat_dot)
        v_task = self._task_rows.dot(gamma_hat)
        v_task_dot = self._task_rows.dot(gamma_hat_dot)

        # Wrench at the controlled frame's origin, geometric, world axes.
        p_frame = ee.x[:3]
        h_geo = shift_wrench(wrench_tool, self._tool_position(ee), p_frame)

        # Interaction mode: internal wrench estimate and its integral regulator.
        interacting = cfg.control == "interaction"
        u_f = self.force_integral.u_f
        if interacting:
            momentum = interaction.object_momentum(
                cfg.object_mass, self.object_inertia, ee.R, ee.twist
            )
            if self.momentum_observer is None:
                self.momentum_observer = interaction.momentum_observer_init(momentum)
            else:
                self.momentum_observer = interaction.momentum_observer_step(
                    self.momentum_observer, momentum, h_geo, self.w_gravity, g.k_momentum, dt
                )
            theta = self.momentum_observer.theta
            h_int_hat = interaction.internal_wrench_estimate(h_geo, theta, cfg.n_agents)
            h_int_err = cfg.h_int_d - h_int_hat
            u_f_dot = g.k_f * h_int_err
            # u_f is a twist correction in world axes; the task space is analytic: x_dot = E twist.
            v_ref = v_task + ee.E.dot(u_f)
            v_ref_dot = v_task_dot + ee.E.dot(u_f_dot) + ee.E_dot.dot(u_f)
        else:
            h_int_hat = np.zeros(POSE)
            v_ref, v_ref_dot = v_task, v_task_dot

        # Layer 2: reference joint motion, the regressor and the torque.
        try:
            J_pinv = right_pinv(ee.J)
        except SingularityError as exc:
            raise SingularityError(f"robot {cfg.agent_id}: {exc} at step {k}") from None
        J_pinv_dot = right_pinv_dot(ee.J, J_pinv, ee.J_dot)
        qn_dot, qn_ddot = null_space_velocity_from_limits(
            ee.J, J_pinv, ee.J_dot, J_pinv_dot, q, q_dot, self.limits, g.k_n
        )
        q_sigma_dot = reference_joint_velocity(J_pinv, v_ref, qn_dot)
        q_sigma_ddot = reference_joint_acceleration(J_pinv, J_pinv_dot, v_ref, v_ref_dot, qn_ddot)
        s = q_sigma_dot - q_dot
        Y = self.regressor(q, q_dot, q_sigma_dot, q_sigma_ddot)
        if interacting:
            kappa_i = interaction.kappa(v_task - ee.x_dot, h_int_err, u_f, g.k_f, s, g.eps)
            wrench = interaction.interaction_wrench(
                h_geo, theta, cfg.n_agents, cfg.h_int_d, g.k_f, u_f
            )
            delta_tau = ee.J_geo.T.dot(wrench) + kappa_i * s
            self.force_integral = interaction.force_integral_step(
                self.force_integral, h_int_err, g.k_f, dt
            )
        else:
            kappa_i = 0.0
            delta_tau = ee.J_geo.T.dot(h_geo)
        tau = slotine_li_torque(Y, self.pi_hat, s, g.k_q, delta_tau)
        self.tau_prev = tau

        pi_deviation = self.pi_hat - self.pi_true
        gravity_error = self.regressor.gravity(q).dot(pi_deviation)
        seen = self._identifiable_T.dot(pi_deviation)
        telemetry = Telemetry(
            x_hat=self.x_hat,
            zeta_hat=ref.zeta_hat,
            h_int_hat=h_int_hat,
            u_f=self.force_integral.u_f,
            kappa=float(kappa_i),
            pi_error=math.sqrt(float(pi_deviation.dot(pi_deviation))) / self._pi_true_norm,
            s_norm=math.sqrt(float(s.dot(s))),
            gravity_mismatch=math.sqrt(float(gravity_error.dot(gravity_error))),
            pi_error_identifiable=math.sqrt(float(seen.dot(seen)))
            / self._pi_true_identifiable_norm,
        )

        # Integrate the estimators for t_k+1 (new arrays: the telemetry holds the old ones).
        self.pi_hat = adapt_parameters(self.pi_hat, Y, s, g.k_pi, dt)
        self.x_hat = self.x_hat + dt * x_hat_dot
        self.ref = reference_step(ref, u_zeta, dt)
        estimate = EstimateOut(self.x_hat, self.ref.zeta_hat, self.ref.zeta_hat_dot)
        screen = np.concatenate(
            (
                tau,
                self.x_hat,
                self.ref.zeta_hat,
                self.ref.zeta_hat_dot,
                h_int_hat,
                self.force_integral.u_f,
                self.pi_hat,
                joint.d,
            )
        )
        # NaN or inf anywhere (or a value above ~1e154, whose square overflows: the norms in
        # the telemetry overflow there too, and a message cannot carry them)
        scalars = (
            kappa_i
            + telemetry.s_norm
            + telemetry.pi_error
            + telemetry.gravity_mismatch
            + telemetry.pi_error_identifiable
        )
        if not math.isfinite(screen.dot(screen) + scalars):
            self._raise_if_not_finite(
                k, q_sensed, q_dot_sensed, wrench_tool, neighbours, tau, telemetry
            )
        return tau, estimate, telemetry

    def _raise_if_not_finite(
        self,
        k: int,
        q: np.ndarray,
        q_dot: np.ndarray,
        wrench_tool: np.ndarray,
        neighbours: Sequence[EstimateOut],
        tau: np.ndarray | None,
        telemetry: Telemetry | None,
    ) -> None:
        """NumericalFault naming the first non-finite quantity of step k, inputs first, then
        this step's outputs (the new state; tau and telemetry where there are some); nothing
        if all are finite (the screen's dot product overflowed on huge but finite values)."""
        joint = self.joint_estimate
        outputs: dict[str, np.ndarray | float | None] = {}
        if joint is not None:
            outputs |= {
                "q (estimate)": joint.q,
                "q_dot (estimate)": joint.q_dot,
                "joint disturbance (estimate)": joint.d,
            }
        if telemetry is not None:
            outputs |= {"h_int_hat": telemetry.h_int_hat, "u_f": self.force_integral.u_f}
            outputs |= {"kappa": telemetry.kappa, "tau": tau, "s_norm": telemetry.s_norm}
        outputs |= {
            "x_hat": self.x_hat,
            "zeta_hat": self.ref.zeta_hat,
            "zeta_hat_dot": self.ref.zeta_hat_dot,
            "pi_hat": self.pi_hat,
        }
        if telemetry is not None:
            outputs |= {
                "pi_error": telemetry.pi_error,
                "gravity_mismatch": telemetry.gravity_mismatch,
                "pi_error_identifiable": telemetry.pi_error_identifiable,
            }
        named: list[tuple[str, np.ndarray | float | None]] = [
            ("q (sensed)", q),
            ("q_dot (sensed)", q_dot),
            ("wrench (sensed)", wrench_tool),
        ]
        for j, e in zip(self.cfg.neighbours, neighbours, strict=False):
            named += [
                (f"x_hat from robot {j}", e.x_hat),
                (f"zeta_hat from robot {j}", e.zeta_hat),
                (f"zeta_hat_dot from robot {j}", e.zeta_hat_dot),
            ]
        named += list(outputs.items())
        for name, value in named:
            if value is not None and not np.all(np.isfinite(value)):
                raise NumericalFault(f"robot {self.cfg.agent_id}: non-finite {name} at step {k}")

    def rejoin(self, q: np.ndarray, q_dot: np.ndarray, neighbours: Sequence[EstimateOut]) -> None:
        """Re-initialise the estimators of a controller that joins a running team (a restarted
        process has lost its own) from its neighbours' newest estimates: x_hat and the task
        reference estimate are the neighbours' mean, with its own x_i as sensed; pi_hat keeps
        its prior, and the momentum observer, the force integral and the joint-state estimate
        start afresh (the latter from this step's reading)."""
        if not neighbours:
            raise ValueError(f"agent {self.cfg.agent_id}: cannot rejoin without neighbours")
        x_hat = np.mean([e.x_hat for e in neighbours], axis=0)
        i0 = self.cfg.index * POSE
        x_hat[i0 : i0 + POSE] = self.kin.update(q, q_dot).x
        self.x_hat = x_hat
        self.ref = ReferenceState(
            np.mean([e.zeta_hat for e in neighbours], axis=0),
            np.mean([e.zeta_hat_dot for e in neighbours], axis=0),
        )
        self.momentum_observer = None
        self.force_integral = interaction.ForceIntegralState(u_f=np.zeros(POSE))
        self.joint_estimate = None
        self.tau_prev = None

    def _neighbour_sums(
        self, neighbours: Sequence[EstimateOut], ages: Sequence[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """sum_j x_hat^j, sum_j zeta_hat_j and sum_j zeta_hat_dot_j over the neighbours (zeros
        without neighbours): all that layers 0 and 1 need of them (a_ij = 1), as new arrays.
        With gains.prediction_horizon > 0 and `ages`, each neighbour's estimate is first
        predicted by its age (predicted_estimate)."""
        if not neighbours:
            return self._no_neighbours
        horizon = self.cfg.gains.prediction_horizon
        if horizon > 0 and ages is not None:
            neighbours = [
                self._predicted(e, a * self.cfg.dt) if 0 < a <= horizon else e
                for e, a in zip(neighbours, ages, strict=True)
            ]
        if len(neighbours) == 1:  # copies: new, writable arrays (the compiled step needs them)
            (e,) = neighbours
            return e.x_hat.copy(), e.zeta_hat.copy(), e.zeta_hat_dot.copy()
        first, *others = neighbours
        x_hat_sum, zeta_hat_sum, zeta_hat_dot_sum = first.x_hat, first.zeta_hat, first.zeta_hat_dot
        for e in others:
            x_hat_sum = x_hat_sum + e.x_hat
            zeta_hat_sum = zeta_hat_sum + e.zeta_hat
            zeta_hat_dot_sum = zeta_hat_dot_sum + e.zeta_hat_dot
        return x_hat_sum, zeta_hat_sum, zeta_hat_dot_sum

    def _predicted(self, e: EstimateOut, h: float) -> EstimateOut:
        """A neighbour's estimate extrapolated over h [s] (agents/prediction.py)."""
        x_hat = predicted_state(
            e.x_hat, e.zeta_hat, h, self.J_sigma, self.J_sigma_pinv, self.cfg.gains.k_sigma
        )
        return EstimateOut(
            x_hat, predicted_reference(e.zeta_hat, e.zeta_hat_dot, h), e.zeta_hat_dot
        )

    def _tool_position(self, ee: EndEffectorState) -> np.ndarray:
        """World position of the tool point, from the controlled frame's pose [m]."""
        return ee.x[:3] + ee.R.dot(self._p_frame_tool)

    def state_bytes(self) -> bytes:
        """Every number of this controller's state, for the run's state hash."""
        parts = [
            self.x_hat,
            self.ref.zeta_hat,
            self.ref.zeta_hat_dot,
            self.pi_hat,
            self.force_integral.u_f,
        ]
        if self.momentum_observer is not None:
            mo = self.momentum_observer
            parts += [mo.integral, mo.theta, mo.momentum0]
        if self.cfg.estimator.kind != "none":  # the raw sensing keeps no state of its own
            if self.joint_estimate is not None:
                parts.append(self.joint_estimate.as_array())
            if self.tau_prev is not None:
                parts.append(self.tau_prev)
        return b"".join(np.ascontiguousarray(p, dtype=np.float64).tobytes() for p in parts)


# The Pinocchio calls of the compiled step, looked up once
_frame_jacobian = pin.getFrameJacobian
_frame_jacobian_dot = pin.getFrameJacobianTimeVariation
_regressor = pin.computeJointTorqueRegressor
_WORLD_ALIGNED = pin.LOCAL_WORLD_ALIGNED


class _CompiledStep:
    """Agent.step with the numba kernels of agents.compiled (backend "numba"): the same
    equations in the same order as the numpy step above, the Pinocchio calls in between. It
    reads and replaces the agent's own state (x_hat, ref, pi_hat, the estimators), so
    estimate(), rejoin() and state_bytes() serve both backends."""

    def __init__(self, agent: Agent):
        cfg, g = agent.cfg, agent.cfg.gains
        self.agent = agent
        kernels = compiled.kernels()
        self._piecewise_zeta = kernels["piecewise_zeta"]
        self._prior_torque = kernels["prior_torque"]
        self._kalman_correct = kernels["kalman_correct"]
        self._control = kernels["control"]
        self._finish = kernels["finish"]
        params = np.zeros(compiled.P_SIZE)
        params[compiled.P_K1] = g.k1
        params[compiled.P_K2] = g.k2
        params[compiled.P_BOUNDARY] = g.boundary_layer
        params[compiled.P_LAW] = compiled.REFERENCE_LAW_CODES[g.reference_law]
        params[compiled.P_K_D] = g.k_d
        params[compiled.P_K_P] = g.k_p
        params[compiled.P_K_O] = g.k_o
        params[compiled.P_K_SIGMA] = g.k_sigma
        params[compiled.P_K_N] = g.k_n
        params[compiled.P_K_F] = g.k_f
        params[compiled.P_EPS] = g.eps
        params[compiled.P_K_MOMENTUM] = g.k_momentum
        params[compiled.P_DT] = cfg.dt
        params[compiled.P_MASS] = cfg.object_mass
        params[compiled.P_N_AGENTS] = cfg.n_agents
        params[compiled.P_INDEX] = cfg.index
        params[compiled.P_INTERACTING] = cfg.control == "interaction"
        params[compiled.P_LEADER] = cfg.reference is not None
        self._params = params
        self._interacting = cfg.control == "interaction"
        self._tool_frame = tool_frame_id(agent.model)
        self._reference = (
            cfg.reference.arrays() if isinstance(cfg.reference, PiecewiseReference) else None
        )
        m = agent.J_sigma.shape[0]
        nv = agent.model.nv
        self._zeros_2m = np.zeros(2 * m)
        self._zeros_nv = np.zeros(nv)
        self._nv, self._n_state, self._m = nv, agent.x_hat.size, m
        self._empty = np.zeros(0)
        self._h_int_d = np.asarray(cfg.h_int_d, dtype=float)
        self._q_mid, self._limit_weight = agent.limits.q_mid, agent.limits.weight
        self._dt, self._k_sigma, self._k_q = cfg.dt, g.k_sigma, g.k_q
        self._adaptation_rate = cfg.dt / g.k_pi
        # Where each result lies in `control`'s output (compiled.control_layout)
        o_phi, _, _, o_qsdd, o_v1, o_v2, _, o_x, o_z, o_zd, o_mo, o_h, o_uf, _ = (
            compiled.control_layout(nv, self._n_state, m)
        )
        self._at_phi = slice(o_phi, o_phi + 3)
        self._at_q_sigma_ddot = slice(o_qsdd, o_qsdd + nv)
        self._at_v1, self._at_v2 = slice(o_v1, o_v1 + nv), slice(o_v2, o_v2 + nv)
        self._at_x_hat = slice(o_x, o_x + self._n_state)
        self._at_zeta_hat, self._at_zeta_hat_dot = slice(o_z, o_z + m), slice(o_zd, o_zd + m)
        self._at_momentum = slice(o_mo, o_mo + 18)
        self._at_h_int, self._at_u_f = slice(o_h, o_h + POSE), slice(o_uf, o_uf + POSE)
        # The joint-state estimator's parts the Kalman step reads (the others: its `step`)
        estimator = agent.state_estimator
        self._kalman = estimator.cfg.kind == "kalman"
        self._kalman_gains: np.ndarray = estimator.gains
        dynamics = estimator.dynamics
        self._prior = dynamics if isinstance(dynamics, PriorDynamics) else None
        self._dynamics = dynamics
        # The momentum observer's state as the kernel keeps it, [integral, theta, momentum0],
        # and the MomentumObserverState of views into it that the agent holds.
        self._momentum_flat = self._empty
        self._momentum_state: interaction.MomentumObserverState | None = None

    def _joint_state(
        self, q: np.ndarray, q_dot: np.ndarray, wrench_tool: np.ndarray
    ) -> JointStateEstimate:
        """The Kalman step of JointStateEstimator.step (the other kinds: that method)."""
        agent = self.agent
        prev, tau_prev = agent.joint_estimate, agent.tau_prev
        if not self._kalman or prev is None:
            return agent.state_estimator.step(prev, q, q_dot, wrench_tool, tau_prev)
        a_model = self._zeros_nv
        prior = self._prior
        if prior is not None and tau_prev is not None:
            # The tool Jacobian at the previous estimate: the kinematics of the previous step
            # are still in the controller's Data (PriorDynamics computes it afresh).
            J_tool = _frame_jacobian(agent.model, agent.kin.data, self._tool_frame, _WORLD_ALIGNED)
            tau_net = self._prior_torque(
                tau_prev, prior.effort, prior.friction, prev.q_dot, J_tool, wrench_tool
            )
            a_model = pin.aba(prior.model, prior.data, prev.q, prev.q_dot, tau_net)
        elif self._dynamics is not None and tau_prev is not None:
            a_model = self._dynamics(prev.q, prev.q_dot, tau_prev, wrench_tool)
        gains = self._kalman_gains
        L = gains[min(prev.n - 1, len(gains) - 1)]
        x = self._kalman_correct(prev.q, prev.q_dot, prev.d, a_model, self._dt, L, q, q_dot)
        nv = self._nv
        return JointStateEstimate(x[:nv], x[nv : 2 * nv], x[2 * nv :], prev.n + 1)

    def step(
        self,
        k: int,
        q: np.ndarray,
        q_dot: np.ndarray,
        wrench_tool: np.ndarray,
        neighbours: Sequence[EstimateOut],
        ages: Sequence[int] | None = None,
    ) -> tuple[np.ndarray, EstimateOut, Telemetry]:
        agent = self.agent
        # The kernels are compiled for writable arrays only (agents.compiled.kernels): copies of
        # read-only inputs (decoded messages are read-only views of their payload).
        if not q.flags.writeable:
            q = q.copy()
        if not q_dot.flags.writeable:
            q_dot = q_dot.copy()
        if not wrench_tool.flags.writeable:
            wrench_tool = wrench_tool.copy()
        joint = self._joint_state(q, q_dot, wrench_tool)
        agent.joint_estimate = joint

        model, data, frame = agent.model, agent.kin.data, agent.kin.frame_id
        pin.computeJointJacobiansTimeVariation(model, data, joint.q, joint.q_dot)
        T_world_frame = pin.updateFramePlacement(model, data, frame).homogeneous
        J_geo = _frame_jacobian(model, data, frame, _WORLD_ALIGNED)
        J_geo_dot = _frame_jacobian_dot(model, data, frame, _WORLD_ALIGNED)

        x_hat_sum, zeta_hat_sum, zeta_hat_dot_sum = agent._neighbour_sums(neighbours, ages)
        zeta_ref = self._zeros_2m
        if self._reference is not None:
            zeta_ref = self._piecewise_zeta(k * self._dt, self._k_sigma, *self._reference)
        elif agent.cfg.reference is not None:
            t = k * self._dt
            zeta_ref = np.concatenate(zeta_reference(*agent.cfg.reference(t), self._k_sigma))
        params = self._params
        params[compiled.P_N_NEIGHBOURS] = len(neighbours)
        momentum = agent.momentum_observer
        if momentum is None:
            momentum_flat = self._empty
        elif momentum is self._momentum_state:
            momentum_flat = self._momentum_flat
        else:
            momentum_flat = np.concatenate((momentum.integral, momentum.theta, momentum.momentum0))
        ref = agent.ref
        u_f = agent.force_integral.u_f
        out, kappa_i, pinv_ok, screen = self._control(
            params,
            joint.q,
            joint.q_dot,
            T_world_frame,
            J_geo,
            J_geo_dot,
            agent.kin._phi_prev,
            agent.x_hat,
            x_hat_sum,
            ref.zeta_hat,
            ref.zeta_hat_dot,
            zeta_hat_sum,
            zeta_hat_dot_sum,
            zeta_ref,
            agent.J_sigma,
            agent.J_sigma_pinv,
            agent._task_rows,
            agent._p_frame_tool,
            wrench_tool,
            agent.object_inertia,
            agent.w_gravity,
            momentum_flat,
            self._h_int_d,
            u_f,
            self._q_mid,
            self._limit_weight,
        )
        agent.kin._phi_prev = out[self._at_phi]
        if not pinv_ok:
            agent._raise_if_not_finite(k, q, q_dot, wrench_tool, neighbours, None, None)
            raise SingularityError(f"robot {agent.cfg.agent_id}: {RANK_DEFICIENT} at step {k}")
        interacting = self._interacting
        if interacting:
            self._momentum_flat = momentum_next = out[self._at_momentum]
            agent.momentum_observer = self._momentum_state = interaction.MomentumObserverState(
                momentum_next[:6], momentum_next[6:12], momentum_next[12:]
            )

        regressor_data = agent.regressor.data
        q_sigma_ddot = out[self._at_q_sigma_ddot]
        regressor_1 = _regressor(model, regressor_data, joint.q, out[self._at_v1], q_sigma_ddot)
        regressor_2 = _regressor(model, regressor_data, joint.q, out[self._at_v2], q_sigma_ddot)
        regressor_gravity = _regressor(
            model, regressor_data, joint.q, self._zeros_nv, self._zeros_nv
        )
        tau_pi, tau_pi_sq, deviation_sq, gravity_sq, seen_sq, s_sq = self._finish(
            regressor_1,
            regressor_2,
            regressor_gravity,
            agent.pi_hat,
            agent.pi_true,
            agent._identifiable_T,
            out,
            self._n_state,
            self._m,
            self._k_q,
            self._adaptation_rate,
        )
        nv = self._nv
        agent.tau_prev = tau = tau_pi[:nv]
        agent.pi_hat = tau_pi[nv:]
        if interacting:
            u_f = out[self._at_u_f]
            agent.force_integral = interaction.ForceIntegralState(u_f=u_f)
            h_int_hat = out[self._at_h_int]
        else:
            h_int_hat = np.zeros(POSE)
        telemetry = Telemetry(
            agent.x_hat,
            ref.zeta_hat,
            h_int_hat,
            u_f,
            kappa_i,
            math.sqrt(deviation_sq) / agent._pi_true_norm,
            math.sqrt(s_sq),
            math.sqrt(gravity_sq),
            math.sqrt(seen_sq) / agent._pi_true_identifiable_norm,
        )
        agent.x_hat = x_hat = out[self._at_x_hat]
        agent.ref = ref = ReferenceState(out[self._at_zeta_hat], out[self._at_zeta_hat_dot])
        estimate = EstimateOut(x_hat, ref.zeta_hat, ref.zeta_hat_dot)
        # The numpy step's screen: the squares `control` and `finish` summed and the
        # telemetry's. The joint estimate is in it through s = q_sigma_dot - q_dot and the
        # kinematics of q; its disturbance d is finite while q_dot is (d_k = d_k-1 + L e_k).
        screen += tau_pi_sq + deviation_sq + gravity_sq + seen_sq
        if not math.isfinite(screen):
            agent._raise_if_not_finite(k, q, q_dot, wrench_tool, neighbours, tau, telemetry)
        return tau, estimate, telemetry
