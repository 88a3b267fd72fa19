"""What one robot's controller step reads, replaces and returns, the same for both backends
(agents.numpy_step, agents.compiled_step): the step is a function of the agent's constants
(agents.controller.Agent), its `AgentState` at step k and the step's inputs, and returns the
state at step k+1 with the torque, the estimate it publishes and its telemetry.

The states are never written in place: a step returns new arrays (or views into the new arrays
of a compiled kernel), so the published estimate and the telemetry share them without copies.
They are named tuples, immutable as frozen dataclasses are and made in a quarter of the time
(each step makes several: ~0.4 us against ~1.4-1.8 us for eight fields).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.estimator import JointStateEstimate
from agents.interaction import ForceIntegralState, MomentumObserverState
from agents.reference import ReferenceState

FloatArray = NDArray[np.float64]


class EstimateOut(NamedTuple):
    """What robot i sends its neighbours: its estimates for the next step."""

    x_hat: FloatArray
    zeta_hat: FloatArray
    zeta_hat_dot: FloatArray


class Telemetry(NamedTuple):
    """What robot i reports each step besides its torque (for records and metrics): its own
    estimates, nothing of the plant's truth (coop.evaluation compares them with it)."""

    x_hat: FloatArray  # (N p,) estimate used at this step
    zeta_hat: FloatArray  # (m,)
    h_int_hat: FloatArray  # (6,) estimated internal wrench [N, N m] (zeros in kinematic mode)
    u_f: FloatArray  # (6,)
    kappa: float
    s_norm: float  # ||q_sigma_dot - q_dot||
    pi_hat: FloatArray  # (n_params,) the parameter estimate used at this step
    q_hat: FloatArray  # (nv,) the joint positions the step used (its joint-state estimate)


class AgentState(NamedTuple):
    """Every number one robot's controller carries from step to step.

    Attributes:
        x_hat: (N p,) layer 1's estimate of every robot's x_j (17).
        ref: layer 0's estimate of the task reference (14).
        pi_hat: (n_params,) layer 2's parameter estimate (25).
        phi: (3,) the Euler angles of the controlled frame at the last step: the next step's
            angles are unwrapped near them [rad].
        force_integral: the internal-force integral u_f (41).
        momentum_observer: the momentum observer (36) (None before its first step, and in
            kinematic mode).
        joint_estimate: the joint-state estimate of the last step (None before the first).
        tau_prev: (nv,) the torque of the last step [N, N m] (None before the first).
    """

    x_hat: FloatArray
    ref: ReferenceState
    pi_hat: FloatArray
    phi: FloatArray
    force_integral: ForceIntegralState
    momentum_observer: MomentumObserverState | None = None
    joint_estimate: JointStateEstimate | None = None
    tau_prev: FloatArray | None = None

    def estimate(self) -> EstimateOut:
        """The estimates a robot in this state publishes."""
        return EstimateOut(self.x_hat, self.ref.zeta_hat, self.ref.zeta_hat_dot)

    def to_bytes(self, with_joint_state: bool = True) -> bytes:
        """Every number of the state but the angle branch, for the run's state hash (the joint
        estimate and the last torque only `with_joint_state`: raw sensing keeps no state)."""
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
        if with_joint_state:
            if self.joint_estimate is not None:
                parts.append(self.joint_estimate.as_array())
            if self.tau_prev is not None:
                parts.append(self.tau_prev)
        return b"".join(np.ascontiguousarray(p, dtype=np.float64).tobytes() for p in parts)
