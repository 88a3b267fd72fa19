"""The container deployment (docker/): the compose demo run for real under podman, and the
compose files checked without a container engine.

The slow podman test builds the image from docker/Dockerfile, starts docker/compose.yaml's
router, server and ring4 agents with podman-compose (COOP_SECONDS=2), polls every service's
healthcheck with `podman healthcheck run` (podman-compose 1.0.3 runs none without systemd),
waits for the server with `podman wait`, and checks that the server's JSON line has the
state_hash of `coop simulate case2 --seconds 2` run in the same image, and that nothing is left
after `down`. docker/podman-setup.sh (idempotent) installs podman and builds the stand-in base
image where no registry is reachable; the test skips, with the reason, only where podman
cannot start a container.

Every compose file is also validated against the compose-spec JSON schema that check-jsonschema
vendors; its cross-references (depends_on, volumes, build files) and its agent services are
checked against topologies/ring4.yaml. Where podman cannot run the demo, a slow test runs the
compose services' own command lines and environments as local processes on loopback (the
router's host name and port are the only things replaced) and checks that the run gives `coop
simulate`'s state_hash.
"""

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest
import yaml

from coop.run.children import process_alive
from coop.scenario.topology import load_topology

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
COMPOSE_FILES = sorted(DOCKER.glob("compose*.yaml"))
MAIN_COMPOSE = DOCKER / "compose.yaml"
ROUTER_IN_COMPOSE = "tcp/router:7447"
ROUTER_LISTEN_IN_COMPOSE = "tcp/0.0.0.0:7447"
_VAR = re.compile(r"\$\{(\w+)(?::-([^}]*))?\}")


def _load(path: Path) -> dict:
    return yaml.safe_load(path.read_text())  # resolves the x-coop anchors and << merges


def _interpolate(value, env: dict[str, str]):
    """Compose's ${VAR} / ${VAR:-default} interpolation (the subset these files use)."""
    if isinstance(value, str):
        return _VAR.sub(lambda m: env.get(m.group(1)) or (m.group(2) or ""), value)
    if isinstance(value, list):
        return [_interpolate(v, env) for v in value]
    if isinstance(value, dict):
        return {k: _interpolate(v, env) for k, v in value.items()}
    return value


def _agent_services(compose: dict) -> dict[str, dict]:
    return {
        name: svc
        for name, svc in compose["services"].items()
        if svc.get("command", [None])[0] == "agent"
    }


def test_there_is_a_compose_file():
    assert MAIN_COMPOSE in COMPOSE_FILES


