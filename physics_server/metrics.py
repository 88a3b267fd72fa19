"""Run metrics: the errors the paper plots, computed from the true (noise-free) simulated state and
the agents' telemetry, and the run summary (`--json`).

- observer error ||x_tilde*|| = sqrt(sum_i ||x - x_hat^i||^2)   (Figs. 5, 8 top)
- task error ||sigma_d - J_sigma x||, task-rate error ||sigma_d_dot - J_sigma x_dot|| (middle,
  bottom)
- internal-force tracking error max_i ||h_int_i - h_int_d_i|| (Fig. 10), estimation error
  max_i ||h_int_hat_i - h_int_i|| (Fig. 9), with h_int_i = h_i - mean_j h_j (eq. 34) of the
  noise-free wrenches at the box centre.
- gravity mismatch max_i ||Y_g(q_i) (pi_hat_i - pi_i)|| [N m, N]: the gravity torque the
  adaptation still gets wrong (the agents' telemetry); pi_error, its identifiable part.
"final" is the maximum over the last second of simulated time and "rms" the root mean square
over the same second (under noise the maximum is ~3.5 sigma: both are reported); a settle time
is the time after which an error stays below its threshold (None if it never does).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from agents.interaction import true_internal_wrenches
from agents.kinematics import analytic_map, shift_wrench
from agents.model import add_offset_frame, build_model, tool_frame_id
from coop.core.rotations import euler_zyx_from_matrix

if TYPE_CHECKING:
    from coop.scenario.scenarios import Scenario
    from coop.wire.messages import Command

SETTLE_THRESHOLD_POSE = 1e-3  # [m, rad] observer and task errors
SETTLE_THRESHOLD_FORCE = 0.1  # [N] internal-force error
FINAL_WINDOW = 1.0  # [s]


class TrueFrames:
    """x_i and x_dot_i of every robot's controlled frame from the true q, q_dot (Pinocchio on
    the same generated model the controllers use)."""

    def __init__(self, scenario: Scenario) -> None:
        self._models = []
        for k, r in enumerate(scenario.layout.robots):
            model = build_model(r.robot, r.base)
            fid = tool_frame_id(model)
            if scenario.frame == "stick":
                fid = add_offset_frame(model, "controlled_frame", scenario.layout.T_tool_object(k))
            self._models.append((model, model.createData(), fid))
        self._phi = np.array(scenario.phi_reference, dtype=float)

    def __call__(
        self, q_list: Sequence[np.ndarray], q_dot_list: Sequence[np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        n = len(self._models)
        x = np.empty((n, 6))
        x_dot = np.empty((n, 6))
        for k, ((model, data, fid), q, v) in enumerate(
            zip(self._models, q_list, q_dot_list, strict=True)
        ):
            pin.forwardKinematics(model, data, q, v)
            oMf = pin.updateFramePlacement(model, data, fid)
            twist = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).vector
            phi = euler_zyx_from_matrix(oMf.rotation, near=self._phi[k])
            self._phi[k] = phi
            x[k, :3] = oMf.translation
            x[k, 3:] = phi
            x_dot[k] = analytic_map(phi).dot(twist)
        return x, x_dot


class MetricsRecorder:
    """Accumulates the per-step errors of a run and turns them into the summary."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        n, steps = scenario.n, scenario.options.steps
        self.truth = TrueFrames(scenario)
        self.t = np.zeros(steps)
        self.observer_error = np.zeros(steps)
        self.reference_error = np.zeros(steps)
        self.task_error = np.zeros(steps)
        self.task_rate_error = np.zeros(steps)
        self.h_int_true = np.zeros((steps, n, 6))
        self.h_int_hat = np.zeros((steps, n, 6))
        self.kappa = np.zeros((steps, n))
        self.pi_error = np.zeros((steps, n))
        self.pi_error_identifiable = np.zeros((steps, n))
        self.gravity_mismatch = np.zeros((steps, n))
        self.tau_norm = np.zeros((steps, n))
        self.saturated = 0
        self.count = 0

    def record(
        self,
        k: int,
        q_list: Sequence[np.ndarray],
        q_dot_list: Sequence[np.ndarray],
        wrench_list: Sequence[tuple[np.ndarray, np.ndarray]],
        box_pos: np.ndarray,
        commands: Sequence[Command],
    ) -> None:
        """Step k: the true joint state and tool wrenches (noise-free) before the physics step,
        and the agents' Commands of step k in topology order."""
        sc = self.scenario
        t = k * sc.options.dt
        self.box_pos_last = np.array(box_pos)  # the object's true position at the last step
        x, x_dot = self.truth(q_list, q_dot_list)
        x_flat = x.ravel()
        sigma_d, sigma_d_dot, _ = sc.reference(t)
        zeta_d = sigma_d_dot + sc.gains.k_sigma * sigma_d
        self.t[k] = t
        self.task_error[k] = _norm(sigma_d - sc.J_sigma.dot(x_flat))
        self.task_rate_error[k] = _norm(sigma_d_dot - sc.J_sigma.dot(x_dot.ravel()))
        # One array operation over the team rather than one per robot.
        x_hat = np.array([c.x_hat for c in commands])  # (N, N p)
        self.observer_error[k] = _norm((x_hat - x_flat).ravel())
        zeta_error = np.array([c.zeta_hat for c in commands]) - zeta_d  # (N, m)
        self.reference_error[k] = math.sqrt(float((zeta_error * zeta_error).sum(axis=1).max()))
        self.h_int_hat[k] = [c.h_int_hat for c in commands]
        self.kappa[k] = [c.kappa for c in commands]
        self.pi_error[k] = [c.pi_error for c in commands]
        self.pi_error_identifiable[k] = [c.pi_error_identifiable for c in commands]
        self.gravity_mismatch[k] = [c.gravity_mismatch for c in commands]
        self.tau_norm[k] = [_norm(c.tau) for c in commands]  # robots may differ in nv
        h = np.array([shift_wrench(w, p, box_pos) for w, p in wrench_list])
        self.h_int_true[k] = true_internal_wrenches(h)
        self.count = k + 1

    # ---- summary -------------------------------------------------------------------------
    def _window(self, series: np.ndarray) -> np.ndarray:
        n = self.count
        window = max(1, int(round(FINAL_WINDOW / self.scenario.options.dt)))
        return series[max(0, n - window) : n]

    def _final(self, series: np.ndarray) -> float:
        return float(np.max(self._window(series)))

    def _rms(self, series: np.ndarray) -> float:
        w = self._window(series)
        return math.sqrt(float(w.dot(w)) / w.size)

    def _settle(self, series: np.ndarray, threshold: float) -> float | None:
        s = series[: self.count]
        above = np.nonzero(s >= threshold)[0]
        if above.size == 0:
            return 0.0
        last = above[-1]
        if last == s.size - 1:
            return None
        return float(self.t[last + 1])

    def summary(self) -> dict[str, Any]:
        sc = self.scenario
        n = self.count
        interaction = sc.options.control_mode == "interaction"
        track = np.linalg.norm(self.h_int_true[:n] - sc.h_int_d[None], axis=2).max(axis=1)
        est = np.linalg.norm(self.h_int_hat[:n] - self.h_int_true[:n], axis=2).max(axis=1)
        force_norm = np.linalg.norm(self.h_int_true[:n, :, :3], axis=2)
        kappa = self.kappa[:n].max(axis=1)
        gravity = self.gravity_mismatch[:n].max(axis=1)
        out: dict[str, Any] = {}
        errors = {
            "observer_error": self.observer_error[:n],
            "reference_error": self.reference_error[:n],
            "task_error": self.task_error[:n],
            "task_rate_error": self.task_rate_error[:n],
            "internal_force_error": track,
            "internal_force_estimation_error": est if interaction else None,
        }
        for name, series in errors.items():
            empty = series is None or not n
            out[f"{name}_final"] = None if empty else self._final(series)
            out[f"{name}_rms"] = None if empty else self._rms(series)
        out |= {
            "internal_force_peak": float(force_norm.max()) if n else 0.0,
            "internal_force_final": self.h_int_true[n - 1].tolist() if n else None,
            "kappa_peak": float(self.kappa[:n].max()) if n else 0.0,
            "kappa_final": self._final(kappa) if n else 0.0,
            "kappa_rms": self._rms(kappa) if n else 0.0,
            "pi_error_max": float(self.pi_error[:n].max()) if n else 0.0,
            "pi_error_identifiable_final": (
                self._final(self.pi_error_identifiable[:n].max(axis=1)) if n else None
            ),
            "gravity_mismatch_initial": float(gravity[0]) if n else None,
            "gravity_mismatch_peak": float(gravity.max()) if n else None,
            "gravity_mismatch_final": self._final(gravity) if n else None,
            "observer_settle_s": self._settle(self.observer_error, SETTLE_THRESHOLD_POSE),
            "task_settle_s": self._settle(self.task_error, SETTLE_THRESHOLD_POSE),
            "force_settle_s": self._settle(track, SETTLE_THRESHOLD_FORCE),
        }
        if sc.carry_window is not None:
            t0, t1 = sc.carry_window
            sel = (self.t[:n] >= t0) & (self.t[:n] <= t1)
            if sel.any():
                out["internal_force_carry_mean"] = (
                    self.h_int_true[:n][sel, :, :3].mean(axis=0).tolist()
                )
                out["internal_force_carry_max"] = float(force_norm[sel].max())
        return out


def _norm(v: np.ndarray) -> float:
    """Euclidean norm of a vector (np.linalg.norm's wrapper costs ~3 us a call here)."""
    return math.sqrt(float(v.dot(v)))


def state_hash(physics_bytes: bytes, agent_bytes: list[bytes]) -> str:
    """sha256 over the final physics state and every agent's state, in topology order."""
    h = hashlib.sha256(physics_bytes)
    for b in agent_bytes:
        h.update(b)
    return h.hexdigest()
