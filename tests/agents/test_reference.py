"""Layer 0 reference estimator, eqs. (14)-(15): convergence on several graphs with one leader,
the chattering band of zeta_hat_dot, the boundary layer, and the dry-friction band of the law."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from agents.reference import (
    ReferenceState,
    reference_input,
    reference_step,
    sig,
    zeta_reference,
)
from coop.core.config import Gains
from coop.scenario.topology import load_topology

TOPOLOGY_DIR = Path(__file__).resolve().parents[2] / "topologies"
M = 6  # task size
DT = 1e-3  # [s]
K_SIGMA = Gains().k_sigma  # [1/s]
# sigma_d,l(t) = A sin(w t + phi_l): sup |zeta_d_ddot| = A w^2 sqrt(w^2 + k_sigma^2) = 0.82.
AMPLITUDE, OMEGA = 0.2, 1.0  # [m], [rad/s]
PHASE = 0.5 * np.arange(M)  # [rad]
# Gains for the sinusoid tests below (the shipped defaults, k1 = 10, k2 = 100, are checked on
# the scenarios' own references in test_default_gains_track_the_scenario_references). k1 = 2,
# k2 = 4 leave zeta_hat stuck 0.2-0.25 away from zeta_d (the dry-friction band
# ~ ((k1 + sup|zeta_d_ddot|) / k2)^2, see test_dry_friction_band).
K1, K2 = 4.0, 40.0
BOUNDARY_LAYER = 0.02  # [m/s^2]
ZETA_BAND = 0.01  # [m/s]   |zeta_hat - zeta_d| after the stated time
ZETA_DOT_BAND = 0.03  # [m/s^2] |zeta_hat_dot - zeta_d_dot| after the stated time
HOLD = 1.5  # [s] the band must hold this long after the stated time
CHATTER_FACTOR = 8.0  # tail |zeta_hat_dot - zeta_d_dot| <= CHATTER_FACTOR k1 dt
# Stated times [s] to enter (ZETA_BAND, ZETA_DOT_BAND) for good; measured over a 15 s run:
# ring4 4.05, line4 5.51, star4 3.45.
STATED_TIME = {"ring4": 4.5, "line4": 6.0, "star4": 4.5}
TAIL_START = STATED_TIME["ring4"]  # [s] chattering bands are measured on ring4 after this


def _reference(t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(zeta_d, zeta_d_dot) at time(s) t [s] for the test's sinusoidal sigma_d."""
    arg = OMEGA * t + PHASE
    sigma_d = AMPLITUDE * np.sin(arg)
    sigma_d_dot = AMPLITUDE * OMEGA * np.cos(arg)
    sigma_d_ddot = -AMPLITUDE * OMEGA**2 * np.sin(arg)
    return zeta_reference(sigma_d, sigma_d_dot, sigma_d_ddot, K_SIGMA)


