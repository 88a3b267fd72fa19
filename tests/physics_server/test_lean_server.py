"""The lean server: its array operations over the team give the numbers of the robot-by-robot
code bit for bit (readings, noise draws, clipping, the true frames), its on-line metrics give
the summary the formulas give over the full per-step series, and nothing it keeps grows with
the length of the run."""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np
import pinocchio as pin
import pytest
from robot_by_robot import noisy_sensing, true_sensing

import coop.evaluation.metrics as metrics_module
from agents.controller import Agent
from agents.interaction import true_internal_wrenches
from agents.kinematics import analytic_map, shift_wrench
from agents.node import AgentNode
from coop.core.errors import NumericalFault, PhysicsError
from coop.core.rotations import euler_zyx_from_matrix
from coop.core.stats import BINS_PER_DECADE, LogHistogram
from coop.evaluation.block import TELEMETRY_SCALARS
from coop.evaluation.metrics import (
    FINAL_WINDOW,
    SETTLE_THRESHOLD_FORCE,
    SETTLE_THRESHOLD_POSE,
    MetricsRecorder,
    TrueFrames,
    _internal_wrenches,
)
from coop.evaluation.stats import FinalWindow
from coop.run.inprocess import run_inprocess
from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, agent_config, build_scenario
from coop.wire.transport import InMemoryTransport
from physics_server.core import PhysicsCore
from physics_server.node import ServerNode
from physics_server.summary import finish_summary


def _scenario(topology: str = "ring4", seconds: float = 0.2, **kw) -> object:
    return build_scenario(
        ScenarioOptions(
            scenario="case2", topology=str(TOPOLOGY_DIR / f"{topology}.yaml"), seconds=seconds, **kw
        )
    )


def _random_torques(core: PhysicsCore, rng: np.random.Generator, scale: float) -> dict:
    return {i: rng.normal(0.0, scale, core.cell.index[i].effort.size) for i in core.ids}


@pytest.mark.parametrize("topology", ["ring4", "mixed4"])
def test_the_team_reading_is_every_robot_s_true_sensing_bit_for_bit(topology):
    """One gather and one stacked rotation for the team give what true_sensing and tool_pose
    give robot by robot (UR5s and Pandas mixed: different joint counts), along a motion."""
    core = PhysicsCore(_scenario(topology))
    rng = np.random.default_rng(0)
    for k in range(30):
        truth = core.truth()
        for r, i in enumerate(core.ids):
            one = true_sensing(core.cell, i)
            assert np.array_equal(one.q, truth.qs[r]) and np.array_equal(one.q_dot, truth.q_dots[r])
            assert np.array_equal(one.wrench_tool, truth.reading.wrench[r])
            assert np.array_equal(core.cell.tool_pose(i).pos, truth.reading.tool_pos[r])
        assert np.array_equal(core.cell.box_state().pos, truth.box_pos)
        assert np.abs(truth.reading.wrench).max() > 0.0  # grasped: the sensors read something
        core.advance(k, _random_torques(core, rng, 20.0))


@pytest.mark.parametrize("topology", ["ring4", "mixed4"])
def test_the_sensing_draws_the_same_noise_in_the_same_order_as_robot_by_robot(topology):
    scenario = _scenario(topology)
    core = PhysicsCore(scenario)
    rng = np.random.default_rng([scenario.options.seed, 0x5E45])  # the core's own seed
    rng.standard_normal()  # the generators are independent: offset them by one draw ...
    core.rng.standard_normal()  # ... on both sides
    for k in range(5):
        sensed = core.sense(k)
        for i in core.ids:
            one = noisy_sensing(core.cell, i, rng, scenario.options.noise)
            assert np.array_equal(one.q, sensed[i].q)
            assert np.array_equal(one.q_dot, sensed[i].q_dot)
            assert np.array_equal(one.wrench_tool, sensed[i].wrench)
        core.advance(k, _random_torques(core, np.random.default_rng(k), 5.0))
    assert rng.standard_normal() == core.rng.standard_normal()  # the streams stay together


