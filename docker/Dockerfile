# The coop image: the project installed with pip on python:3.11-slim. Every dependency is a
# wheel fetched at build time; a container needs no network but its own Zenoh links.
#
#   docker build -f docker/Dockerfile -t coop-manipulation .     (from the repository root)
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

WORKDIR /app
# Dependencies first (from pyproject.toml alone), so that editing the source does not
# refetch them.
COPY pyproject.toml README.md ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))\
['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt
COPY . .
RUN pip install --no-deps -e . \
    && useradd --uid 1000 --create-home coop \
    && mkdir -p /app/runs && chown coop:coop /app/runs
USER coop

# runs/ is where `coop server --record` and `coop sweep` write; compose mounts a volume here.
VOLUME ["/app/runs"]
EXPOSE 7447
ENTRYPOINT ["coop"]
CMD ["--help"]