@pytest.mark.parametrize("path", COMPOSE_FILES, ids=lambda p: p.name)
def test_compose_file_is_valid_against_the_compose_spec(path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "check_jsonschema",
            "--builtin-schema",
            "vendor.compose-spec",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize("path", COMPOSE_FILES, ids=lambda p: p.name)
def test_compose_references_exist(path):
    compose = _load(path)
    services = compose["services"]
    volumes = set(compose.get("volumes") or {})
    for name, svc in services.items():
        deps = svc.get("depends_on") or []
        for dep in deps:  # a list or a mapping of service -> condition
            assert dep in services, f"{name} depends on unknown service '{dep}'"
            if isinstance(deps, dict) and deps[dep].get("condition") == "service_healthy":
                assert "healthcheck" in services[dep], f"{name} waits for {dep}'s health"
        for mount in svc.get("volumes") or []:
            source = mount.split(":")[0] if isinstance(mount, str) else mount["source"]
            if not source.startswith((".", "/", "~")):  # a named volume, not a bind mount
                assert source in volumes, f"{name} mounts undeclared volume '{source}'"
        build = svc.get("build")
        if build:
            context = (path.parent / build["context"]).resolve()
            assert (context / build.get("dockerfile", "Dockerfile")).is_file(), name
        health = svc.get("healthcheck")
        if health:
            assert health["test"][:3] == ["CMD", "coop", "health"], name


def test_agent_services_are_the_topology_s_robots():
    compose = _load(MAIN_COMPOSE)
    agents = _agent_services(compose)
    topologies = {svc["environment"]["COOP_TOPOLOGY"] for svc in agents.values()}
    assert len(topologies) == 1, "every agent must use the same topology"
    topology = load_topology(ROOT / topologies.pop())
    ids = sorted(int(svc["environment"]["COOP_AGENT_ID"]) for svc in agents.values())
    assert ids == sorted(topology.ids)
    server = compose["services"]["server"]
    assert (
        server["environment"]["COOP_TOPOLOGY"] == agents["agent1"]["environment"]["COOP_TOPOLOGY"]
    )
    for name, svc in [("server", server), *agents.items()]:
        cmd = svc["command"]
        scenario = cmd[1]
        assert scenario == "case2", name
        connect = (
            cmd[cmd.index("--connect") + 1]
            if "--connect" in cmd
            else svc["environment"]["COOP_CONNECT"]
        )
        assert connect == ROUTER_IN_COMPOSE, name
        assert "runs" in " ".join(server.get("volumes", []))


def test_sweep_profile_references_the_robustness_experiment():
    services = _load(MAIN_COMPOSE)["services"]
    sweeps = [s for s in services.values() if s.get("command", [None])[0] == "sweep"]
    assert len(sweeps) == 1 and sweeps[0]["profiles"] == ["sweep"]
    assert sweeps[0]["command"][1] == "experiments/robustness_case2.yaml"


# ---- the compose demo under podman ---------------------------------------------------------------
PODMAN_SETUP = DOCKER / "podman-setup.sh"
BASE_IMAGE = "docker.io/library/python:3.11-slim"  # docker/Dockerfile's FROM
DEMO_SECONDS = 2  # [s] simulated
# What docker/Dockerfile.dockerignore keeps out of the build context (and so out of /app).
IGNORED_IN_IMAGE = (".git", ".pytest_cache", ".ruff_cache", ".mypy_cache", ".hypothesis")


def _run(argv: list[str], timeout: float = 600, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        argv, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL, **kwargs
    )


def _tail(proc: subprocess.CompletedProcess, chars: int = 3000) -> str:
    return f"{proc.args}: exit {proc.returncode}\n{proc.stdout[-chars:]}\n{proc.stderr[-chars:]}"


@cache
def _podman_problem() -> str | None:
    """Why podman cannot run the demo here (None: it can). As root, docker/podman-setup.sh
    first makes sure of podman, its configuration and the base image (~0.1 s when they are
    there; ~1.5 min to debootstrap the base image the first time)."""
    if shutil.which("podman") is None or shutil.which("podman-compose") is None:
        return "podman or podman-compose is not installed (`bash docker/podman-setup.sh` as root)"
    if os.geteuid() == 0:
        setup = _run(["bash", str(PODMAN_SETUP)], timeout=1200)
        if setup.returncode != 0:
            return f"docker/podman-setup.sh failed: {setup.stderr[-1500:]}"
    probe = _run(["podman", "run", "--rm", BASE_IMAGE, "true"], timeout=300)
    if probe.returncode != 0:
        return f"podman cannot start a container from {BASE_IMAGE}: {probe.stderr[-1500:]}"
    return None


def _project_dependencies() -> list[str]:
    import tomllib

    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]


def _container(project: str, service: str) -> str:
    """The container podman-compose made for `service` (by its labels, not its naming)."""
    names = _run(
        [
            "podman",
            *("ps", "-a", "--format", "{{.Names}}"),
            *("--filter", f"label=io.podman.compose.project={project}"),
            *("--filter", f"label=com.docker.compose.service={service}"),
        ]
    ).stdout.split()
    assert len(names) == 1, f"{service}: containers {names}"
    return names[0]


def _container_logs(names: list[str]) -> str:
    out = []
    for name in names:
        logs = _run(["podman", "logs", name], timeout=60)
        out.append(f"--- {name} ---\n{logs.stdout[-2000:]}{logs.stderr[-2000:]}")
    return "\n".join(out)