def test_the_team_clip_is_each_robot_s_clip_and_counts_per_robot():
    core = PhysicsCore(_scenario("mixed4"))
    rng = np.random.default_rng(3)
    torques = _random_torques(core, rng, 200.0)  # [N, N m] many beyond their effort
    expected = {
        i: np.clip(torques[i], -core.cell.index[i].effort, core.cell.index[i].effort)
        for i in core.ids
    }
    counts = {i: int(np.count_nonzero(expected[i] != torques[i])) for i in core.ids}
    core.advance(0, torques)
    for i in core.ids:
        assert np.array_equal(core.cell.data.ctrl[core.cell.index[i].ctrl], expected[i])
    assert core.saturations == counts and sum(counts.values()) > 0


def _true_frames_robot_by_robot(models, qs, q_dots, phi_near):
    """The original TrueFrames step: analytic_map(phi) . twist robot by robot."""
    x, x_dot = [], []
    for (model, data, fid), q, v, near in zip(models, qs, q_dots, phi_near, strict=True):
        pin.forwardKinematics(model, data, q, v)
        oMf = pin.updateFramePlacement(model, data, fid)
        twist = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).vector
        phi = euler_zyx_from_matrix(oMf.rotation, near=near)
        x.append(np.concatenate([oMf.translation, phi]))
        x_dot.append(analytic_map(phi).dot(twist))
    return np.array(x), np.array(x_dot)


def test_the_true_frames_are_the_robot_by_robot_numbers():
    scenario = _scenario("mixed4")
    core = PhysicsCore(scenario)
    frames = TrueFrames(scenario)
    reference = TrueFrames(scenario)._models  # their own Pinocchio data
    rng = np.random.default_rng(5)
    for k in range(20):
        truth = core.truth()
        near = frames._phi.copy()
        x, x_dot = frames(truth.qs, truth.q_dots)
        x_ref, x_dot_ref = _true_frames_robot_by_robot(reference, truth.qs, truth.q_dots, near)
        assert np.array_equal(x, x_ref) and np.array_equal(x_dot, x_dot_ref), k
        core.advance(k, _random_torques(core, rng, 30.0))
    assert np.abs(x_dot).max() > 0.0  # the robots moved


def _summary_from_the_series(m: MetricsRecorder) -> dict:
    """The summary's metrics by the original formulas over the full per-step series."""
    sc = m.scenario
    n = m.count
    dt = sc.options.dt
    window = max(1, int(round(metrics_module.FINAL_WINDOW / dt)))

    def last(series):
        return series[max(0, n - window) : n]

    def final(series):
        return float(np.max(last(series)))

    def rms(series):
        w = last(series)
        return math.sqrt(float(w.dot(w)) / w.size)

    def settle(series, threshold):
        above = np.nonzero(series[:n] >= threshold)[0]
        if above.size == 0:
            return 0.0
        return None if above[-1] == n - 1 else float(m.t[above[-1] + 1])

    h = m.h_int_true[:n]
    track = np.linalg.norm(h - sc.h_int_d[None], axis=2).max(axis=1)
    est = np.linalg.norm(m.h_int_hat[:n] - h, axis=2).max(axis=1)
    force_norm = np.linalg.norm(h[:, :, :3], axis=2)
    kappa = m.kappa[:n].max(axis=1)
    gravity = m.gravity_mismatch[:n].max(axis=1)
    out = {}
    for name, series in {
        "observer_error": m.observer_error[:n],
        "reference_error": m.reference_error[:n],
        "task_error": m.task_error[:n],
        "task_rate_error": m.task_rate_error[:n],
        "internal_force_error": track,
        "internal_force_estimation_error": est,
    }.items():
        out[f"{name}_final"], out[f"{name}_rms"] = final(series), rms(series)
    out |= {
        "internal_force_peak": float(force_norm.max()),
        "internal_force_final": h[n - 1].tolist(),
        "kappa_peak": float(m.kappa[:n].max()),
        "kappa_final": final(kappa),
        "kappa_rms": rms(kappa),
        "pi_error_max": float(m.pi_error[:n].max()),
        "pi_error_identifiable_final": final(m.pi_error_identifiable[:n].max(axis=1)),
        "gravity_mismatch_initial": float(gravity[0]),
        "gravity_mismatch_peak": float(gravity.max()),
        "gravity_mismatch_final": final(gravity),
        "observer_settle_s": settle(m.observer_error, SETTLE_THRESHOLD_POSE),
        "task_settle_s": settle(m.task_error, SETTLE_THRESHOLD_POSE),
        "force_settle_s": settle(track, SETTLE_THRESHOLD_FORCE),
    }
    t0, t1 = sc.carry_window
    sel = (m.t[:n] >= t0) & (m.t[:n] <= t1)
    out["internal_force_carry_mean"] = h[sel, :, :3].mean(axis=0).tolist()
    out["internal_force_carry_max"] = float(force_norm[sel].max())
    return out


