"""The record's row: a block of consecutive lockstep steps as team arrays (`StepBlock`), which
the evaluation computes (coop.evaluation.metrics) and the record writes (coop.results.record),
and the one chunk size both use (`BLOCK_STEPS`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

BLOCK_STEPS = 100  # steps per block, and per chunk of the record, at most

# The per-agent scalars of a Command, in the order of coop.results.record's fields.
TELEMETRY_SCALARS = ("pi_error", "kappa", "s_norm", "gravity_mismatch", "pi_error_identifiable")


class StepBlock(NamedTuple):
    """A block of consecutive steps as team arrays, first axis the step (agents in topology
    order): what the record holds. From the agents' Commands: tau the commanded torques
    stacked [N, N m] (TeamIndex order), x_hat (N, N p), zeta_hat (N, m), h_int_hat (N, 6),
    u_f (N, 6), scalars (5, N) one row per TELEMETRY_SCALARS name, estimate_step and
    estimate_dropped (L,) per directed link (None when the agents do not report them); from
    the physics: q, q_dot (true, stacked), box_pose (7,) [m, quaternion wxyz]; computed:
    t [s], the errors and h_int_true (N, 6) [N, N m] (eq. 34)."""

    k: np.ndarray
    t: np.ndarray
    q: np.ndarray
    q_dot: np.ndarray
    tau: np.ndarray
    x_hat: np.ndarray
    zeta_hat: np.ndarray
    h_int_hat: np.ndarray
    u_f: np.ndarray
    scalars: np.ndarray
    estimate_step: np.ndarray | None
    estimate_dropped: np.ndarray | None
    box_pose: np.ndarray
    observer_error: np.ndarray
    task_error: np.ndarray
    task_rate_error: np.ndarray
    reference_error: np.ndarray
    h_int_true: np.ndarray

    @property
    def n(self) -> int:
        return int(self.k.shape[0])
