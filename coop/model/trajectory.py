"""The task reference the leaders know: sigma_d(t), a sum of smooth moves (Section VII).

sigma_d(t) = sigma0 + sum_k delta_k s((t - t0_k) / T_k), s the 7th-order smoothstep, so that
sigma_d and its first three derivatives are continuous. Pure math: numpy only. The leaders
(agents.controller, and agents.compiled from `arrays()`) and the evaluation of a run
(coop.evaluation.metrics, the task error) read the same reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def smoothstep7(tau: float) -> tuple[float, float, float]:
    """s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7 on [0, 1] and its first two
    derivatives with respect to tau; s, s', s'', s''' vanish at tau = 0 and 1 (except s(1) = 1)."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    t2 = tau * tau
    t3 = t2 * tau
    s = t3 * tau * (35.0 - 84.0 * tau + 70.0 * t2 - 20.0 * t3)
    ds = t3 * (140.0 - 420.0 * tau + 420.0 * t2 - 140.0 * t3)
    dds = t2 * (420.0 - 1680.0 * tau + 2100.0 * t2 - 840.0 * t3)
    return s, ds, dds


@dataclass(frozen=True)
class Segment:
    """sigma_d moves by `delta` between t0 and t0 + duration [s]."""

    t0: float
    duration: float
    delta: np.ndarray


@dataclass(frozen=True)
class PiecewiseReference:
    """sigma_d(t) = sigma0 + sum_k delta_k s((t - t0_k) / T_k)."""

    sigma0: np.ndarray
    segments: tuple[Segment, ...] = ()

    @property
    def m(self) -> int:
        return self.sigma0.size

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sigma_d, sigma_d_dot, sigma_d_ddot) at time t [s]."""
        sigma = self.sigma0.copy()
        sigma_dot = np.zeros_like(sigma)
        sigma_ddot = np.zeros_like(sigma)
        for seg in self.segments:
            s, ds, dds = smoothstep7((t - seg.t0) / seg.duration)
            sigma += seg.delta * s
            sigma_dot += seg.delta * (ds / seg.duration)
            sigma_ddot += seg.delta * (dds / seg.duration**2)
        return sigma, sigma_dot, sigma_ddot

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(sigma0 (m,), t0 (K,), duration (K,), delta (K, m)): the reference as plain arrays,
        for agents.compiled.piecewise_zeta."""
        K = len(self.segments)
        return (
            np.array(self.sigma0, dtype=float),
            np.array([s.t0 for s in self.segments], dtype=float),
            np.array([s.duration for s in self.segments], dtype=float),
            np.array([s.delta for s in self.segments], dtype=float).reshape(K, self.m),
        )