def test_the_on_line_summary_equals_the_formulas_over_the_full_series(monkeypatch):
    """A 0.35 s case-2 run whose 'last second' is 0.1 s (so the ring buffer wraps three times)
    and whose carry window is 0.05-0.25 s (three blocks of steps): every summary metric is the
    number the formulas give over the kept full series, exactly (==, no tolerance: the same
    values, summed in the same order)."""
    monkeypatch.setattr(metrics_module, "FINAL_WINDOW", 0.1)
    scenario = dataclasses.replace(_scenario(seconds=0.35), carry_window=(0.05, 0.25))
    result = run_inprocess(scenario, keep_series=True)
    m = result.metrics
    assert m.count == scenario.options.steps == 350
    expected = _summary_from_the_series(m)
    got = m.summary()
    assert set(expected) == set(got)
    for key, value in expected.items():
        assert got[key] == value, (key, got[key], value)
    assert all(result.summary[key] == value for key, value in expected.items())
    # the metrics moved: a run where they stay constant would compare nothing
    assert expected["observer_error_final"] != expected["observer_error_rms"]
    assert 0.0 < expected["kappa_peak"] and expected["task_settle_s"] is None


def _run(scenario, keep_series: bool, steps: int | None = None) -> tuple[ServerNode, dict]:
    """The in-process loop (coop.run.inprocess) with the node's keep_series chosen."""
    transport = InMemoryTransport()
    server = ServerNode(scenario, transport, "m", keep_series=keep_series)
    nodes = [
        AgentNode(Agent(agent_config(scenario, i)), transport, "m", scenario.impairments, 0)
        for i in server.ids
    ]
    for node in nodes:
        node.announce()
    for _ in range(scenario.options.steps if steps is None else steps):
        server.publish_sensing()
        for node in nodes:
            node.poll()
        assert server.try_advance()
    return server, finish_summary(server, 1.0, {n.id: n.final() for n in nodes})


def test_a_run_without_the_series_has_the_same_summary():
    scenario = _scenario(seconds=0.05)
    kept, with_series = _run(scenario, keep_series=True)
    lean, without = _run(scenario, keep_series=False)
    assert kept.metrics.series is not None and lean.metrics.series is None
    with pytest.raises(AttributeError, match="keep_series"):
        lean.metrics.kappa  # noqa: B018
    wall = {"step_us_median", "step_us_p99", "agent_step_us_median", "agent_step_us_p99"}
    assert {k: v for k, v in with_series.items() if k not in wall} == {
        k: v for k, v in without.items() if k not in wall
    }


