# Case 2 on ring4 as six containers: a Zenoh router, the physics server and one controller per
# robot of topologies/ring4.yaml, every process a Zenoh client of the router. From the
# repository root:
#
#   docker compose -f docker/compose.yaml up -d --build
#   docker compose -f docker/compose.yaml wait server     # exits with the server's code
#   docker compose -f docker/compose.yaml logs server     # the summary (one JSON line)
#   docker compose -f docker/compose.yaml down
#
# COOP_RUN (default compose) names the run, COOP_SECONDS (default 20) its simulated time.
# The server records into the `runs` volume (runs/<UTC time>-case2-server/). The robustness
# sweep is the `sweep` profile: docker compose -f docker/compose.yaml --profile sweep run --rm
# sweep. With podman-compose 1.0.3, which ignores `profiles`, `name:` and depends_on's
# conditions: podman-compose -p coop -f docker/compose.yaml up -d router server agent1 agent2
# agent3 agent4 (README, "With podman"). tests/coop/test_docker.py runs this demo under podman
# (COOP_SECONDS=2: the in-process state_hash, every healthcheck, nothing left after down) and
# validates this file against the compose spec.
name: coop

x-coop: &coop
  image: coop-manipulation:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true
  restart: "no"
  environment: &coop-env
    COOP_RUN: ${COOP_RUN:-compose}
    COOP_SECONDS: ${COOP_SECONDS:-20}
    COOP_TOPOLOGY: topologies/ring4.yaml
    COOP_CONNECT: tcp/router:7447
  depends_on:
    router:
      condition: service_healthy

x-healthcheck: &healthcheck
  interval: 5s
  timeout: 10s
  retries: 3
  start_period: 60s
  start_interval: 1s

services:
  router:
    image: coop-manipulation:latest
    build:
      context: ..
      dockerfile: docker/Dockerfile
    init: true
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "coop", "health", "--connect", "tcp/127.0.0.1:7447"]

  server:
    <<: *coop
    command: ["server", "case2", "--connect", "tcp/router:7447", "--record", "--json"]
    volumes:
      - runs:/app/runs
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "coop", "health", "--id", "0"]

  agent1:
    <<: *coop
    command: ["agent", "case2"]
    environment:
      <<: *coop-env
      COOP_AGENT_ID: "1"
    healthcheck: &agent-health
      <<: *healthcheck
      test: ["CMD", "coop", "health"]  # COOP_AGENT_ID, COOP_RUN, COOP_CONNECT: its own token

  agent2:
    <<: *coop
    command: ["agent", "case2"]
    environment:
      <<: *coop-env
      COOP_AGENT_ID: "2"
    healthcheck: *agent-health

  agent3:
    <<: *coop
    command: ["agent", "case2"]
    environment:
      <<: *coop-env
      COOP_AGENT_ID: "3"
    healthcheck: *agent-health

  agent4:
    <<: *coop
    command: ["agent", "case2"]
    environment:
      <<: *coop-env
      COOP_AGENT_ID: "4"
    healthcheck: *agent-health

  # The robustness sweep (`coop sweep`), only with --profile sweep; results land in runs/.
  sweep:
    image: coop-manipulation:latest
    build:
      context: ..
      dockerfile: docker/Dockerfile
    init: true
    profiles: ["sweep"]
    command: ["sweep", "experiments/robustness_case2.yaml"]
    volumes:
      - runs:/app/runs

volumes:
  runs:
