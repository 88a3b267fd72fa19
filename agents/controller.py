"""One robot's controller: its configuration (`AgentConfig`), its constants and its state
(`Agent`), and the step, which one of two backends runs:

    numpy   agents.numpy_step: the readable reference, composed from the pure pieces of this
            package (each an equation of docs/NOTES.md)
    numba   agents.compiled_step: the same equations as the numba kernels of agents.kernels,
            each compared with its numpy twin (tests/agents/test_kernels.py)

The step is synchronous: at step k robot i uses its own sensing of step k and its neighbours'
estimates published at step k-1 (their values at t_k), and publishes its own estimate for t_k+1.
It has no IO: the in-process engine and the Zenoh agent process both call `Agent.step`. Both
backends read the agent's constants (formed once here) and its `AgentState` (agents/state.py)
and return the next state, which `Agent.step` keeps.

Representations (docs/NOTES.md): x_i = [p; ZYX angles]; v_ref, u_f, J are analytic. Measured
wrenches arrive as world-frame [f; m] at the tool point, are shifted to the controlled frame's
origin (the tool in case 1, the object point p_o in case 2) and used there in geometric form:
J^T h_A = J_geo^T h_geo, so the torque is the same in either.

Numerical faults. Every step ends with one cheap screen of its outputs (tau, the estimates it
publishes, h_int_hat, u_f, kappa, pi_hat, the telemetry's norms): one concatenation and one dot
product, a few us. If any is NaN or inf, the step raises coop.core.errors.NumericalFault naming the
robot, the first non-finite quantity (its inputs first: a fault that arrives in the sensing or
a neighbour's estimate is named there) and the step, e.g. "robot 3: non-finite tau at step
1234"; a rank-deficient Jacobian raises SingularityError likewise. There is no recovery: a
non-finite estimate would reach every neighbour within a step. Torques beyond the actuators'
limits are not an error here: the physics server clips and counts them.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from agents import compiled, interaction
from agents.estimator import JointStateEstimator, PriorDynamics
from agents.kinematics import EndEffectorKinematics
from agents.nullspace import joint_limits
from agents.prediction import predicted_reference, predicted_state
from agents.reference import ReferenceState, zeta_reference
from agents.state import AgentState, EstimateOut, Telemetry
from agents.tasks import pseudo_inverse
from coop.core.config import EstimatorConfig, Gains
from coop.core.errors import ConfigError, NumericalFault
from coop.core.robots import get_robot_type
from coop.core.types import POSE as POSE  # agents.node reads it here
from coop.core.types import Backend, BasePose, ControlMode
from coop.model.regressor import SlotineLiRegressor, parameter_vector
from coop.model.robot import add_offset_frame, build_model, tool_frame_id

__all__ = ["POSE", "Agent", "AgentConfig", "EstimateOut", "Telemetry"]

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
    # pi_hat(0) = pi_nominal (1 +- param_error), pi_nominal the robot type's catalogue
    # parameters (its URDF and damping), the signs drawn from `seed`
    param_error: float = 0.15
    prior_error: float = 0.05  # sd of the error of the prior on the others' x_j [m, rad]
    seed: int = 0
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)  # own joint state
    # None: the default ($COOP_BACKEND, else numba), resolved by agents.compiled.resolve_backend,
    # which falls back to numpy with one warning where numba cannot load
    backend: Backend | None = None

    def __post_init__(self) -> None:
        if self.control not in ("kinematic", "interaction"):
            raise ConfigError(
                f"agent {self.agent_id}: unknown control mode '{self.control}' "
                "(valid: kinematic, interaction)"
            )
        if self.backend is not None and self.backend not in compiled.BACKENDS:
            raise ConfigError(
                f"agent {self.agent_id}: unknown backend '{self.backend}' "
                f"(valid: {', '.join(compiled.BACKENDS)})"
            )


StepResult = tuple[np.ndarray, EstimateOut, Telemetry, AgentState]


class Agent:
    """The controller of one robot: its constants (formed once: the Pinocchio model and its
    Data, the task's matrices, the limits, the estimators' gains), its `state` and the step of
    its backend."""

    def __init__(self, cfg: AgentConfig):
        self.cfg = cfg
        rt = get_robot_type(cfg.robot)
        self.model = build_model(rt, cfg.base)
        self.tool_frame = tool_frame_id(self.model)
        fid = self.tool_frame
        if cfg.T_tool_frame is not None:
            fid = add_offset_frame(self.model, "controlled_frame", cfg.T_tool_frame)
        self.kin = EndEffectorKinematics(self.model, fid, cfg.phi_reference)
        T_frame_tool = (
            pin.SE3.Identity() if cfg.T_tool_frame is None else cfg.T_tool_frame.inverse()
        )
        self.p_frame_tool = T_frame_tool.translation.copy()  # the tool point in the frame [m]
        self.regressor = SlotineLiRegressor(self.model)
        self.limits = joint_limits(
            self.model.lowerPositionLimit, self.model.upperPositionLimit, rt.arm_mask
        )
        g = cfg.gains
        self.J_sigma = np.asarray(cfg.J_sigma, float)
        self.J_sigma_pinv = pseudo_inverse(self.J_sigma)
        i0 = cfg.index * POSE
        self.task_rows = self.J_sigma_pinv[i0 : i0 + POSE].copy()  # Gamma_i J_sigma^+
        self.k_sigma_J_sigma = g.k_sigma * self.J_sigma
        rng = np.random.default_rng([cfg.seed, cfg.agent_id])
        pi_nominal = parameter_vector(self.model, rt.damping)
        signs = rng.choice([-1.0, 1.0], size=pi_nominal.size)
        pi_hat = pi_nominal * (1.0 + cfg.param_error * signs)
        # The robot's own joint state from its sensing (agents/estimator.py). Its model is the
        # controller's prior pi_hat(0).
        dynamics = None
        if cfg.estimator.kind == "kalman" and cfg.estimator.dynamics:
            dynamics = PriorDynamics(self.model, pi_hat, self.tool_frame)
        self.state_estimator = JointStateEstimator(
            cfg.estimator, cfg.dt, self.model.nv, dynamics, cfg.q_start
        )
        self.w_gravity = interaction.gravity_wrench(cfg.object_mass, np.asarray(cfg.gravity))
        self.object_inertia = np.diag(cfg.object_inertia)
        m = self.J_sigma.shape[0]
        self.no_neighbours = (np.zeros(cfg.n_agents * POSE), np.zeros(m), np.zeros(m))

        # Priors. Robot i knows its own start pose; of the others it knows only the plan of the
        # work-cell, wrong by `prior_error` (so x_tilde*(0) != 0, as in the paper); the task
        # reference is assumed to hold still at the prior (zeta_hat = k_sigma sigma(x_hat)).
        phi = np.asarray(cfg.phi_reference, dtype=float)
        x0 = self.kin.update(cfg.q_start, np.zeros(self.model.nv), phi).x
        x_prior = np.array(cfg.x_prior, dtype=float).reshape(cfg.n_agents, POSE)
        x_prior = x_prior + rng.normal(0.0, cfg.prior_error, x_prior.shape)
        x_prior[cfg.index] = x0
        x_hat = x_prior.ravel()
        if cfg.reference is not None:
            zeta_d, zeta_d_dot = zeta_reference(*cfg.reference(0.0), g.k_sigma)
            ref = ReferenceState(zeta_d.copy(), zeta_d_dot.copy())
        else:
            ref = ReferenceState(g.k_sigma * (self.J_sigma @ x_hat), np.zeros(m))
        force_integral = interaction.ForceIntegralState(u_f=np.zeros(POSE))
        self.state = AgentState(x_hat, ref, pi_hat, phi, force_integral)
        self.backend: Backend = compiled.resolve_backend(cfg.backend)
        # the backend's step: numpy_step bound to this agent, or its CompiledStep
        self.backend_step: Callable[..., StepResult]
        if self.backend == "numba":
            from agents.compiled_step import CompiledStep

            self.backend_step = CompiledStep(self)
        else:
            from agents.numpy_step import numpy_step

            self.backend_step = functools.partial(numpy_step, self)

    def estimate(self) -> EstimateOut:
        """The estimates this robot would publish now (before its first step: the priors)."""
        s = self.state
        return EstimateOut(s.x_hat.copy(), s.ref.zeta_hat.copy(), s.ref.zeta_hat_dot.copy())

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
        tau, estimate, telemetry, self.state = self.backend_step(
            self.state, k, q, q_dot, wrench_tool, neighbours, ages
        )
        return tau, estimate, telemetry

    def leader_reference(self, k: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(zeta_d, zeta_d_dot) at t_k for a leader, None for the others."""
        if self.cfg.reference is None:
            return None
        return zeta_reference(*self.cfg.reference(k * self.cfg.dt), self.cfg.gains.k_sigma)

    def neighbour_sums(
        self, neighbours: Sequence[EstimateOut], ages: Sequence[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """sum_j x_hat^j, sum_j zeta_hat_j and sum_j zeta_hat_dot_j over the neighbours (zeros
        without neighbours): all that layers 0 and 1 need of them (a_ij = 1), as new arrays.
        With gains.prediction_horizon > 0 and `ages`, each neighbour's estimate is first
        predicted by its age (agents/prediction.py)."""
        if not neighbours:
            return self.no_neighbours
        horizon = self.cfg.gains.prediction_horizon
        if horizon > 0 and ages is not None:
            neighbours = [
                self._predicted(e, a * self.cfg.dt) if 0 < a <= horizon else e
                for e, a in zip(neighbours, ages, strict=True)
            ]
        first = neighbours[0]
        if len(neighbours) == 1:  # copies: new, writable arrays (the compiled step needs them)
            return first.x_hat.copy(), first.zeta_hat.copy(), first.zeta_hat_dot.copy()
        second = neighbours[1]
        x_hat_sum = first.x_hat + second.x_hat
        zeta_hat_sum = first.zeta_hat + second.zeta_hat
        zeta_hat_dot_sum = first.zeta_hat_dot + second.zeta_hat_dot
        for e in neighbours[2:]:  # in place into the new sums: the same additions in order
            x_hat_sum += e.x_hat
            zeta_hat_sum += e.zeta_hat
            zeta_hat_dot_sum += e.zeta_hat_dot
        return x_hat_sum, zeta_hat_sum, zeta_hat_dot_sum

    def _predicted(self, e: EstimateOut, h: float) -> EstimateOut:
        """A neighbour's estimate extrapolated over h [s] (agents/prediction.py)."""
        x_hat = predicted_state(
            e.x_hat, e.zeta_hat, h, self.J_sigma, self.J_sigma_pinv, self.cfg.gains.k_sigma
        )
        return EstimateOut(
            x_hat, predicted_reference(e.zeta_hat, e.zeta_hat_dot, h), e.zeta_hat_dot
        )

    def raise_if_not_finite(
        self,
        state: AgentState,
        k: int,
        q: np.ndarray,
        q_dot: np.ndarray,
        wrench_tool: np.ndarray,
        neighbours: Sequence[EstimateOut],
        tau: np.ndarray | None,
        telemetry: Telemetry | None,
    ) -> None:
        """NumericalFault naming the first non-finite quantity of step k, inputs first, then
        this step's outputs (the new `state`; tau and telemetry where there are some); nothing
        if all are finite (the screen's dot product overflowed on huge but finite values)."""
        joint = state.joint_estimate
        outputs: dict[str, np.ndarray | float | None] = {}
        if joint is not None:
            outputs |= {
                "q (estimate)": joint.q,
                "q_dot (estimate)": joint.q_dot,
                "joint disturbance (estimate)": joint.d,
            }
        if telemetry is not None:
            outputs |= {"h_int_hat": telemetry.h_int_hat, "u_f": state.force_integral.u_f}
            outputs |= {"kappa": telemetry.kappa, "tau": tau, "s_norm": telemetry.s_norm}
        outputs |= {
            "x_hat": state.x_hat,
            "zeta_hat": state.ref.zeta_hat,
            "zeta_hat_dot": state.ref.zeta_hat_dot,
            "pi_hat": state.pi_hat,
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
        ee = self.kin.update(q, q_dot, self.state.phi)
        x_hat[i0 : i0 + POSE] = ee.x
        ref = ReferenceState(
            np.mean([e.zeta_hat for e in neighbours], axis=0),
            np.mean([e.zeta_hat_dot for e in neighbours], axis=0),
        )
        self.state = AgentState(
            x_hat,
            ref,
            self.state.pi_hat,
            ee.x[3:],
            interaction.ForceIntegralState(u_f=np.zeros(POSE)),
        )

    def state_bytes(self) -> bytes:
        """Every number of this controller's state, for the run's state hash."""
        return self.state.to_bytes(self.cfg.estimator.kind != "none")