def _kept_bytes(obj: object, seen: set[int] | None = None) -> int:
    """What `obj` keeps: the bytes of the numpy arrays and 8 bytes per entry of the lists,
    dicts and sets reachable from it through the project's objects (cycles cut; a histogram
    at its bound)."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, LogHistogram):  # its pending samples are bounded: count the bound
        return obj._counts.nbytes + 8 * LogHistogram.PENDING
    if isinstance(obj, dict):
        return 8 * len(obj) + sum(_kept_bytes(v, seen) for v in obj.values())
    if isinstance(obj, list | tuple | set | frozenset | deque):
        return 8 * len(obj) + sum(_kept_bytes(v, seen) for v in obj)
    if hasattr(obj, "__dict__") and type(obj).__module__.startswith(("physics_server", "coop")):
        return _kept_bytes(vars(obj), seen)
    return 0


def test_nothing_the_lean_server_keeps_grows_with_the_run():
    """The server node (keep_series=False) with its agents in process keeps as much after a
    run of 300 steps as after one of 100 (arrays, lists, dicts, histograms; the old node's
    per-run arrays and step-time list would differ); with the series kept, 584 bytes a step
    more at N = 4 (the check can fail)."""

    def kept_after(steps: int, keep_series: bool) -> int:
        server, _ = _run(_scenario(seconds=steps * 1e-3), keep_series)
        return _kept_bytes(server)

    lean = [kept_after(n, keep_series=False) for n in (100, 300)]
    assert lean[0] == lean[1], lean
    kept = [kept_after(n, keep_series=True) for n in (100, 300)]
    assert kept[1] - kept[0] == 200 * 584, kept  # [bytes]: 73 float64 a step


def _agents_run(steps: int) -> tuple[list[AgentNode], dict[int, list[float]]]:
    """A ring4 case-2 run of `steps` in process; each agent's step times also kept exactly."""
    scenario = _scenario(seconds=steps * 1e-3)
    transport = InMemoryTransport()
    server = ServerNode(scenario, transport, "a")
    nodes = [AgentNode(Agent(agent_config(scenario, i)), transport, "a") for i in server.ids]
    exact: dict[int, list[float]] = {node.id: [] for node in nodes}
    for node in nodes:
        add = node.step_us.add
        node.step_us.add = lambda v, add=add, out=exact[node.id]: (out.append(v), add(v))[1]
        node.announce()
    for _ in range(steps):
        server.publish_sensing()
        for node in nodes:
            node.poll()
        assert server.try_advance()
    return nodes, exact


def test_the_agents_step_time_figures_are_the_exact_ones_to_half_a_bin():
    """An agent's step times go to a LogHistogram (coop.core.stats: 500 bins a decade, each
    1.0046 wide): its Final's median and p99 are numpy's over the exact times to within half
    a bin, 10**(1/1000) - 1 = 0.23 %; steps_done counts them."""
    nodes, exact = _agents_run(300)
    half_bin = 10.0 ** (0.5 / BINS_PER_DECADE) - 1.0
    for node in nodes:
        final, times = node.final(), np.array(exact[node.id])
        assert node.steps_done == times.size == 300 and final.step == 299
        for got, q in ((final.step_us_median, 50), (final.step_us_p99, 99)):
            want = float(np.percentile(times, q))
            assert abs(got - want) <= half_bin * want, (q, got, want)


def test_nothing_an_agent_node_keeps_grows_with_the_run():
    """After 300 steps an agent node keeps as much as after 100 (its step times were a list
    of 32 B a step)."""
    kept = [[_kept_bytes(vars(node)) for node in _agents_run(n)[0]] for n in (100, 300)]
    assert kept[0] == kept[1], kept
    assert min(kept[0]) > 36_000  # the histogram's counts are among what was looked at


def test_the_final_window_keeps_the_last_rows_oldest_first():
    w = FinalWindow(4, 2)
    assert w.values().shape == (0, 2)
    w.push_rows(np.array([[0, 0], [1, -1], [2, -2]]))
    assert np.array_equal(w.values()[:, 0], [0, 1, 2])
    w.push_rows(np.array([[3, -3]]))
    w.push_rows(np.array([[k, -k] for k in range(4, 7)]))  # wraps
    assert np.array_equal(w.values()[:, 0], [3, 4, 5, 6])
    w.push_rows(np.array([[k, -k] for k in range(7, 16)]))  # more than the window at once
    assert np.array_equal(w.values(), [[12, -12], [13, -13], [14, -14], [15, -15]])
    assert w.count == 16


