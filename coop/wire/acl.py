"""Zenoh access control for one run: through the router, each process may publish only its own keys
and subscribe only to what the protocol gives it (coop/wire/keys.py, README "Access control").

The receivers' filter (agents.node, physics_server.node) drops an estimate whose sender is not
the owner of the key it came on, but it cannot tell a forger who publishes on neighbour j's key
with sender j and a plausible step from j itself. Authentication can: every process connects to
the router as a Zenoh client with its own user name and password (Zenoh's usrpwd authentication;
the router refuses a session without valid credentials), and the router's access-control list,
keyed by user name, lets a message through only if its user may send it (ingress) and its
receiver may get it (egress). Everything not allowed is denied.

The user names are `server`, `agent<i>` and `monitor` (liveliness queries only: `coop health`).
Passwords live in a Zenoh dictionary file (`user:password` lines), generated once per run.
Only traffic through the router is governed: the embedded peer-to-peer layout has no router.

The password path is the weaker one: usrpwd runs over plain TCP, so the password and every
message cross the network in clear, and a peer that listens accepts links the router never sees.
With TLS (`auth="tls"`, coop.wire.tls) the same grants key on the subject common name of each
process's certificate (`coop-server`, `coop-agent-<i>`, `coop-monitor`), which Zenoh's TLS
transport has verified against the run's CA on both ends of the link; every process is the
router's client and listens nowhere. No password exists in that mode.
"""

from __future__ import annotations

import json
import os
import re
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from coop.core.errors import ConfigError
from coop.wire import keys, tls
from coop.wire.messages import SERVER_ID

SERVER_USER = "server"
MONITOR_USER = "monitor"  # may only look at liveliness tokens (`coop health`)
PASSWORD_BYTES = 18  # of randomness per generated password (24 URL-safe characters)
AUTHS = ("usrpwd", "tls")  # what identifies a process to the router: a password, a certificate
_USER_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


class Topology(Protocol):
    """The communication graph the ACL is built from (coop.scenario.topology.Topology)."""

    @property
    def ids(self) -> tuple[int, ...]: ...

    def neighbours(self, agent_id: int) -> tuple[int, ...]: ...


def agent_user(agent_id: int) -> str:
    """The Zenoh user name of agent `agent_id`."""
    return f"agent{agent_id}"


@dataclass(frozen=True)
class Grant:
    """What one process may do through the router, as key expressions."""

    user: str
    process: str  # its name in coop.wire.tls: its certificate's common name
    publish: tuple[str, ...] = ()  # put on these
    subscribe: tuple[str, ...] = ()  # declare subscribers on these, and receive their puts
    tokens: tuple[str, ...] = ()  # declare liveliness tokens on these
    watch: tuple[str, ...] = ()  # subscribe to / query liveliness tokens matching these


def _agent_publishes(run: str, i: int) -> tuple[str, ...]:
    return (
        keys.step_key(run, i),
        keys.final_key(run, i),
        keys.ready_key(run, i),
        keys.fault_key(run, i),
    )


def grants(topology: Topology, run: str) -> tuple[Grant, ...]:
    """The server's grant, each agent's, and the monitor's, for `run` over `topology`."""
    ids = topology.ids
    server = Grant(
        user=SERVER_USER,
        process=tls.SERVER,
        publish=tuple(keys.sensing_key(run, i) for i in ids) + (keys.control_key(run),),
        subscribe=tuple(k for i in ids for k in _agent_publishes(run, i)),
        tokens=(keys.liveliness_key(run, SERVER_ID),),
        watch=(keys.liveliness_key(run, "*"),),
    )
    agents = tuple(
        Grant(
            user=agent_user(i),
            process=tls.agent_process(i),
            publish=_agent_publishes(run, i),
            subscribe=(keys.sensing_key(run, i),)
            + tuple(keys.step_key(run, j) for j in topology.neighbours(i))
            + (keys.control_key(run),),
            tokens=(keys.liveliness_key(run, i),),
            watch=(keys.liveliness_key(run, SERVER_ID),),
        )
        for i in ids
    )
    monitor = Grant(user=MONITOR_USER, process=tls.MONITOR, watch=(keys.liveliness_key(run, "*"),))
    return (server, *agents, monitor)


def users(topology: Topology) -> tuple[str, ...]:
    """Every user name the access-control list of `topology` knows."""
    return (SERVER_USER, *(agent_user(i) for i in topology.ids), MONITOR_USER)


def _rule(
    rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]
) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(key_exprs),
    }


def _rules(grant: Grant) -> list[dict[str, Any]]:
    """One grant as allow rules. A publisher must also see its subscribers' declarations
    (egress declare_subscriber), else it never matches and its client never sends."""
    u = grant.user
    rules = []
    if grant.publish:
        rules += [
            _rule(f"{u}:publish", "ingress", ["put"], grant.publish),
            _rule(f"{u}:publish-matching", "egress", ["declare_subscriber"], grant.publish),
        ]
    if grant.subscribe:
        rules += [
            _rule(f"{u}:subscribe", "ingress", ["declare_subscriber"], grant.subscribe),
            _rule(f"{u}:receive", "egress", ["put"], grant.subscribe),
        ]
    if grant.tokens:
        rules += [_rule(f"{u}:token", "ingress", ["liveliness_token"], grant.tokens)]
    if grant.watch:
        rules += [
            _rule(
                f"{u}:watch",
                "ingress",
                ["declare_liveliness_subscriber", "liveliness_query"],
                grant.watch,
            ),
            _rule(f"{u}:watch-receive", "egress", ["liveliness_token", "reply"], grant.watch),
        ]
    return rules