def _poll_healthy(name: str, logs: callable, attempts: int = 60) -> int:
    """Run the container's own healthcheck until it passes (no sleeps: each attempt is a `coop
    health` inside the container, which waits up to its own timeout); fail if the container
    stops first. Returns the number of attempts it took."""
    for attempt in range(1, attempts + 1):
        check = _run(["podman", "healthcheck", "run", name], timeout=120)
        if check.returncode == 0:
            return attempt
        state = _run(["podman", "inspect", "--format", "{{.State.Status}}", name]).stdout.strip()
        assert state == "running", f"{name} is {state} before it was healthy\n" + logs()
    pytest.fail(f"{name} never healthy: {_tail(check)}\n" + logs())


def _project_leftovers(project: str, volumes_before: set[str]) -> dict[str, list[str]]:
    label = f"label=io.podman.compose.project={project}"
    return {
        "containers": _run(["podman", "ps", "-a", "-q", "--filter", label]).stdout.split(),
        "volumes": sorted(
            set(_run(["podman", "volume", "ls", "-q"]).stdout.split()) - volumes_before
        ),
        "networks": [
            n
            for n in _run(["podman", "network", "ls", "--format", "{{.Name}}"]).stdout.split()
            if n.startswith(f"{project}_")
        ],
    }


def _build_image(path: Path, service: str) -> str:
    """The image of `service` in compose file `path`, built as compose would (the same file, tag
    and context) with podman itself: podman-compose 1.0.3 exits 0 when a build fails. The image
    it replaces, now untagged (~1.7 GB), is removed."""
    svc = _load(path)["services"][service]
    image, build = svc["image"], svc["build"]
    context = (path.parent / build["context"]).resolve()
    before = _run(["podman", "image", "inspect", "--format", "{{.Id}}", image]).stdout.strip()
    built = _run(
        ["podman", "build", "-f", str(context / build["dockerfile"]), "-t", image, str(context)],
        timeout=1800,
    )
    assert built.returncode == 0, _tail(built)
    after = _run(["podman", "image", "inspect", "--format", "{{.Id}}", image]).stdout.strip()
    if before and before != after:
        _run(["podman", "rmi", before])  # refused, harmlessly, while a container uses it
    return image


def _volume(project: str, name: str) -> Path:
    """Where the compose project's volume `name` is on this machine."""
    inspect = ["podman", "volume", "inspect", "--format", "{{.Mountpoint}}", f"{project}_{name}"]
    return Path(_run(inspect).stdout.strip())


def _output(beside: subprocess.Popen) -> str:
    """The stdout of a `podman run` started beside a compose project, which must exit 0."""
    out, err = beside.communicate(timeout=900)
    assert beside.returncode == 0, err[-3000:]
    return out


def _stop(beside: subprocess.Popen, name: str) -> None:
    """A `podman run --name NAME` started beside a compose project, removed if it still runs."""
    if beside.poll() is None:
        _run(["podman", "rm", "-f", name])
        beside.kill()
        beside.wait()


def _down(
    podman_compose: list[str], project: str, volumes_before: set[str]
) -> tuple[subprocess.CompletedProcess, dict[str, list[str]]]:
    """`down -v` of the project, and what it left: podman-compose 1.0.3's `down` removes the
    containers and volumes but not the project's network (docker compose's does), which is
    removed here, after it was listed."""
    down = _run([*podman_compose, "down", "-v"])
    left = _project_leftovers(project, volumes_before)
    for network in left["networks"]:
        _run(["podman", "network", "rm", "-f", network])
    return down, left


def _check_nothing_left(
    down: tuple[subprocess.CompletedProcess, dict[str, list[str]]],
    project: str,
    volumes_before: set[str],
) -> None:
    """`down` (_down's result) ended well and left no container or volume, at most the
    project's network, and then nothing."""
    done, left = down
    assert done.returncode == 0, _tail(done)
    assert left["containers"] == [] and left["volumes"] == [], left
    assert left["networks"] in ([], [f"{project}_default"]), left
    assert _project_leftovers(project, volumes_before)["networks"] == []