def test_the_histogram_quantiles_are_numpy_s_to_the_bin_width():
    rng = np.random.default_rng(2)
    width = 10.0 ** (1.0 / BINS_PER_DECADE) - 1.0  # relative bin width
    for samples in (
        rng.lognormal(np.log(300.0), 0.4, 5000),  # [us] step-time like
        np.concatenate([rng.normal(1500.0, 50.0, 3000), rng.normal(9000.0, 500.0, 30)]),
        np.array([42.0]),
    ):
        h = LogHistogram()
        for v in [*samples, math.nan]:  # a NaN: a missing value, not counted
            h.add(float(v))
        assert h.count == samples.size
        for q in (0, 1, 50, 90, 99, 100):
            exact = float(np.percentile(samples, q))
            assert abs(h.percentile(q) - exact) <= width * exact, (q, h.percentile(q), exact)
    assert math.isnan(LogHistogram().median())


def test_the_scalar_order_is_the_record_s():
    from coop.results import record

    assert TELEMETRY_SCALARS == record._AGENT_SCALARS
    assert FINAL_WINDOW == 1.0  # [s] "the last second" of the README


def test_the_wrench_shift_is_shift_wrench_row_by_row():
    """The metrics' block-wise m + r x f to the box centre and internal part are
    agents.kinematics.shift_wrench and agents.interaction.true_internal_wrenches, step by
    step."""
    core = PhysicsCore(_scenario())
    rng = np.random.default_rng(1)
    truths = []
    for k in range(5):
        core.advance(k, _random_torques(core, rng, 20.0))
        truths.append(core.truth())
    wrench = np.array([t.reading.wrench for t in truths])
    tool_to_box = np.array([t.reading.tool_pos - t.box_pos for t in truths])
    got = _internal_wrenches(wrench, tool_to_box)
    for j, t in enumerate(truths):
        w, p = t.reading.wrench, t.reading.tool_pos
        h = np.array([shift_wrench(w[r], p[r], t.box_pos) for r in range(len(core.ids))])
        assert np.array_equal(got[j], true_internal_wrenches(h))
    assert np.abs(got).max() > 0.0


def test_a_block_holds_each_command_field_under_its_name():
    """Commands whose every per-agent scalar and vector is a distinct known value: the block
    (and so the record) puts each where its name says, agents in topology order."""
    from coop.wire.messages import Command

    scenario = _scenario()
    core = PhysicsCore(scenario)
    m = MetricsRecorder(scenario)
    degree = {i: len(scenario.topology.neighbours(i)) for i in core.ids}
    for k in range(3):
        commands = [
            Command(
                sender=i,
                step=k,
                tau=np.full(core.cell.index[i].effort.size, 0.1 * r),
                x_hat=np.full(6 * scenario.n, 1.0 + r),
                zeta_hat=np.full(scenario.J_sigma.shape[0], 2.0 + r),
                h_int_hat=np.full(6, 3.0 + r),
                u_f=np.full(6, 4.0 + r),
                pi_hat=m.truths[r].pi * (1.0 + 0.01 * (r + 1)),  # pi_error 0.01 (r + 1)
                q_hat=np.full(core.cell.index[i].effort.size, 0.1 * r + 0.01 * k),
                next_x_hat=np.full(6 * scenario.n, 5.0 + r),
                next_zeta_hat=np.full(scenario.J_sigma.shape[0], 6.0 + r),
                next_zeta_hat_dot=np.full(scenario.J_sigma.shape[0], 7.0 + r),
                kappa=10.0 + r,
                s_norm=20.0 + r,
                estimate_step=np.full(degree[i], k - 1.0),
                estimate_dropped=np.full(degree[i], float(r)),
            )
            for r, i in enumerate(core.ids)
        ]
        tau = np.concatenate([c.tau for c in commands])
        m.add(k, core.truth(), commands, tau, core.cell.box_pose().copy())
        core.advance(k, tau)
    b = m.flush()
    agents = np.arange(scenario.n)
    row = {name: c for c, name in enumerate(TELEMETRY_SCALARS)}
    assert np.array_equal(b.scalars[:, row["kappa"]], np.tile(10.0 + agents, (3, 1)))
    assert np.array_equal(b.scalars[:, row["s_norm"]], np.tile(20.0 + agents, (3, 1)))
    np.testing.assert_allclose(
        b.scalars[:, row["pi_error"]], np.tile(0.01 * (agents + 1), (3, 1)), rtol=1e-12
    )
    for r, truth in enumerate(m.truths):  # the errors against each robot's own truth
        pi_hat = np.tile(truth.pi * (1.0 + 0.01 * (r + 1)), (3, 1))
        q_hat = 0.1 * r + 0.01 * np.arange(3)[:, None] + np.zeros(truth.model.nv)
        pi_error, gravity, identifiable = truth.errors(pi_hat, q_hat)
        assert np.array_equal(b.scalars[:, row["pi_error"], r], pi_error)
        assert np.array_equal(b.scalars[:, row["gravity_mismatch"], r], gravity)
        assert np.array_equal(b.scalars[:, row["pi_error_identifiable"], r], identifiable)
        assert gravity.min() > 0.0 and len(set(gravity.tolist())) == 3  # depends on q_hat
    for offset, name in enumerate(("x_hat", "zeta_hat", "h_int_hat", "u_f")):
        assert np.array_equal(getattr(b, name)[:, :, 0], np.tile(1.0 + offset + agents, (3, 1)))
    assert np.array_equal(b.estimate_step[:, 0], [-1.0, 0.0, 1.0])
    assert np.array_equal(b.k, [0, 1, 2]) and b.tau.shape == (3, tau.size)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_torque_is_refused_before_it_reaches_mujoco(bad):
    core = PhysicsCore(_scenario("mixed4"))
    torques = {i: np.zeros(core.cell.index[i].effort.size) for i in core.ids}
    torques[3][2] = bad
    ctrl = core.cell.data.ctrl.copy()
    with pytest.raises(NumericalFault, match=r"^robot 3: non-finite torque at step 4$"):
        core.advance(4, torques)
    assert np.array_equal(core.cell.data.ctrl, ctrl)  # nothing was applied
    with pytest.raises(PhysicsError, match="non-finite torque"):
        core.cell.apply_team_torques(core.team, np.concatenate(list(torques.values())))