def _subject(grant: Grant, auth: str) -> dict[str, Any]:
    if auth == "tls":
        return {"id": grant.user, "cert_common_names": [tls.common_name(grant.process)]}
    return {"id": grant.user, "usernames": [grant.user]}


def access_control(topology: Topology, run: str, auth: str = "usrpwd") -> dict[str, Any]:
    """The `access_control` section of the router's Zenoh config: deny by default, one subject
    per process (its user name, or with `auth="tls"` its certificate's common name), one
    policy per subject."""
    if auth not in AUTHS:
        raise ConfigError(f"ACL authentication '{auth}' (valid: {', '.join(AUTHS)})")
    all_grants = grants(topology, run)
    rules = [rule for g in all_grants for rule in _rules(g)]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [_subject(g, auth) for g in all_grants],
        "policies": [
            {"id": g.user, "subjects": [g.user], "rules": [r["id"] for r in _rules(g)]}
            for g in all_grants
        ],
    }


def router_config(
    topology: Topology, run: str, credentials_file: str | Path, listen: Sequence[str]
) -> dict[str, Any]:
    """A whole Zenoh router config (for `coop router`, or `zenohd -c`): the listen endpoints,
    no scouting, usrpwd authentication against `credentials_file`, the access control."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "auth": {"usrpwd": {"dictionary_file": str(Path(credentials_file).resolve())}}
        },
        "access_control": access_control(topology, run),
    }


def tls_router_config(
    topology: Topology, run: str, files: tls.TlsFiles, listen: Sequence[str]
) -> dict[str, Any]:
    """A whole Zenoh router config with TLS (`coop router --tls DIR --acl-from`, or `zenohd
    -c`): TLS-only listen endpoints, mutual authentication with the router's `files`, no
    scouting, the access control keyed on certificate common names."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(tls.tls_endpoints(listen))},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": files.link()},
        "access_control": access_control(topology, run, auth="tls"),
    }


def common_names(topology: Topology) -> tuple[str, ...]:
    """Every certificate common name the TLS access-control list of `topology` knows."""
    names = (tls.SERVER, *(tls.agent_process(i) for i in topology.ids), tls.MONITOR)
    return tuple(tls.common_name(name) for name in names)


def router_entries(
    topology: Topology, run: str, credentials_file: str | Path
) -> tuple[tuple[str, str], ...]:
    """What router_config adds to a router's config, as (config path, JSON value) entries for
    coop.wire.zenoh_transport.ZenohSettings.extra."""
    config = router_config(topology, run, credentials_file, ())
    return (
        (
            "transport/auth/usrpwd/dictionary_file",
            json.dumps(config["transport"]["auth"]["usrpwd"]["dictionary_file"]),
        ),
        ("access_control", json.dumps(config["access_control"])),
    )


# ---- credentials ----------------------------------------------------------------------------
def new_credentials(names: Sequence[str]) -> dict[str, str]:
    """A fresh random password for each user name (secrets, not a seeded generator: these are
    secrets, not part of a run's math)."""
    return {name: secrets.token_urlsafe(PASSWORD_BYTES) for name in names}


def write_credentials(path: str | Path, credentials: dict[str, str]) -> None:
    """Write a Zenoh usrpwd dictionary file (`user:password` lines), readable by its owner
    only."""
    for name, password in credentials.items():
        if not _USER_RE.match(name) or ":" in password or "\n" in password or not password:
            raise ConfigError(
                f"credentials: user '{name}' or its password is not usable in a "
                "Zenoh dictionary file (letters, digits, '_.-'; no ':')"
            )
    text = "".join(f"{name}:{password}\n" for name, password in credentials.items())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def read_credentials(path: str | Path, required: Sequence[str] = ()) -> dict[str, str]:
    """Read a Zenoh usrpwd dictionary file; ConfigError naming the line or the missing users."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise ConfigError(f"credentials file '{path}': {exc.strerror}") from None
    found: dict[str, str] = {}
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        name, sep, password = line.partition(":")
        if not sep or not name or not password:
            raise ConfigError(f"credentials file '{path}', line {n}: expected 'user:password'")
        found[name] = password
    missing = [name for name in required if name not in found]
    if missing:
        raise ConfigError(
            f"credentials file '{path}' has no password for "
            f"{', '.join(missing)} (users of this topology: {', '.join(required)})"
        )
    return found


def ensure_credentials(path: str | Path, topology: Topology) -> tuple[dict[str, str], bool]:
    """The credentials in `path` (checked to cover every user of `topology`), or new ones
    written there if the file does not exist; and whether they are new."""
    if Path(path).exists():
        return read_credentials(path, users(topology)), False
    credentials = new_credentials(users(topology))
    write_credentials(path, credentials)
    return credentials, True
