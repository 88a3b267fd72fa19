"""The wire's documentation (coop.wire.spec, coop.wire.spec_fields, docs/wire.md,
docs/wire.schema.json) against the code and against real traffic.

- every field of every message class has its unit, size and meaning in coop.wire.spec_fields,
  and no entry there names a field that does not exist;
- docs/wire.md and docs/wire.schema.json are what the generator writes now;
- real encoded messages validate against the JSON Schema, and their arrays have the sizes the
  documentation gives (evaluated on the run's robots and topology): the sensing, estimates and
  commands of an in-process run; in the slow test, every payload of a distributed ring4 run
  through a router;
- examples/listen.py (eclipse-zenoh and msgpack only) decodes every message of that run, and
  each decoded message equals coop's own decoding of the same payload.
"""

import base64
import dataclasses
import json
import os
import queue
import re
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from procs import kill_group

from coop.core.robots import get_robot_type
from coop.run import inprocess
from coop.run.routers import plain_router
from coop.scenario.scenarios import ScenarioOptions, build_scenario
from coop.wire import keys, spec, spec_fields
from coop.wire.messages import DROP_REASONS, MESSAGE_TYPES, Control, Final, Ready
from coop.wire.ports import free_port_block
from coop.wire.transport import InMemoryTransport

ROOT = Path(__file__).resolve().parents[2]
RING4 = ROOT / "topologies" / "ring4.yaml"
LISTEN = ROOT / "examples" / "listen.py"
PORTS = (8100, 8200)  # this file's port range
BY_TYPE = {cls.TYPE: cls for cls in MESSAGE_TYPES}
# The documented keys (docs/wire.md's table) as patterns: <run> any run, <i> an agent id.
_KEYS = [
    (re.compile("^" + re.escape(k.key).replace("<run>", "[^/]+").replace("<i>", r"(\d+)") + "$"), k)
    for k in spec_fields.KEYS
    if k.payload
]