@pytest.mark.slow
def test_the_compose_demo_runs_under_podman_with_the_in_process_state_hash():
    """Build the image, run the compose demo (router, server, ring4's agents; 2 s simulated),
    pass every healthcheck, and get the state_hash of `coop simulate case2 --seconds 2` in the
    same image; `down` leaves no container, volume or network of the project."""
    problem = _podman_problem()
    if problem:
        pytest.skip(problem)
    compose = _load(MAIN_COMPOSE)
    image = _build_image(MAIN_COMPOSE, "server")
    listing = _run(
        [
            *("podman", "run", "--rm", "--entrypoint", "python", image, "-c"),
            "import json, os; numba = os.environ.get('NUMBA_CACHE_DIR', '/nonexistent'); "
            "print(json.dumps([sorted(os.listdir('/app')), os.listdir('/app/runs'), "
            "[d for d, _, _ in os.walk('/app') if d.endswith('__pycache__')], "
            "[f for _, _, fs in os.walk(numba) for f in fs if f.endswith('.nbi')]]))",
        ]
    )
    assert listing.returncode == 0, _tail(listing)
    app, runs, caches, numba_index = json.loads(listing.stdout)
    assert not set(IGNORED_IN_IMAGE) & set(app), app  # docker/Dockerfile.dockerignore
    assert runs == [] and caches == [], (runs, caches)
    if any(d.startswith("numba") for d in _project_dependencies()):
        # the controller's kernels were compiled at build, where the containers find them
        assert numba_index, "no numba cache in the image (NUMBA_CACHE_DIR)"

    project = f"cooptest{os.getpid()}"
    env = {**os.environ, "COOP_SECONDS": str(DEMO_SECONDS), "COOP_RUN": project}
    podman_compose = ["podman-compose", "-p", project, "-f", str(MAIN_COMPOSE)]
    agents = sorted(_agent_services(compose))
    volumes_before = set(_run(["podman", "volume", "ls", "-q"]).stdout.split())
    names: list[str] = []

    def logs() -> str:
        return _container_logs(names)

    # The in-process run in the same image, beside the demo's start-up (podman-compose sleeps
    # 1 s after each container it starts; the healthchecks mostly wait): ~15 s saved.
    simulate = subprocess.Popen(
        [
            *("podman", "run", "--rm", "--name", f"{project}_simulate", image),
            *("simulate", "case2", "--seconds", str(DEMO_SECONDS), "--json", "--no-record"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
    )
    try:
        # Everything but the last agent first: the run cannot start without it, so every
        # healthcheck can pass while the others wait (podman-compose ignores depends_on's
        # conditions and starts the services at once; `profiles` too: name them).
        first = ["router", "server", *agents[:-1]]
        up = _run([*podman_compose, "up", "-d", "--no-build", *first], env=env)
        assert up.returncode == 0, _tail(up)
        names += [_container(project, s) for s in first]
        for name in names:
            _poll_healthy(name, logs)
        up = _run([*podman_compose, "up", "-d", "--no-build", agents[-1]], env=env)
        names.append(_container(project, agents[-1]))
        _poll_healthy(names[-1], logs)
        server = _container(project, "server")
        waited = _run(["podman", "wait", server], timeout=600)
        assert waited.stdout.strip() == "0", _tail(waited) + logs()
        for name in names[2:]:
            assert _run(["podman", "wait", name]).stdout.strip() == "0", logs()
        out = _run(["podman", "logs", server]).stdout  # the container's stdout only
        distributed = json.loads(out.strip().splitlines()[-1])
        recorded = [
            json.loads(p.read_text())
            for p in _volume(project, "runs").glob("*-case2-server/summary.json")
        ]
        sim_out = _output(simulate)
    finally:
        _stop(simulate, f"{project}_simulate")
        down = _down(podman_compose, project, volumes_before)
    _check_nothing_left(down, project, volumes_before)

    inprocess = json.loads(sim_out)
    assert distributed["steps"] == inprocess["steps"] == DEMO_SECONDS * 1000
    assert distributed["state_hash"] == inprocess["state_hash"]
    assert distributed.get("backend") == inprocess.get("backend")
    assert [r["state_hash"] for r in recorded] == [inprocess["state_hash"]]  # in the runs volume


# ---- the compose command lines, run as local processes ------------------------------------------
def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _argv_env(svc: dict, env: dict[str, str], router: str) -> tuple[list[str], dict[str, str]]:
    """A compose service's command line and environment for a local process: the CLI entry
    point for the image's ENTRYPOINT `coop`, the local router for the router host."""
    swap = {ROUTER_IN_COMPOSE: router, ROUTER_LISTEN_IN_COMPOSE: router}
    argv = [swap.get(a, a) for a in _interpolate(svc["command"], env)]
    child_env = dict(os.environ)
    for key, value in _interpolate(svc.get("environment") or {}, env).items():
        child_env[key] = swap.get(str(value), str(value))
    return [sys.executable, "-m", "cli", *argv], child_env


def _healthcheck(svc: dict, env: dict[str, str], router: str) -> subprocess.CompletedProcess:
    argv, child_env = _argv_env(
        {"command": svc["healthcheck"]["test"][2:], "environment": svc.get("environment")},
        env,
        router,
    )
    if "--connect" in argv:
        argv[argv.index("--connect") + 1] = router
    return subprocess.run(argv, env=child_env, capture_output=True, text=True, timeout=60)


def _wait_healthy(
    svc: dict,
    env: dict[str, str],
    router: str,
    proc: subprocess.Popen,
    logs: callable,
    attempts: int = 30,
) -> None:
    """Run the service's healthcheck as compose would, until it passes (or the process dies)."""
    for _ in range(attempts):
        check = _healthcheck(svc, env, router)  # each attempt waits up to its --timeout
        if check.returncode == 0:
            return
        assert proc.poll() is None, "process died before it was healthy\n" + logs()
    pytest.fail(f"never healthy: {check.stderr}\n" + logs())


@pytest.mark.slow
def test_compose_command_lines_run_through_a_router_on_loopback(tmp_path):
    """router, server and ring4's four agents with exactly the compose commands and
    environments (COOP_SECONDS=1): every process is a Zenoh client of the router, the
    healthchecks pass while the run waits to start, and the run ends with `coop simulate
    case2 --seconds 1`'s state_hash and its run directory in runs/. Where podman can run the
    compose demo itself (the test above), this one is redundant and skips."""
    if _podman_problem() is None:
        pytest.skip("podman ran these command lines in their containers (the test above)")
    compose = _load(MAIN_COMPOSE)
    services = compose["services"]
    router = f"tcp/127.0.0.1:{_free_port()}"
    env = {"COOP_SECONDS": "1", "COOP_RUN": f"composetest{os.getpid()}"}
    (tmp_path / "topologies").symlink_to(ROOT / "topologies")  # the image's WORKDIR /app
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str) -> subprocess.Popen:
        argv, child_env = _argv_env(services[name], env, router)
        child_env["PYTHONPATH"] = str(ROOT)
        log = (tmp_path / f"{name}.log").open("w")
        procs[name] = subprocess.Popen(
            argv,
            env=child_env,
            cwd=tmp_path,
            start_new_session=True,
            stdin=subprocess.DEVNULL,
            stderr=log,
            stdout=subprocess.PIPE if name == "server" else log,
            text=True,
        )
        return procs[name]

    def logs() -> str:
        return "\n".join(
            f"--- {n} ---\n{(tmp_path / f'{n}.log').read_text()[-3000:]}" for n in procs
        )

    agents = sorted(_agent_services(compose))
    try:
        _wait_healthy(services["router"], env, router, start("router"), logs)
        for name in agents[:-1]:  # these wait for the server: their tokens must be visible
            _wait_healthy(services[name], env, router, start(name), logs)
        _wait_healthy(services["server"], env, router, start("server"), logs)
        missing = subprocess.run(
            [
                sys.executable,
                "-m",
                "cli",
                "health",
                "--connect",
                router,
                "--run",
                env["COOP_RUN"],
                "--id",
                "99",
                "--timeout",
                "1",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert missing.returncode == 1 and "no liveliness token" in missing.stderr
        start(agents[-1])
        out, _ = procs["server"].communicate(timeout=600)
        assert procs["server"].returncode == 0, logs()
        distributed = json.loads(out.strip().splitlines()[-1])
        for name in agents:
            assert procs[name].wait(timeout=30) == 0, logs()
    finally:
        for proc in procs.values():
            for sig in (signal.SIGTERM, signal.SIGKILL):
                if proc.poll() is None:
                    os.killpg(proc.pid, sig)
                    try:
                        proc.wait(5)
                    except subprocess.TimeoutExpired:
                        pass
    assert not any(process_alive(p.pid) for p in procs.values()), "a process outlived the test"
    simulate = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli",
            "simulate",
            "case2",
            "--seconds",
            "1",
            "--json",
            "--no-record",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert simulate.returncode == 0, simulate.stderr
    inprocess = json.loads(simulate.stdout)
    assert distributed["steps"] == inprocess["steps"] == 1000
    assert distributed["state_hash"] == inprocess["state_hash"]
    run_dirs = list((tmp_path / "runs").glob("*-case2-server"))
    assert len(run_dirs) == 1 and (run_dirs[0] / "summary.json").is_file(), logs()


# ---- the CLI pieces the containers rely on -------------------------------------------------------
def test_a_process_that_only_connects_is_a_zenoh_client():
    """A router does not forward between peers attached to it, so `--connect ROUTER` alone
    must make a client; with --listen too it stays a peer; the loopback layout is unchanged."""
    from coop.wire.zenoh_transport import server_settings, settings_from_options

    router = ["tcp/r:7447"]
    assert settings_from_options(server_settings(), router, None, None).mode == "client"
    both = settings_from_options(server_settings(), router, ["tcp/0.0.0.0:7448"], None)
    assert both.mode == "peer"
    assert settings_from_options(server_settings(), router, None, None, "peer").mode == "peer"
    assert settings_from_options(server_settings(7000), None, None, None) == server_settings(7000)


def test_agent_options_come_from_the_environment():
    from typer.testing import CliRunner

    import cli

    result = CliRunner().invoke(
        cli.app,
        ["agent", "case2"],
        env={"COOP_AGENT_ID": "9", "COOP_TOPOLOGY": str(ROOT / "topologies" / "line4.yaml")},
    )
    assert result.exit_code == 2
    assert "agent id 9 is not in topology 'line4'" in result.output


def test_health_fails_cleanly_without_a_router():
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli",
            "health",
            "--connect",
            f"tcp/127.0.0.1:{_free_port()}",
            "--timeout",
            "0.5",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert proc.returncode == 1
    assert proc.stderr.startswith("unhealthy: no Zenoh router at tcp/127.0.0.1:")
    assert len(proc.stderr.strip().splitlines()) == 1


# ---- the Dask cluster (docker/compose.cluster.yaml) ---------------------------------------------
CLUSTER_COMPOSE = DOCKER / "compose.cluster.yaml"
SCHEDULER_IN_COMPOSE = "tcp://scheduler:8786"
# A small map from the image's experiments: 2 delays x 3 losses x 1 seed of 0.3 s each.
CLUSTER_SWEEP = {
    "COOP_EXPERIMENT": "experiments/robustness_case2_uniform.yaml",
    "COOP_SECONDS": "0.3",
    "COOP_SEEDS": "[0]",
}
CLUSTER_POINTS = 6


def test_the_cluster_compose_sweeps_on_its_scheduler_s_workers():
    services = _load(CLUSTER_COMPOSE)["services"]
    workers = [s for s in services.values() if s["command"][0] == "worker"]
    assert services["scheduler"]["entrypoint"] == ["dask"] and len(workers) == 2
    for worker in workers:
        cmd = worker["command"]
        assert worker["entrypoint"] == ["dask"] and cmd[1] == SCHEDULER_IN_COMPOSE
        assert cmd[cmd.index("--nthreads") + 1] == "1"  # a point's processes beside no other
        assert "runs:/app/runs" in worker["volumes"]  # where --keep-records' directories go
    client = services["client"]["command"]
    assert client[0] == "sweep" and client[client.index("--dask") + 1] == SCHEDULER_IN_COMPOSE
    assert client[client.index("--out") + 1].startswith("runs/")


def _csv_rows(text: str) -> list[dict[str, str]]:
    """results.csv's rows, every column but the wall time."""
    import csv

    return [
        {k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(text.splitlines())
    ]


@pytest.mark.slow
def test_the_cluster_compose_sweeps_under_podman_with_the_pool_s_results():
    """Build the image, start the compose cluster's scheduler and two workers with
    podman-compose, wait (from inside the scheduler's container) until both workers have
    registered, run the client's `coop sweep --dask tcp://scheduler:8786` of 6 points: its
    results.csv in the `runs` volume equals, point by point, the pool's (`--jobs 2`) run of the
    same points in the same image; `down` leaves no container, volume or network of the
    project."""
    problem = _podman_problem()
    if problem:
        pytest.skip(problem)
    image = _build_image(CLUSTER_COMPOSE, "client")
    project = f"coopcluster{os.getpid()}"
    env = {**os.environ, **CLUSTER_SWEEP, "COOP_RUN": "cluster"}
    podman_compose = ["podman-compose", "-p", project, "-f", str(CLUSTER_COMPOSE)]
    volumes_before = set(_run(["podman", "volume", "ls", "-q"]).stdout.split())
    names: list[str] = []

    def logs() -> str:
        return _container_logs(names)

    sweep = [
        "sweep",
        CLUSTER_SWEEP["COOP_EXPERIMENT"],
        "--set",
        "seconds=0.3",
        "--set",
        "seeds=[0]",
    ]
    pool = subprocess.Popen(  # the pool's run in the image, beside the cluster's start-up
        [
            *("podman", "run", "--rm", "--name", f"{project}_pool", "--entrypoint", "sh", image),
            "-c",
            f"coop {shlex.join(sweep)} --jobs 2 --out /tmp/pool >&2 && cat /tmp/pool/results.csv",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
    )
    try:
        cluster = ["scheduler", "worker1", "worker2"]
        up = _run([*podman_compose, "up", "-d", "--no-build", *cluster], env=env)
        assert up.returncode == 0, _tail(up)
        names += [_container(project, s) for s in cluster]
        registered = _run(  # blocks until both workers are the scheduler's (no sleeps)
            [
                *("podman", "exec", names[0], "python", "-c"),
                "from distributed import Client; c = Client('tcp://127.0.0.1:8786', timeout=300);"
                " c.wait_for_workers(2, timeout=600); print(len(c.scheduler_info()['workers']))",
            ],
            timeout=900,
        )
        assert registered.stdout.strip() == "2", _tail(registered) + logs()
        up = _run([*podman_compose, "up", "-d", "--no-build", "client"], env=env)
        assert up.returncode == 0, _tail(up)
        names.append(_container(project, "client"))
        waited = _run(["podman", "wait", names[-1]], timeout=900)
        assert waited.stdout.strip() == "0", _tail(waited) + logs()
        client = _run(["podman", "logs", names[-1]])
        assert json.loads(client.stdout.strip().splitlines()[-1])["runs"] == CLUSTER_POINTS
        assert f"sweep: step {CLUSTER_POINTS}/{CLUSTER_POINTS}" in client.stderr, client.stderr
        on_cluster = _csv_rows((_volume(project, "runs") / "cluster" / "results.csv").read_text())
        pool_out = _output(pool)
    finally:
        _stop(pool, f"{project}_pool")
        down = _down(podman_compose, project, volumes_before)
    _check_nothing_left(down, project, volumes_before)

    assert len(on_cluster) == CLUSTER_POINTS and not any(r["error"] for r in on_cluster)
    assert on_cluster == _csv_rows(pool_out)
