"""The Zenoh transport's profiles and the wire's floor benchmark.

Zenoh sessions are opened only in child processes (tests/coop/zenoh_transport_checks.py, the
floor's own processes), which the tests wait for: never on sleeps. No test times anything."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from coop.bench import floor
from coop.bench.floor import (
    DESIGNS,
    PROTOCOL_DESIGN,
    codec_costs,
    lockstep_messages,
    ring_neighbours,
    zenoh_floor,
)
from coop.core.errors import ConfigError
from coop.run.children import process_alive
from coop.wire.messages import MAX_PAYLOAD
from coop.wire.zenoh_transport import (
    DEFAULT_PROFILE,
    LOWLATENCY_MAX_PAYLOAD,
    PROFILES,
    ZenohProfile,
    ZenohSettings,
    agent_settings,
    server_settings,
    settings_from_options,
)

CHECKS = Path(__file__).with_name("zenoh_transport_checks.py")


# ---- profiles and settings ---------------------------------------------------------------------
def test_the_profiles_write_their_entries_into_the_zenoh_config():
    tuned = ZenohSettings(profile=PROFILES["tuned"]).to_config()
    assert json.loads(tuned.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(tuned.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(tuned.get_json("transport/unicast/qos/enabled")) is False  # Zenoh's rule
    default = ZenohSettings(profile=PROFILES["default"]).to_config()
    zenoh_own = ZenohSettings(profile=ZenohProfile("none")).to_config()
    for key in ("transport/shared_memory", "transport/unicast"):
        assert default.get_json(key) == zenoh_own.get_json(key)  # "default" leaves them alone
    assert json.loads(default.get_json("transport/unicast/lowlatency")) is False


def test_the_profile_option_reaches_every_kind_of_settings():
    role = agent_settings(2, [1, 3])
    assert ZenohSettings().profile == PROFILES[DEFAULT_PROFILE]
    for name in PROFILES:
        embedded = settings_from_options(role, None, None, None, profile=name)
        assert embedded.profile == PROFILES[name]
        assert (embedded.listen, embedded.connect) == (role.listen, role.connect)
        routed = settings_from_options(server_settings(), ["tcp/h:7447"], None, None, None, name)
        assert routed.profile == PROFILES[name] and routed.mode == "client"
    assert settings_from_options(role, None, None, None).profile == PROFILES[DEFAULT_PROFILE]
    with pytest.raises(ConfigError, match="valid: default, tuned"):
        settings_from_options(role, None, None, None, profile="fast")


def test_a_profile_with_an_unknown_wake_is_refused():
    with pytest.raises(ConfigError, match="valid: event, queue"):
        ZenohSettings(profile=ZenohProfile("x", wake="poll")).to_config()


def test_the_lowlatency_limit_leaves_room_for_every_real_message():
    # the decoder's own bound is far above the largest real message; the lowlatency
    # transport's refusal threshold is too (floor.lockstep_messages: a 16-robot ring)
    assert LOWLATENCY_MAX_PAYLOAD < MAX_PAYLOAD
    for msg in lockstep_messages(16).values():
        assert 10 * len(msg.encode()) < LOWLATENCY_MAX_PAYLOAD


# ---- a real exchange, per pair of profiles -----------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize(
    ("listener", "connector"),
    [("default", "default"), ("tuned", "tuned"), ("default", "tuned"), ("tuned", "default")],
)
def test_each_profile_delivers_in_order_and_wakes_the_loop(listener, connector):
    port = floor.free_port_block(1, 18650)
    proc = subprocess.run(
        [sys.executable, str(CHECKS), listener, connector, str(port)],
        capture_output=True,
        text=True,
        timeout=120,
        stdin=subprocess.DEVNULL,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["profiles"] == [listener, connector]
    assert out["received"] == {"t/one": list(range(1, 50, 2)), "t/two": list(range(0, 50, 2))}
    assert out["idle_wait"] is False and out["waits_true"] is True
    assert out["wait_after_drain"] is False
    assert out["wait_after_wake"] is True and out["wait_after_that"] is False
    # the connector publishes: only a lowlatency publisher refuses the oversized payload
    assert out["oversized"] == ("oversized" if PROFILES[connector].lowlatency else "sent")


# ---- the floor benchmark -----------------------------------------------------------------------
def test_the_floor_exchanges_the_real_message_sizes_of_a_ring():
    assert ring_neighbours(1, 4) == (2, 4) and ring_neighbours(4, 4) == (1, 3)
    assert ring_neighbours(1, 2) == (2,)
    msgs = lockstep_messages(16)
    assert msgs["estimate"].x_hat.size == msgs["command"].x_hat.size == 6 * 16
    assert msgs["command"].estimate_step.size == 2


def test_codec_costs_reports_every_lockstep_type():
    out = codec_costs(n_agents=4, rounds=1, calls=5)
    for name in ("sensing", "estimate", "command"):
        assert out[name]["bytes"] > 0 and out[name]["encode_us"] > 0 < out[name]["decode_us"]
    assert out["agent_step_us"] > 2 * out["command"]["decode_us"]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("profile", "design"),
    [("default", PROTOCOL_DESIGN)] + [("tuned", design) for design in DESIGNS],
)
def test_the_zenoh_floor_runs_its_processes_to_the_end_and_leaves_none(profile, design):
    """... and holds its ports' locks while it runs: a block searched for once its processes
    are started (before they listen) is another."""
    from coop.wire.ports import free_port_block

    pids: dict[str, int] = {}
    others: list[int] = []

    def started(p: dict[str, int]) -> None:
        pids.update(p)
        with free_port_block(4) as other:
            others.append(int(other))

    out = zenoh_floor(3, profile, 0.2, design=design, on_started=started)
    assert set(pids) == {"server", "agent 1", "agent 2", "agent 3"}
    assert abs(others[0] - out["port"]) >= 4, (others, out["port"])  # the blocks do not overlap
    assert out["profile"] == profile and out["design"] == design and out["n_agents"] == 3
    assert out["steps"] > 0 and out["steps_per_s"] > 0
    assert out["payload_bytes"] == {k: len(m.encode()) for k, m in lockstep_messages(3).items()}
    assert not any(process_alive(p) for p in pids.values()), "a floor process outlived the run"


def test_the_tuned_profile_sets_zenohs_thread_pools_unless_the_user_did(monkeypatch):
    """apply_runtime: $ZENOH_RUNTIME becomes the tuned profile's one pool when unset, a value the
    user set stays, and the default profile leaves it alone."""
    from coop.wire.zenoh_transport import ONE_POOL_RUNTIME, PROFILES, ZENOH_RUNTIME_ENV

    monkeypatch.delenv(ZENOH_RUNTIME_ENV, raising=False)
    PROFILES["default"].apply_runtime()
    assert ZENOH_RUNTIME_ENV not in os.environ
    PROFILES["tuned"].apply_runtime()
    assert os.environ[ZENOH_RUNTIME_ENV] == ONE_POOL_RUNTIME
    monkeypatch.setenv(ZENOH_RUNTIME_ENV, "(app: (worker_threads: 2))")
    PROFILES["tuned"].apply_runtime()
    assert os.environ[ZENOH_RUNTIME_ENV] == "(app: (worker_threads: 2))"