@pytest.fixture(scope="module")
def validator() -> jsonschema.Draft202012Validator:
    schema = json.loads((ROOT / spec.WIRE_SCHEMA).read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


# ---- the documentation against the code ---------------------------------------------------------
def test_every_message_field_is_documented_and_every_entry_is_a_field():
    assert spec_fields.missing_docs() == []
    for cls in MESSAGE_TYPES:
        names = [f.name for f in dataclasses.fields(cls)]
        assert [f.name for f in spec.wire_fields(cls)] == names
        for f in spec.wire_fields(cls):
            assert f.doc.meaning and f.doc.unit, (cls.TYPE, f.name)
            assert bool(f.doc.size) == (f.name in cls.ARRAYS), (cls.TYPE, f.name)


def test_the_completeness_check_catches_a_missing_and_an_extra_entry(monkeypatch):
    table = {t: dict(fields) for t, fields in spec_fields.FIELDS.items()}
    del table["sensing"]["q_dot"]
    table["command"]["torque"] = spec_fields.FieldDoc("N m", "no such field", "n")
    monkeypatch.setattr(spec_fields, "FIELDS", table)
    documented = [k for k in spec_fields.KEYS if k.builder != "fault_key"]
    documented.append(spec_fields.KeyDoc("gone_key", ("<run>",), "ready", "x", "y"))
    monkeypatch.setattr(spec_fields, "KEYS", tuple(documented))
    assert spec_fields.missing_docs() == [
        "sensing.q_dot: no entry in FIELDS",
        "command.torque: documented, but no such field",
        "keys.fault_key: no entry in KEYS",
        "KEYS: keys.gone_key does not exist",
    ]


def test_every_key_of_keys_py_is_in_the_key_table():
    builders = {n for n in dir(keys) if n.endswith("_key") and callable(getattr(keys, n))}
    assert {k.builder for k in spec_fields.KEYS} == builders
    assert {t for k in spec_fields.KEYS for t in k.payloads} == set(BY_TYPE)


def test_the_generator_s_layout_is_the_encoder_s_byte_for_byte():
    assert spec.check_layout() in spec.FORMS


@pytest.mark.parametrize(
    ("path", "flag"), [(spec.WIRE_MD, "--markdown"), (spec.WIRE_SCHEMA, "--json-schema")]
)
def test_the_docs_are_what_the_generator_writes_now(path, flag):
    proc = subprocess.run(
        [sys.executable, "-m", "coop.wire.spec", flag],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert (ROOT / path).read_text() == proc.stdout, (
        f"{path} is stale: run `python -m coop.wire.spec {flag} > {path}`"
    )


def test_the_markdown_has_every_message_field_and_key():
    text = (ROOT / spec.WIRE_MD).read_text()
    for cls in MESSAGE_TYPES:
        section = text.split(f"### {cls.TYPE}\n", 1)[1].split("\n### ", 1)[0]
        for f in dataclasses.fields(cls):
            assert f"| `{f.name}` |" in section, (cls.TYPE, f.name)
    for k in spec_fields.KEYS:
        assert f"`{k.key}`" in text
    for reason in DROP_REASONS:
        assert f"`{reason}`" in text


# ---- real messages against the schema -----------------------------------------------------------
def _dims(scenario) -> dict[int, dict[str, int]]:
    """The values of spec_fields.SIZES' symbols for each agent of `scenario`."""
    topo = scenario.topology
    nv = {r.agent_id: get_robot_type(r.robot).nv for r in scenario.layout.robots}
    return {
        i: {
            "n": nv[i],
            "N": len(topo.ids),
            "N_i": len(topo.neighbours(i)),
            "L": 6,
            "R": len(DROP_REASONS),
        }
        for i in topo.ids
    }


def _size(expr: str, dims: dict[str, int]) -> int | None:
    if expr == "*":
        return None
    return int(np.prod([int(t) if t.isdigit() else dims[t] for t in expr.split()]))


def _key_type(key: str, payload: bytes) -> tuple[str, int | None]:
    """The message type docs/wire.md's key table gives for `key` (of several, the payload's),
    and the agent it names."""
    found = [(m, doc) for pattern, doc in _KEYS if (m := pattern.match(key))]
    assert len(found) == 1, f"{key}: documented {len(found)} times"
    m, doc = found[0]
    kind = msgpack.unpackb(payload)[1]
    assert kind in doc.payloads, (key, kind)
    return kind, int(m[1]) if m.groups() else None


def _check_payload(validator, key: str, payload: bytes, dims: dict[int, dict[str, int]]):
    """Validate one real payload: the schema, the documented type of its key, the sizes of its
    arrays; return coop's decoding of it."""
    instance = spec.payload_instance(payload)
    errors = [e.message for e in validator.iter_errors(instance)]
    assert errors == [], (key, errors[:3])
    type_, agent = _key_type(key, payload)
    msg = BY_TYPE[type_].decode(payload)
    if agent is not None and type_ != "sensing":
        assert msg.sender == agent, key
    for f in spec.wire_fields(type(msg)):
        if f.wire == "array":
            want = _size(f.doc.size, dims[agent])
            assert want is None or getattr(msg, f.name).size == want, (key, f.name)
    return msg


class _Capturing(InMemoryTransport):
    """The in-memory transport, keeping every (key, payload) published."""

    captured: list[tuple[str, bytes]] = []

    def publish(self, key: str, payload: bytes) -> None:
        self.captured.append((key, payload))
        super().publish(key, payload)


def test_real_messages_of_an_inprocess_run_validate_against_the_schema(monkeypatch, validator):
    """The payloads of a 20-step in-process case-2 run (sensing, priors and estimates,
    commands), and the end-of-run and control-plane messages as the processes build them."""
    captured: list[tuple[str, bytes]] = []
    monkeypatch.setattr(_Capturing, "captured", captured)
    monkeypatch.setattr(inprocess, "InMemoryTransport", _Capturing)
    opts = ScenarioOptions(scenario="case2", topology=str(RING4), seconds=0.02)
    scenario = build_scenario(opts)
    inprocess.run_inprocess(scenario, run="spec")
    ids = scenario.topology.ids
    dims = _dims(scenario)
    for i in ids:
        n_links = dims[i]["N_i"]
        final = Final(
            sender=i,
            step=19,
            state=np.arange(40.0).tobytes(),
            step_us_median=310.5,
            step_us_p99=1200.0,
            link_stats=np.arange(6.0 * n_links),
            dropped=np.zeros(len(DROP_REASONS)),
        )
        captured += [
            (keys.final_key("spec", i), final.encode()),
            (keys.ready_key("spec", i), Ready(sender=i, step=-1).encode()),
            (
                keys.fault_key("spec", i),
                Control(sender=i, step=7, command="fault", reason="RuntimeError: x").encode(),
            ),
        ]
    finish = Control(sender=0, step=19, command="finish")
    captured.append((keys.control_key("spec"), finish.encode()))
    types = Counter()
    for key, payload in captured:
        types[type(_check_payload(validator, key, payload, dims)).TYPE] += 1
    assert set(types) == set(BY_TYPE)
    assert types["sensing"] == types["command"] == 20 * len(ids)


def test_the_schema_rejects_what_decode_rejects(validator):
    """Not vacuous: a payload with another version, type, a missing element, a str for an int,
    an extra element, a short lengths bin is invalid (and decode raises on each)."""
    good = msgpack.unpackb(Ready(sender=2, step=-1).encode())
    assert validator.is_valid(spec.json_instance(good))
    est = BY_TYPE["estimate"](sender=1, step=3, x_hat=np.zeros(24), zeta_hat=np.zeros(6),
                              zeta_hat_dot=np.ones(6))  # fmt: skip
    good_est = msgpack.unpackb(est.encode())
    assert validator.is_valid(spec.json_instance(good_est))
    if isinstance(good, dict):
        bad = [{**good, "v": 99}, {**good, "type": "nope"}, {**good, "step": "3"}]
        bad.append({k: v for k, v in good.items() if k != "sender"})
    else:
        bad = [[99, *good[1:]], [good[0], "nope", *good[2:]], good[:-1], [*good, 1]]
        bad.append([*good[:3], "3", *good[4:]])
        if isinstance(good_est[-2], bytes):
            bad.append([*good_est[:-2], good_est[-2][:8], good_est[-1]])
    for body in bad:
        assert not validator.is_valid(spec.json_instance(body)), body
        with pytest.raises(Exception):  # noqa: B017 (SchemaError, with its reason)
            (BY_TYPE.get(body["type"] if isinstance(body, dict) else body[1]) or Ready).decode(
                msgpack.packb(body)
            )


# ---- examples/listen.py against a router-mode run ------------------------------------------------
def _wait_for_line(proc: subprocess.Popen, log: Path, text: str, timeout: float = 60.0) -> None:
    """Readiness: wait until `text` appears in the process's log (or it exits)."""
    import time

    t_end = time.monotonic() + timeout
    while text not in log.read_text():
        assert proc.poll() is None, f"exited before '{text}': {log.read_text()[-2000:]}"
        assert time.monotonic() < t_end, f"no '{text}' within {timeout} s: {log.read_text()}"
        time.sleep(0.05)


def _as_listened(msg) -> dict:
    """coop's decoded message as examples/listen.py prints it (--json)."""
    out = {"type": msg.TYPE}
    for f in dataclasses.fields(msg):
        value = getattr(msg, f.name)
        if isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, bytes):
            value = base64.b64encode(value).decode()
        out[f.name] = value
    return out


@pytest.mark.slow
def test_listen_decodes_every_message_of_a_router_mode_ring4_run(tmp_path, validator):
    """A router, examples/listen.py and this test's own Zenoh subscriber (both ready before the
    run starts), then the server and ring4's agents as Zenoh clients of the router (case 2,
    0.3 s). listen.py decodes every message it saw (none undecodable), each equal to coop's
    decoding of the same payload; every payload validates against the schema with the
    documented sizes; each agent's sensing, command and estimate count is the step count."""
    import zenoh

    seconds, steps = 0.3, 300
    port = free_port_block(1, *PORTS)
    endpoint = f"tcp/127.0.0.1:{port}"
    run = f"listen{os.getpid()}"
    procs: list[subprocess.Popen] = []

    def start(argv: list[str], name: str, stdout=None) -> subprocess.Popen:
        log = tmp_path / f"{name}.log"
        proc = subprocess.Popen(
            argv,
            stdout=stdout or log.open("w"),
            stderr=log.open("w") if stdout else subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=ROOT,
            process_group=0,
        )
        procs.append(proc)
        return proc

    cli = [sys.executable, "-m", "cli"]
    inbox: queue.Queue = queue.Queue()
    session = None
    # `coop router --listen ENDPOINT`, once it listens (coop.run.routers), killed on leaving
    with plain_router(True, run, int(port)) as router:
        assert router.child is not None and router.args[-1] == endpoint
        router_log = router.child.log

        def logs() -> str:
            files = [router_log, *tmp_path.glob("*.log")]
            return "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in files)

        try:
            out = (tmp_path / "listen.jsonl").open("w")
            listen = start(
                [sys.executable, str(LISTEN), "--connect", endpoint, "--run", run, "--json"]
                + ["--finals", "4"],
                "listen",
                stdout=out,
            )
            config = zenoh.Config()
            config.insert_json5("mode", '"client"')
            config.insert_json5("connect/endpoints", json.dumps([endpoint]))
            config.insert_json5("scouting/multicast/enabled", "false")
            session = zenoh.open(config)
            subs = [
                session.declare_subscriber(
                    key, lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))
                )
                for key in (f"coop/{run}/**", f"coop/{run}/@/**")
            ]
            _wait_for_line(listen, tmp_path / "listen.log", "listening on")
            common = ["case2", "--run", run, "--connect", endpoint, "--seconds", str(seconds)]
            server = start([*cli, "server", *common, "--no-record", "--json"], "server")
            for i in (1, 2, 3, 4):
                start([*cli, "agent", "--id", str(i), *common], f"agent{i}")
            assert listen.wait(timeout=600) == 0, logs()
            assert server.wait(timeout=120) == 0, logs()
            captured: list[tuple[str, bytes]] = []
            finals = 0
            while finals < 4:  # this subscriber has every Final too (they came last)
                key, payload = inbox.get(timeout=60)
                captured.append((key, payload))
                finals += key.endswith("/final")
            for sub in subs:
                sub.undeclare()
        finally:
            if session is not None:
                session.close()
            for proc in procs:
                kill_group(proc)
    lines = [json.loads(line) for line in (tmp_path / "listen.jsonl").read_text().splitlines()]
    summary = lines[-1]["summary"]
    heard = lines[:-1]
    assert summary["undecodable"] == 0 and summary["messages"] == len(heard) > 0, summary

    scenario = build_scenario(ScenarioOptions(scenario="case2", topology=str(RING4)))
    dims = _dims(scenario)
    ours: dict[str, list] = defaultdict(list)
    for key, payload in captured:
        ours[key].append(_as_listened(_check_payload(validator, key, payload, dims)))
    theirs: dict[str, list] = defaultdict(list)
    for msg in heard:
        theirs[msg.pop("key")].append(msg)
    assert summary["per_key"] == {k: len(v) for k, v in sorted(theirs.items())}
    for key, msgs in theirs.items():  # the same messages, in the same order, value for value
        assert msgs == ours[key][: len(msgs)], key
    types = Counter(m["type"] for msgs in theirs.values() for m in msgs)
    assert set(types) == set(BY_TYPE)  # every type: the control is the server's finish
    for i in (1, 2, 3, 4):
        assert len(theirs[keys.sensing_key(run, i)]) == steps
        on_step_key = Counter(m["type"] for m in theirs[keys.step_key(run, i)])
        assert on_step_key["command"] == steps and on_step_key["estimate"] >= 1  # the priors
        assert all(m["step"] == -1 for m in theirs[keys.step_key(run, i)] if m["type"] != "command")
        assert [m["step"] for m in theirs[keys.final_key(run, i)]] == [steps - 1]
        assert theirs[keys.ready_key(run, i)][0]["step"] == -1
    assert {m["command"] for m in theirs[keys.control_key(run)]} == {"finish"}
