# The coop image: the project installed with pip on python:3.11-slim. Every dependency is a
# wheel fetched at build time; a container needs no network but its own Zenoh links.
#
#   docker build -f docker/Dockerfile -t coop-manipulation .     (from the repository root)
#   podman build -f docker/Dockerfile -t coop-manipulation .     (docker/podman-setup.sh first
#                                                                 where no registry is reachable)
#
# The build context is the repository root; docker/Dockerfile.dockerignore (read by BuildKit and
# by podman 4) keeps runs/, .git and the caches out of it.
#
# The source stays in /app and is installed editable, because the scenarios find
# topologies/ next to the package (coop.scenario.scenarios.TOPOLOGY_DIR); relative paths in the
# compose files (topologies/ring4.yaml, experiments/...) are relative to /app.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl

# Pinocchio's extension links the GNU OpenMP runtime, which the slim image does not have.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# Dependencies first (from pyproject.toml alone), so that editing the source or README does
# not refetch them (~1 min): the project's and its `cluster` extra's (Dask, for
# docker/compose.cluster.yaml's scheduler and workers and `coop sweep --dask`).
COPY pyproject.toml ./
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project'];\
print('\n'.join(p['dependencies'] + p['optional-dependencies']['cluster']))" \
    > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt
COPY . .
RUN pip install --no-deps -e . \
    && useradd --uid 1000 --create-home coop \
    && mkdir -p /app/runs && chown coop:coop /app/runs
USER coop
# The controller's numba kernels (agents/compiled.py, cache=True) are compiled here, once, into
# a cache the containers' user can read (the source tree is root's): without it every agent
# container would compile them at start. The short closed-loop run is also a smoke test: every
# compiled extension loads (Pinocchio's needs libgomp1) and the default backend runs.
ENV NUMBA_CACHE_DIR=/home/coop/.cache/numba
RUN coop simulate case2 --seconds 0.01 --no-record --json > /dev/null

# runs/ is where `coop server --record` and `coop sweep` write; compose mounts its named volume
# `runs` here. No VOLUME: it would give every other container an anonymous volume, which
# `podman-compose down -v` (1.0.3) leaves behind.
EXPOSE 7447
ENTRYPOINT ["coop"]
CMD ["--help"]
