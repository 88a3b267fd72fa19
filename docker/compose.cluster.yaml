# A Dask cluster on one machine for `coop sweep --dask`: a scheduler, two workers (one process of
# one thread each, under a nanny) and a client, the `coop sweep` of the robustness map with every
# point a task on the cluster. From the repository root, the cluster first, then the sweep:
#
#   docker compose -f docker/compose.cluster.yaml up -d scheduler worker1 worker2
#   docker compose -f docker/compose.cluster.yaml run --rm client   # again: resumes the sweep
#   docker compose -f docker/compose.cluster.yaml down              # add -v to drop the results
#
# The client writes the sweep (results.csv, journal.jsonl, figures) into the `runs` volume, as
# runs/${COOP_RUN:-cluster}/; the workers mount it at the same path, so that --keep-records,
# whose run directories the workers write, works too. COOP_EXPERIMENT, COOP_SECONDS and
# COOP_SEEDS (defaults: the map's own file, time and seeds) choose what is swept.
# tests/coop/test_docker.py runs this cluster under podman (podman-compose 1.0.3: give -p and name
# the services) and compares its results with the pool's run of the same points in the image.
name: coop-cluster

x-coop: &coop
  image: coop-manipulation:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true
  restart: "no"
  volumes:
    - runs:/app/runs

x-worker: &worker
  <<: *coop
  entrypoint: ["dask"]
  environment:
    DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED: "False"  # its sampling slows a point down
  depends_on:
    - scheduler

services:
  scheduler:
    <<: *coop
    entrypoint: ["dask"]
    command: ["scheduler", "--port", "8786", "--no-dashboard"]
    volumes: []

  worker1:
    <<: *worker
    command: ["worker", "tcp://scheduler:8786", "--name", "worker1", "--nworkers", "1",
              "--nthreads", "1", "--no-dashboard"]

  worker2:
    <<: *worker
    command: ["worker", "tcp://scheduler:8786", "--name", "worker2", "--nworkers", "1",
              "--nthreads", "1", "--no-dashboard"]

  client:
    <<: *coop
    command: ["sweep", "${COOP_EXPERIMENT:-experiments/robustness_case2.yaml}",
              "--set", "seconds=${COOP_SECONDS:-20}", "--set", "seeds=${COOP_SEEDS:-[0, 1, 2]}",
              "--dask", "tcp://scheduler:8786", "--out", "runs/${COOP_RUN:-cluster}", "--json"]
    depends_on:
      - scheduler
      - worker1
      - worker2

volumes:
  runs:
