"""The compiled controller step (agents/compiled.py, backend "numba") against the numpy step,
the readable reference: step by step on inputs recorded from real runs, both from the same
state, the outputs and the new state agree to 1e-12 (relative to max(1, |value|)); UR5 and
Panda, kinematic and interaction mode, leader and follower.

Why from the same state at every step: replayed open loop (the recorded sensing does not answer
the torque), the controller's own loop through the Kalman prediction amplifies any difference
~2x per step, so the two backends' rounding (BLAS against loops, ~1e-16) reaches 1e-12 after
~15 free-running steps and O(1) after ~50. Each step is compared, not the drift.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import warnings

import numpy as np
import pytest

from agents import compiled
from agents.controller import Agent
from coop.core.config import REFERENCE_LAWS
from coop.core.errors import NumericalFault
from coop.run.inprocess import run_inprocess
from coop.scenario.scenarios import ScenarioOptions, agent_config, build_scenario

pytestmark = pytest.mark.skipif(not compiled.available()[0], reason=compiled.available()[1])

TOL = 1e-12
STEPS = 400  # 0.4 s: the start transient, the estimator's time-varying gains, the first moves


def _record(
    scenario_name: str,
    estimator: str = "kalman",
    law: str = "paper",
    steps: int = STEPS,
    prediction_horizon: int = 0,
    impairments: dict | None = None,
) -> tuple[object, dict]:
    """Every agent's step inputs of a numpy in-process run of mixed4 (UR5 1 leads, Panda 2)
    with layer 0's law `law` (and a receiver-side prediction, links impaired)."""
    options = ScenarioOptions(
        scenario=scenario_name,
        topology="topologies/mixed4.yaml",
        seconds=steps * 1e-3,
        backend="numpy",
        estimator={"kind": estimator},
        gains={"reference_law": law, "prediction_horizon": prediction_horizon},
        impairments=impairments,
    )
    scenario = build_scenario(options)
    inputs: dict[int, list] = {}
    step = Agent.step

    def recording(self, k, q, q_dot, wrench, neighbours, ages=None):  # type: ignore[no-untyped-def]
        inputs.setdefault(self.cfg.agent_id, []).append(
            (
                k,
                q.copy(),
                q_dot.copy(),
                wrench.copy(),
                [e._replace() for e in neighbours],
                ages,
            )
        )
        return step(self, k, q, q_dot, wrench, neighbours, ages)

    Agent.step = recording  # type: ignore[method-assign]
    try:
        run_inprocess(scenario)
    finally:
        Agent.step = step  # type: ignore[method-assign]
    return scenario, inputs


@pytest.fixture(scope="module")
def case2():
    return _record("case2")


@pytest.fixture(scope="module")
def case1():
    return _record("case1")


def _relative(a: object, b: object) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape
    return float(np.max(np.abs(a - b), initial=0.0) / max(1.0, np.max(np.abs(a), initial=0.0)))


def _sync(src: Agent, dst: Agent) -> None:
    """dst takes src's state (the estimators, the previous torque, the Euler-angle branch)."""
    dst.state = copy.deepcopy(src.state)


def _compare(scenario, inputs, agent_id: int) -> tuple[float, str]:
    cfg = agent_config(scenario, agent_id)
    ref = Agent(dataclasses.replace(cfg, backend="numpy"))
    fast = Agent(dataclasses.replace(cfg, backend="numba"))
    assert (ref.backend, fast.backend) == ("numpy", "numba")
    worst, where = 0.0, ""
    for k, q, q_dot, wrench, neighbours, ages in inputs[agent_id]:
        _sync(ref, fast)
        tau_a, est_a, tel_a = ref.step(k, q, q_dot, wrench, neighbours, ages)
        tau_b, est_b, tel_b = fast.step(k, q, q_dot, wrench, neighbours, ages)
        pairs = {
            "tau": (tau_a, tau_b),
            **{f: (getattr(est_a, f), getattr(est_b, f)) for f in ("x_hat", "zeta_hat")},
            "zeta_hat_dot": (est_a.zeta_hat_dot, est_b.zeta_hat_dot),
            **{f: (getattr(tel_a, f), getattr(tel_b, f)) for f in tel_a._fields},
            "pi_hat": (ref.state.pi_hat, fast.state.pi_hat),
            "joint estimate": (
                ref.state.joint_estimate.as_array(),
                fast.state.joint_estimate.as_array(),
            ),
            "u_f": (ref.state.force_integral.u_f, fast.state.force_integral.u_f),
            "phi": (ref.state.phi, fast.state.phi),
        }
        if ref.state.momentum_observer is not None:
            mo_a, mo_b = ref.state.momentum_observer, fast.state.momentum_observer
            pairs["momentum observer"] = (
                np.concatenate((mo_a.integral, mo_a.theta, mo_a.momentum0)),
                np.concatenate((mo_b.integral, mo_b.theta, mo_b.momentum0)),
            )
        assert len(ref.state_bytes()) == len(fast.state_bytes())
        for name, (a, b) in pairs.items():
            r = _relative(a, b)
            if r > worst:
                worst, where = r, f"{name} at step {k}"
    return worst, where


