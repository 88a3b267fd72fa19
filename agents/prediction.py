"""Receiver-side prediction of a neighbour's estimates by their age (Gains.prediction_horizon).

Every estimate on the wire carries the step it was sent at, so a receiver knows how old the
estimate it holds is: a = k - 1 - s extra steps at step k (0 when it is current, more when the
link is late or a message was lost). Instead of using robot j's estimate as it was a steps ago,
the receiver extrapolates it over h = a dt, when 0 < a <= prediction_horizon, with the part of
j's rate it can compute from what j sent:

    zeta_hat_j    + h zeta_hat_dot_j                          layer 0, eq. (14): exact for (14)'s
                                                              position; zeta_hat_dot_j is held
                                                              (its rate u_j is not on the wire)
    x_hat^j       + h J_sigma^+ (zeta_hat_j - k_sigma J_sigma x_hat^j)
                                                              layer 1, eq. (17)'s feed-forward
                                                              J_sigma^+ gamma_hat_j, eq. (18)

The observer's consensus correction k_o (...) of (17) is left out: it needs j's neighbours'
estimates, which the receiver does not have, and it carries j's sensing noise. The prediction is
a phase lead: it shortens the lag of the information during the motion but costs delay margin.
It is therefore used only where the margin of layer 0 with it allows: the scenario refuses a
horizon beyond the delays the predicted loop is stable at (agents/delay_margin.py), and an
estimate older than the horizon is used as received, where the margin of the loop without
prediction holds (docs/NOTES.md, layer 0 under delay). No IO here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def predicted_reference(zeta_hat: FloatArray, zeta_hat_dot: FloatArray, h: float) -> FloatArray:
    """(m,) neighbour j's zeta_hat_j extrapolated over h [s] by its zeta_hat_dot_j."""
    return zeta_hat + h * zeta_hat_dot


def predicted_state(
    x_hat: FloatArray,
    zeta_hat: FloatArray,
    h: float,
    J_sigma: FloatArray,
    J_sigma_pinv: FloatArray,
    k_sigma: float,
) -> FloatArray:
    """(N p,) neighbour j's x_hat^j extrapolated over h [s] by the feed-forward part of its rate
    (17), J_sigma^+ gamma_hat_j with gamma_hat_j = zeta_hat_j - k_sigma J_sigma x_hat^j (18)."""
    gamma_hat = zeta_hat - k_sigma * J_sigma.dot(x_hat)
    return x_hat + h * J_sigma_pinv.dot(gamma_hat)