@cache
def _simulate(
    graph: str, k1: float, k2: float, boundary_layer: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """All robots from zero estimates over STATED_TIME[graph] + HOLD; returns, per step, max over
    robots and components of |zeta_hat - zeta_d| and |zeta_hat_dot - zeta_d_dot|."""
    duration = STATED_TIME[graph] + HOLD
    topology = load_topology(TOPOLOGY_DIR / f"{graph}.yaml")
    N = topology.n
    neighbours = [[topology.index_of(j) for j in topology.neighbours(i)] for i in topology.ids]
    leaders = topology.leader_mask()
    steps = int(round(duration / dt))
    zeta_d, zeta_d_dot = _reference(dt * np.arange(steps)[:, None])
    # History of every robot's published (zeta_hat, zeta_hat_dot), filled step by step.
    zeta_hat = np.zeros((steps + 1, N, M))
    zeta_hat_dot = np.zeros((steps + 1, N, M))
    states = [ReferenceState.zeros(M) for _ in range(N)]
    for k in range(steps):
        published, published_dot = zeta_hat[k], zeta_hat_dot[k]
        for i in range(N):
            leader_reference = (zeta_d[k], zeta_d_dot[k]) if leaders[i] else None
            u = reference_input(
                states[i],
                published[neighbours[i]],
                published_dot[neighbours[i]],
                leader_reference,
                k1,
                k2,
                boundary_layer,
            )
            states[i] = reference_step(states[i], u, dt)
            zeta_hat[k + 1, i] = states[i].zeta_hat
            zeta_hat_dot[k + 1, i] = states[i].zeta_hat_dot
    zeta_error = np.abs(zeta_hat[:-1] - zeta_d[:, None, :]).max(axis=(1, 2))
    zeta_dot_error = np.abs(zeta_hat_dot[:-1] - zeta_d_dot[:, None, :]).max(axis=(1, 2))
    return zeta_error, zeta_dot_error


def _entry_time(error: np.ndarray, band: float, dt: float) -> float:
    """First time after which `error` stays <= band [s]."""
    outside = np.nonzero(error > band)[0]
    return 0.0 if outside.size == 0 else (outside[-1] + 1) * dt


def _tail(error: np.ndarray, dt: float) -> float:
    return float(error[int(round(TAIL_START / dt)) :].max())


@pytest.mark.parametrize("graph", sorted(STATED_TIME))
def test_all_robots_reach_the_band_and_stay(graph: str):
    zeta_error, zeta_dot_error = _simulate(graph, K1, K2, 0.0, DT)
    entry = max(
        _entry_time(zeta_error, ZETA_BAND, DT), _entry_time(zeta_dot_error, ZETA_DOT_BAND, DT)
    )
    assert entry <= STATED_TIME[graph], (
        f"{graph}: |zeta_tilde| <= {ZETA_BAND} and |zeta_tilde_dot| <= {ZETA_DOT_BAND} from "
        f"{entry:.2f} s on, must be within {STATED_TIME[graph]} s (k1 = {K1}, k2 = {K2})"
    )


def test_chattering_band_is_order_k1_dt():
    """The tail error of zeta_hat_dot is a few k1 dt and shrinks in proportion to dt (ring4)."""
    band = {dt: _tail(_simulate("ring4", K1, K2, 0.0, dt)[1], dt) for dt in (DT, 2 * DT)}
    assert band[DT] <= CHATTER_FACTOR * K1 * DT, (
        f"tail |zeta_tilde_dot| = {band[DT]:.4f} > {CHATTER_FACTOR} k1 dt = "
        f"{CHATTER_FACTOR * K1 * DT:.4f}"
    )
    ratio = band[2 * DT] / band[DT]
    assert 1.4 <= ratio <= 2.8, f"band(2 dt) / band(dt) = {ratio:.2f}, expected ~2"


def test_boundary_layer_gives_smaller_band():
    """clip(e / phi) in place of sign(e) at least halves the zeta_hat_dot band (ring4) and keeps
    zeta_hat in its band (its tail error there comes from the forcing zeta_d_ddot, not from
    chattering)."""
    sign_law = _simulate("ring4", K1, K2, 0.0, DT)
    smoothed = _simulate("ring4", K1, K2, BOUNDARY_LAYER, DT)
    paper_band, layer_band = _tail(sign_law[1], DT), _tail(smoothed[1], DT)
    assert layer_band < 0.5 * paper_band, (
        f"boundary layer {BOUNDARY_LAYER}: tail |zeta_tilde_dot| = {layer_band:.4f} must be < half "
        f"the sign() law's {paper_band:.4f}"
    )
    assert _tail(smoothed[0], DT) <= ZETA_BAND, (
        f"boundary layer: tail |zeta_tilde| = {_tail(smoothed[0], DT):.4f} > {ZETA_BAND}"
    )


# Gains at which the dry-friction band is wide enough to measure the creep through it.
STICKY = Gains(k1=2.0, k2=4.0)


def _creep(dt: float, duration: float, e0: float) -> float:
    """A lone leader at rest, constant reference, initial error e0: how far zeta_hat moves."""
    gains = STICKY
    zeta_d = np.full(M, 1.0)
    own = ReferenceState(zeta_hat=zeta_d - e0, zeta_hat_dot=np.zeros(M))
    no_neighbours = np.empty((0, M))
    for _ in range(int(round(duration / dt))):
        u = reference_input(
            own, no_neighbours, no_neighbours, (zeta_d, np.zeros(M)), gains.k1, gains.k2
        )
        own = reference_step(own, u, dt)
    return float(np.max(e0 - np.abs(zeta_d - own.zeta_hat)))


def test_dry_friction_band():
    """With k2 sqrt(e0) < k1 and zeta_tilde_dot = 0, the Filippov solution of (14)-(15) slides on
    zeta_tilde_dot = 0 and zeta_hat never moves: the law converges to a band of size up to
    (k1 / k2)^2 (0.25 at k1 = 2, k2 = 4), not to zeta_d. In discrete time the chattering
    only creeps through it, at a rate proportional to dt."""
    gains = STICKY
    e0 = 0.5 * (gains.k1 / gains.k2) ** 2
    duration = 2.0  # [s]
    creep = {dt: _creep(dt, duration, e0) for dt in (DT, DT / 2)}
    assert creep[DT] < 0.05 * e0, (
        f"zeta_hat moved {creep[DT]:.4f} in {duration} s, expected stuck (< 5% of e0 = {e0})"
    )
    ratio = creep[DT] / creep[DT / 2]
    assert 1.6 <= ratio <= 2.4, f"creep(dt) / creep(dt / 2) = {ratio:.2f}, expected ~2 (O(dt))"


def test_reference_input_terms():
    own = ReferenceState(zeta_hat=np.array([0.0, 1.0]), zeta_hat_dot=np.array([0.0, 0.0]))
    nb = np.array([[4.0, 1.0], [0.0, 1.0]])
    nb_dot = np.array([[1.0, -2.0], [1.0, 0.0]])
    u = reference_input(own, nb, nb_dot, None, k1=2.0, k2=3.0)
    # velocity-consensus sums [2, -2] -> sign [1, -1]; position sums [4, 0] -> sig^0.5 [2, 0].
    assert np.allclose(u, [2.0 + 3.0 * 2.0, -2.0])
    leader = reference_input(
        own,
        np.empty((0, 2)),
        np.empty((0, 2)),
        (np.array([0.0, 0.0]), np.array([0.5, 0.0])),
        k1=2.0,
        k2=3.0,
    )
    assert np.allclose(leader, [2.0, -3.0]), "b_i (zeta_d - zeta_hat), b_i (zeta_d_dot - ...)"
    smooth = reference_input(own, nb, nb_dot, None, k1=2.0, k2=3.0, boundary_layer=4.0)
    assert np.allclose(smooth, [2.0 * 0.5 + 6.0, -2.0 * 0.5])


def test_the_delay_robust_laws_add_or_replace_terms():
    """damped: (15) + k_d e_v; linear: k_p e_p + k_d e_v (k1, k2, boundary_layer unused)."""
    own = ReferenceState(zeta_hat=np.array([0.0, 1.0]), zeta_hat_dot=np.array([0.0, 0.0]))
    nb = np.array([[4.0, 1.0], [0.0, 1.0]])
    nb_dot = np.array([[1.0, -2.0], [1.0, 0.0]])
    # e_v = [2, -2], e_p = [4, 0] (test_reference_input_terms)
    damped = reference_input(own, nb, nb_dot, None, 2.0, 3.0, 0.0, "damped", k_d=5.0, k_p=7.0)
    assert np.allclose(damped, [2.0 + 3.0 * 2.0 + 5.0 * 2.0, -2.0 - 5.0 * 2.0])
    linear = reference_input(own, nb, nb_dot, None, 2.0, 3.0, 4.0, "linear", k_d=5.0, k_p=7.0)
    assert np.allclose(linear, [7.0 * 4.0 + 5.0 * 2.0, -5.0 * 2.0])
    leader = reference_input(
        own,
        np.empty((0, 2)),
        np.empty((0, 2)),
        (np.array([0.0, 0.0]), np.array([0.5, 0.0])),
        2.0,
        3.0,
        law="linear",
        k_d=5.0,
        k_p=7.0,
    )
    assert np.allclose(leader, [5.0 * 0.5, -7.0]), "b_i (zeta_d - zeta_hat), b_i (zeta_d_dot - ...)"
    printed = reference_input(own, nb, nb_dot, None, 2.0, 3.0, k_d=5.0, k_p=7.0)
    assert np.array_equal(printed, reference_input(own, nb, nb_dot, None, 2.0, 3.0)), (
        "the printed law ignores k_d, k_p"
    )
    with pytest.raises(ValueError, match="unknown reference law 'pd'"):
        reference_input(own, nb, nb_dot, None, 2.0, 3.0, law="pd")  # type: ignore[arg-type]


def test_reference_step_is_explicit_euler():
    own = ReferenceState(zeta_hat=np.array([1.0]), zeta_hat_dot=np.array([2.0]))
    new = reference_step(own, np.array([3.0]), 0.1)
    assert np.allclose(new.zeta_hat, [1.2]) and np.allclose(new.zeta_hat_dot, [2.3])
    assert np.array_equal(own.zeta_hat, [1.0]), "the old state is not modified"


def test_zeta_reference_and_state_helpers():
    zeta_d, zeta_d_dot = zeta_reference(np.array([1.0]), np.array([2.0]), np.array([3.0]), 4.0)
    assert np.allclose(zeta_d, [6.0]) and np.allclose(zeta_d_dot, [11.0])
    zero = ReferenceState.zeros(3)
    assert zero.zeta_hat.shape == zero.zeta_hat_dot.shape == (3,)
    with pytest.raises(ValueError):
        ReferenceState(zeta_hat=np.zeros(3), zeta_hat_dot=np.zeros(2))
    assert np.allclose(sig(np.array([-4.0, 0.0, 9.0]), 0.5), [-2.0, 0.0, 3.0])


# (scenario, time [s] by which |zeta_tilde| < 2e-3, bound on it from then on) and what was
# measured: case1 8.7e-4 at 3 s, max 3.8e-3 after; case2 (k1 = 3) 1.2e-3 at 5 s, 1.9e-4 after 8 s.
SCENARIO_BANDS = [("case1", 3.0, 5e-3), ("case2", 5.0, 2e-3)]


@pytest.mark.slow
@pytest.mark.parametrize("scenario,settle,band", SCENARIO_BANDS)
def test_default_gains_track_the_scenario_references(scenario, settle, band):
    """With each scenario's gains (its k1, coop/scenario/scenarios.py) and its own sigma_d on ring4
    (followers starting 0.2 off per component), every robot's zeta_hat is within 2e-3 of
    zeta_d by `settle` and stays within `band` to the end."""
    from coop.scenario.scenarios import ScenarioOptions, build_scenario
    from coop.scenario.topology import load_topology

    sc = build_scenario(ScenarioOptions(scenario=scenario))
    topo = load_topology(sc.options.topology)
    gains = sc.gains
    dt = sc.options.dt
    m = sc.J_sigma.shape[0]
    zeta_d0, _ = zeta_reference(*sc.reference(0.0), gains.k_sigma)
    rng = np.random.default_rng(0)
    states = [
        ReferenceState(zeta_d0 + (0.0 if a.leader else 0.2) * rng.choice([-1, 1], m), np.zeros(m))
        for a in topo.agents
    ]
    neighbours = [[topo.index_of(j) for j in topo.neighbours(a.id)] for a in topo.agents]
    steps = sc.options.steps
    error = np.zeros(steps)
    for k in range(steps):
        zeta_d, zeta_d_dot = zeta_reference(*sc.reference(k * dt), gains.k_sigma)
        inputs = [
            reference_input(
                s,
                np.array([states[j].zeta_hat for j in nb]),
                np.array([states[j].zeta_hat_dot for j in nb]),
                (zeta_d, zeta_d_dot) if a.leader else None,
                gains.k1,
                gains.k2,
            )
            for s, nb, a in zip(states, neighbours, topo.agents, strict=True)
        ]
        states = [reference_step(s, u, dt) for s, u in zip(states, inputs, strict=True)]
        error[k] = max(np.linalg.norm(s.zeta_hat - zeta_d) for s in states)
    ks = int(settle / dt)
    assert error[ks] < 2e-3, f"|zeta_tilde| at {settle} s = {error[ks]:.2e} (expected < 2e-3)"
    assert error[ks:].max() < band, f"max |zeta_tilde| after {settle} s = {error[ks:].max():.2e}"