@pytest.mark.parametrize("agent_id", [1, 2], ids=["ur5-leader", "panda-follower"])
def test_backends_agree_step_by_step_in_interaction_mode(case2, agent_id):
    worst, where = _compare(*case2, agent_id)
    assert worst <= TOL, f"largest relative difference {worst:.2e} ({where})"


@pytest.mark.parametrize("agent_id", [1, 2], ids=["ur5-leader", "panda-follower"])
def test_backends_agree_step_by_step_in_kinematic_mode(case1, agent_id):
    worst, where = _compare(*case1, agent_id)
    assert worst <= TOL, f"largest relative difference {worst:.2e} ({where})"


@pytest.mark.parametrize("law", ["damped", "linear"])
@pytest.mark.parametrize("agent_id", [1, 2], ids=["ur5-leader", "panda-follower"])
def test_backends_agree_step_by_step_under_each_reference_law(law, agent_id):
    """The whole step under the delay-robust laws of layer 0 (the printed law: the tests
    above), over the first LAW_STEPS steps of case 2."""
    worst, where = _compare(*_recorded_law(law), agent_id)
    assert worst <= TOL, f"{law}: largest relative difference {worst:.2e} ({where})"


LAW_STEPS = 200  # 0.2 s: the start transient of layer 0 and the first moves


@pytest.mark.parametrize("agent_id", [1, 2], ids=["ur5-leader", "panda-follower"])
def test_backends_agree_step_by_step_with_the_neighbours_predicted(agent_id):
    """The receiver-side prediction (agents/prediction.py, horizon 20 steps, mixed4's limit)
    on links 10 ms late that lose 1 message in 5: ages 0-20+ every step."""
    scenario, inputs = _record(
        "case2",
        law="linear",
        steps=LAW_STEPS,
        prediction_horizon=20,
        impairments={"default": {"delay_ms": 10, "loss": 0.2}},
    )
    ages = {a for *_, step_ages in inputs[agent_id] for a in step_ages}
    assert {0, 10, 11} <= ages, sorted(ages)  # the priors, and late and lost estimates in use
    worst, where = _compare(scenario, inputs, agent_id)
    assert worst <= TOL, f"largest relative difference {worst:.2e} ({where})"


@functools.cache
def _recorded_law(law: str) -> tuple[object, dict]:
    return _record("case2", law=law, steps=LAW_STEPS)


def test_each_reference_law_has_a_kernel_code():
    codes = compiled.REFERENCE_LAW_CODES
    assert set(codes) == set(REFERENCE_LAWS) and len(set(codes.values())) == len(codes)


@pytest.mark.parametrize("estimator", ["none", "lowpass"])
def test_backends_agree_with_the_other_estimators(estimator):
    scenario, inputs = _record("case2", estimator)
    inputs = {i: v[:100] for i, v in inputs.items()}
    worst, where = _compare(scenario, inputs, 3)
    assert worst <= TOL, f"largest relative difference {worst:.2e} ({where})"


def test_the_compiled_step_names_a_non_finite_input_as_the_numpy_step_does(case2):
    scenario, inputs = case2
    cfg = agent_config(scenario, 2)
    k, q, q_dot, wrench, neighbours, _ = inputs[2][50]
    messages = []
    for backend in ("numpy", "numba"):
        agent = Agent(dataclasses.replace(cfg, backend=backend))
        for step in inputs[2][:50]:
            agent.step(*step)
        bad = q_dot.copy()
        bad[3] = math.nan
        with pytest.raises(NumericalFault) as err:
            agent.step(k, q, bad, wrench, neighbours)
        messages.append(str(err.value))
    assert messages[0] == messages[1] == "robot 2: non-finite q_dot (sensed) at step 50"


def test_a_backend_that_cannot_load_falls_back_to_numpy_with_one_warning(monkeypatch):
    monkeypatch.setattr(compiled, "available", lambda: (False, "numba cannot be imported (test)"))
    monkeypatch.setattr(compiled, "_fallback_warned", False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert compiled.resolve_backend("numba") == "numpy"
        assert compiled.resolve_backend("numba") == "numpy"
        assert compiled.resolve_backend("numpy") == "numpy"
    assert [str(w.message) for w in caught] == [
        "numba cannot be imported (test): the numpy backend runs instead"
    ]


def test_an_unknown_backend_is_refused_with_its_name(case2):
    scenario, _ = case2
    from coop.core.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown backend 'fortran'"):
        dataclasses.replace(agent_config(scenario, 1), backend="fortran")
