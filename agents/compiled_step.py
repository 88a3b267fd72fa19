"""The controller step with the numba kernels (backend "numba"): agents.numpy_step's equations
in its order, as agents.compiled's two fused drivers around the Pinocchio calls. It reads the
agent's constants and an AgentState and returns the next state, as the numpy step does.

The Pinocchio functions it calls are this object's attributes (`pin_calls`), and so are the
kernels, so a benchmark can wrap one agent's calls (coop bench) without touching a module."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import pinocchio as pin

from agents import compiled, interaction
from agents.estimator import JointStateEstimate, PriorDynamics
from agents.linalg import RANK_DEFICIENT
from agents.reference import ReferenceState, zeta_reference
from agents.state import AgentState, EstimateOut, Telemetry
from coop.core.errors import SingularityError
from coop.core.types import POSE
from coop.model.trajectory import PiecewiseReference

if TYPE_CHECKING:
    from agents.controller import Agent, StepResult


class PinCalls(NamedTuple):
    """The Pinocchio functions of the compiled step."""

    joint_jacobians_time_variation: Callable[..., Any] = pin.computeJointJacobiansTimeVariation
    frame_placement: Callable[..., Any] = pin.updateFramePlacement
    frame_jacobian: Callable[..., Any] = pin.getFrameJacobian
    frame_jacobian_dot: Callable[..., Any] = pin.getFrameJacobianTimeVariation
    regressor: Callable[..., Any] = pin.computeJointTorqueRegressor
    aba: Callable[..., Any] = pin.aba


_WORLD_ALIGNED = pin.LOCAL_WORLD_ALIGNED


class CompiledStep:
    """One agent's compiled step: its kernels, its constants as the kernels take them, and the
    layout of `control`'s output. Called as numpy_step is: (state, k, q, q_dot, wrench_tool,
    neighbours, ages) -> (tau, estimate, telemetry, next state)."""

    def __init__(self, agent: Agent, pin_calls: PinCalls | None = None):
        cfg, g = agent.cfg, agent.cfg.gains
        self.agent = agent
        self.pin_calls = pin_calls or PinCalls()
        kernels = compiled.kernels()
        self.piecewise_zeta = kernels["piecewise_zeta"]
        self.prior_torque = kernels["prior_torque"]
        self.kalman_correct = kernels["kalman_correct"]
        self.control = kernels["control"]
        self.finish = kernels["finish"]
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
        self._reference = (
            cfg.reference.arrays() if isinstance(cfg.reference, PiecewiseReference) else None
        )
        m = agent.J_sigma.shape[0]
        nv = agent.model.nv
        n_state = cfg.n_agents * POSE
        self._zeros_2m = np.zeros(2 * m)
        self._zeros_nv = np.zeros(nv)
        self._nv, self._n_state, self._m = nv, n_state, m
        self._empty = np.zeros(0)
        self._h_int_d = np.asarray(cfg.h_int_d, dtype=float)
        self._q_mid, self._limit_weight = agent.limits.q_mid, agent.limits.weight
        self._dt, self._k_sigma, self._k_q = cfg.dt, g.k_sigma, g.k_q
        self._adaptation_rate = cfg.dt / g.k_pi
        # Where each result lies in `control`'s output (compiled.control_layout)
        o_phi, _, _, o_qsdd, o_v1, o_v2, _, o_x, o_z, o_zd, o_mo, o_h, o_uf, _ = (
            compiled.control_layout(nv, n_state, m)
        )
        self._at_phi = slice(o_phi, o_phi + 3)
        self._at_q_sigma_ddot = slice(o_qsdd, o_qsdd + nv)
        self._at_v1, self._at_v2 = slice(o_v1, o_v1 + nv), slice(o_v2, o_v2 + nv)
        self._at_x_hat = slice(o_x, o_x + n_state)
        self._at_zeta_hat, self._at_zeta_hat_dot = slice(o_z, o_z + m), slice(o_zd, o_zd + m)
        self._at_momentum = slice(o_mo, o_mo + 18)
        self._at_h_int, self._at_u_f = slice(o_h, o_h + POSE), slice(o_uf, o_uf + POSE)
        # The joint-state estimator's parts the Kalman step reads (the others: its `step`); the
        # gain schedule as a list of its (nv, 3, 2) gains (one view each, made once)
        estimator = agent.state_estimator
        self._kalman = estimator.cfg.kind == "kalman"
        self._kalman_gains: list[np.ndarray] = list(estimator.gains)
        dynamics = estimator.dynamics
        self._prior = dynamics if isinstance(dynamics, PriorDynamics) else None
        self._dynamics = dynamics
        # What each step reads of the agent, bound once (the Pinocchio calls are read from
        # `pin_calls` at each call, where a benchmark may have replaced them)
        self._model, self._data, self._frame = agent.model, agent.kin.data, agent.kin.frame_id
        self._tool_frame, self._regressor_data = agent.tool_frame, agent.regressor.data
        self._neighbour_sums = agent.neighbour_sums
        self._leader_reference = agent.cfg.reference
        self._task = (agent.J_sigma, agent.J_sigma_pinv, agent.task_rows, agent.p_frame_tool)
        self._object = (agent.object_inertia, agent.w_gravity)
        self._no_h_int_hat = np.zeros(POSE)  # kinematic mode's h_int_hat (never written)
        self._no_h_int_hat.flags.writeable = False
        # The momentum observer's state as the kernel keeps it, [integral, theta, momentum0],
        # and the MomentumObserverState of views into it that the last state returned holds.
        self._momentum_flat = self._empty
        self._momentum_state: interaction.MomentumObserverState | None = None

    def _joint_state(
        self, state: AgentState, q: np.ndarray, q_dot: np.ndarray, wrench_tool: np.ndarray
    ) -> JointStateEstimate:
        """The Kalman step of JointStateEstimator.step (the other kinds: that method)."""
        prev, tau_prev = state.joint_estimate, state.tau_prev
        if not self._kalman or prev is None:
            return self.agent.state_estimator.step(prev, q, q_dot, wrench_tool, tau_prev)
        a_model = self._zeros_nv
        prior = self._prior
        if prior is not None and tau_prev is not None:
            # The tool Jacobian at the previous estimate: the kinematics of the previous step
            # are still in the controller's Data (PriorDynamics computes it afresh).
            calls = self.pin_calls
            J_tool = calls.frame_jacobian(self._model, self._data, self._tool_frame, _WORLD_ALIGNED)
            tau_net = self.prior_torque(
                tau_prev, prior.effort, prior.friction, prev.q_dot, J_tool, wrench_tool
            )
            a_model = calls.aba(prior.model, prior.data, prev.q, prev.q_dot, tau_net)
        elif self._dynamics is not None and tau_prev is not None:
            a_model = self._dynamics(prev.q, prev.q_dot, tau_prev, wrench_tool)
        n = prev.n
        gains = self._kalman_gains
        L = gains[n - 1] if n < len(gains) else gains[-1]
        x = self.kalman_correct(prev.q, prev.q_dot, prev.d, a_model, self._dt, L, q, q_dot)
        nv = self._nv
        return JointStateEstimate(x[:nv], x[nv : 2 * nv], x[2 * nv :], n + 1)

    def __call__(
        self,
        state: AgentState,
        k: int,
        q: np.ndarray,
        q_dot: np.ndarray,
        wrench_tool: np.ndarray,
        neighbours: Sequence[EstimateOut],
        ages: Sequence[int] | None = None,
    ) -> StepResult:
        calls = self.pin_calls
        # The kernels are compiled for writable arrays only (agents.compiled.kernels): copies of
        # read-only inputs (decoded messages are read-only views of their payload).
        if not q.flags.writeable:
            q = q.copy()
        if not q_dot.flags.writeable:
            q_dot = q_dot.copy()
        if not wrench_tool.flags.writeable:
            wrench_tool = wrench_tool.copy()
        joint = self._joint_state(state, q, q_dot, wrench_tool)
        q_hat, q_dot_hat = joint.q, joint.q_dot

        model, data, frame = self._model, self._data, self._frame
        calls.joint_jacobians_time_variation(model, data, q_hat, q_dot_hat)
        T_world_frame = calls.frame_placement(model, data, frame).homogeneous
        J_geo = calls.frame_jacobian(model, data, frame, _WORLD_ALIGNED)
        J_geo_dot = calls.frame_jacobian_dot(model, data, frame, _WORLD_ALIGNED)

        x_hat_sum, zeta_hat_sum, zeta_hat_dot_sum = self.agent.neighbour_sums(neighbours, ages)
        zeta_ref = self._zeros_2m
        if self._reference is not None:
            zeta_ref = self.piecewise_zeta(k * self._dt, self._k_sigma, *self._reference)
        elif self._leader_reference is not None:
            t = k * self._dt
            zeta_ref = np.concatenate(zeta_reference(*self._leader_reference(t), self._k_sigma))
        params = self._params
        params[compiled.P_N_NEIGHBOURS] = len(neighbours)
        momentum = state.momentum_observer
        if momentum is None:
            momentum_flat = self._empty
        elif momentum is self._momentum_state:
            momentum_flat = self._momentum_flat
        else:
            momentum_flat = np.concatenate((momentum.integral, momentum.theta, momentum.momentum0))
        ref = state.ref
        u_f = state.force_integral.u_f
        J_sigma, J_sigma_pinv, task_rows, p_frame_tool = self._task
        object_inertia, w_gravity = self._object
        out, kappa_i, pinv_ok, screen = self.control(
            params,
            q_hat,
            q_dot_hat,
            T_world_frame,
            J_geo,
            J_geo_dot,
            state.phi,
            state.x_hat,
            x_hat_sum,
            ref.zeta_hat,
            ref.zeta_hat_dot,
            zeta_hat_sum,
            zeta_hat_dot_sum,
            zeta_ref,
            J_sigma,
            J_sigma_pinv,
            task_rows,
            p_frame_tool,
            wrench_tool,
            object_inertia,
            w_gravity,
            momentum_flat,
            self._h_int_d,
            u_f,
            self._q_mid,
            self._limit_weight,
        )
        if not pinv_ok:
            agent = self.agent
            agent.raise_if_not_finite(state, k, q, q_dot, wrench_tool, neighbours, None, None)
            raise SingularityError(f"robot {agent.cfg.agent_id}: {RANK_DEFICIENT} at step {k}")

        regressor_data = self._regressor_data
        q_sigma_ddot = out[self._at_q_sigma_ddot]
        regressor_1 = calls.regressor(model, regressor_data, q_hat, out[self._at_v1], q_sigma_ddot)
        regressor_2 = calls.regressor(model, regressor_data, q_hat, out[self._at_v2], q_sigma_ddot)
        tau_pi, tau_pi_sq, s_sq = self.finish(
            regressor_1,
            regressor_2,
            state.pi_hat,
            out,
            self._n_state,
            self._m,
            self._k_q,
            self._adaptation_rate,
        )
        nv = self._nv
        tau = tau_pi[:nv]
        if self._interacting:
            self._momentum_flat = flat = out[self._at_momentum]
            momentum = self._momentum_state = interaction.MomentumObserverState(
                flat[:6], flat[6:12], flat[12:]
            )
            u_f = out[self._at_u_f]
            force_integral = interaction.ForceIntegralState(u_f=u_f)
            h_int_hat = out[self._at_h_int]
        else:
            force_integral = state.force_integral
            h_int_hat = self._no_h_int_hat
        s_norm = math.sqrt(s_sq)
        telemetry = Telemetry(
            state.x_hat, ref.zeta_hat, h_int_hat, u_f, kappa_i, s_norm, state.pi_hat, q_hat
        )
        x_hat = out[self._at_x_hat]
        ref = ReferenceState(out[self._at_zeta_hat], out[self._at_zeta_hat_dot])
        new = AgentState(
            x_hat, ref, tau_pi[nv:], out[self._at_phi], force_integral, momentum, joint, tau
        )
        estimate = EstimateOut(x_hat, ref.zeta_hat, ref.zeta_hat_dot)  # new.estimate()
        # The numpy step's screen: the squares `control` and `finish` summed and the
        # telemetry's. The joint estimate is in it through s = q_sigma_dot - q_dot and the
        # kinematics of q; its disturbance d is finite while q_dot is (d_k = d_k-1 + L e_k).
        screen += tau_pi_sq + s_norm
        if not math.isfinite(screen):
            self.agent.raise_if_not_finite(
                new, k, q, q_dot, wrench_tool, neighbours, tau, telemetry
            )
        return tau, estimate, telemetry, new