@pytest.mark.parametrize("scenario_name", ["case1", "case2"])
def test_the_reference_along_a_block_is_the_reference_step_by_step(scenario_name):
    """sigma_d and sigma_d_dot over a block of times, every segment's start and end and the
    times around them included, are reference(t)'s numbers bit for bit."""
    from coop.evaluation.metrics import _reference_along

    reference = build_scenario(ScenarioOptions(scenario=scenario_name)).reference
    _, t0, duration, _ = reference.arrays()
    assert t0.size >= 1
    edges = np.concatenate([t0, t0 + duration])
    t = np.unique(np.concatenate([np.arange(0, 26000) * 1e-3, edges, edges + 1e-9, edges - 1e-9]))
    sigma, sigma_dot = _reference_along(reference, t)
    for j, t_j in enumerate(t.tolist()):
        expected = reference(t_j)
        assert np.array_equal(sigma[j], expected[0]) and np.array_equal(sigma_dot[j], expected[1])


def test_the_block_rotations_are_the_single_ones_bit_for_bit():
    """coop.core.rotations' block forms (the evaluation's true frames) against the functions of
    one rotation: the unwrapped ZYX angles along a block and T(phi)^-1, equal bit for bit."""
    from coop.core.rotations import (
        euler_rate_matrix_inv,
        euler_rate_matrix_inv_stacked,
        euler_zyx_along,
        matrix_from_euler_zyx,
    )

    rng = np.random.default_rng(3)
    steps, n = 7, 3
    phis = np.cumsum(rng.uniform(-1.5, 1.5, (steps, n, 3)), axis=0)  # across the +-pi cut
    phis[..., 1] = np.clip(phis[..., 1], -1.4, 1.4)
    R = np.array([[matrix_from_euler_zyx(p) for p in row] for row in phis])
    near = rng.uniform(-3.0, 3.0, (n, 3))
    along = euler_zyx_along(R, near)
    for k in range(n):
        previous = near[k]
        for j in range(steps):
            one = euler_zyx_from_matrix(R[j, k], near=previous)
            assert np.array_equal(along[j, k], one)
            previous = one
    stacked = euler_rate_matrix_inv_stacked(along)
    for j in range(steps):
        for k in range(n):
            assert np.array_equal(stacked[j, k], euler_rate_matrix_inv(along[j, k]))
