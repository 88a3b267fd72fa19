#!/usr/bin/env bash
# Podman for the compose demo on a Debian machine that reaches Debian's and PyPI's package
# servers but no image registry (the CI machines of this project). Idempotent: each step is
# skipped when its result is there already, so a warm machine spends ~1 s here.
#
#   sudo bash docker/podman-setup.sh            (tests/coop/test_docker.py and .ci/run call it)
#
# 1. apt-get install podman podman-compose runc debootstrap (~25 s), if one is missing;
# 2. /etc/containers/containers.conf.d/coop.conf: runc (crun refuses the cgroups of these
#    machines) and open-file / process limits a container can start with;
# 3. the base image: docker/Dockerfile starts FROM python:3.11-slim, which no registry here can
#    serve, so a stand-in is built from Debian bookworm (`debootstrap --variant=minbase`) with
#    python3 (3.11, as the slim image), pip, and `python` (python-is-python3), and tagged as
#    docker.io/library/python:3.11-slim (~2 min). Where a registry is reachable, skip this:
#    COOP_PULL_BASE=1 pulls the real image instead.
set -euo pipefail

BASE_IMAGE="docker.io/library/python:3.11-slim"
SUITE="bookworm"
MIRROR="${COOP_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
CONF_DIR="/etc/containers/containers.conf.d"
CONF_FILE="$CONF_DIR/coop.conf"

say() { printf 'podman-setup: %s\n' "$*" >&2; }

missing=()
for tool in podman podman-compose runc debootstrap; do
    command -v "$tool" >/dev/null 2>&1 || missing+=("$tool")
done
if ((${#missing[@]})); then
    say "installing ${missing[*]} (apt-get)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    # with podman's recommends: catatonit (compose's `init: true`), the network plugins
    apt-get install -y -qq podman podman-compose runc debootstrap >/dev/null
fi

conf='[containers]
default_ulimits = ["nofile=20000:20000", "nproc=32768:32768"]

[engine]
runtime = "runc"
'
if [[ ! -f "$CONF_FILE" ]] || [[ "$(cat "$CONF_FILE")"$'\n' != "$conf" ]]; then
    say "writing $CONF_FILE"
    mkdir -p "$CONF_DIR"
    printf '%s' "$conf" >"$CONF_FILE"
fi

if podman image exists "$BASE_IMAGE"; then
    exit 0
fi
if [[ "${COOP_PULL_BASE:-0}" == 1 ]]; then
    podman pull "$BASE_IMAGE"
    exit 0
fi

say "building the stand-in for $BASE_IMAGE (debootstrap $SUITE)"
root="$(mktemp -d /var/tmp/coop-base.XXXXXX)"
trap 'rm -rf "$root"' EXIT
debootstrap --variant=minbase --include=python3,python3-pip,python-is-python3,ca-certificates \
    "$SUITE" "$root" "$MIRROR" >"$root.log" 2>&1 || {
    tail -20 "$root.log" >&2
    exit 1
}
rm -f "$root.log"
# The real slim image installs Python outside the distribution, so pip may install into it:
# no PEP 668 marker.
rm -f "$root"/usr/lib/python3*/EXTERNALLY-MANAGED
# Certificate authorities this machine adds to Debian's (a TLS proxy in front of the package
# index, say): without them pip inside a build cannot reach the index.
if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
    cp /usr/local/share/ca-certificates/*.crt "$root/usr/local/share/ca-certificates/"
fi
chroot "$root" update-ca-certificates >/dev/null 2>&1
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar -C "$root" -c . | podman import --quiet \
    --change 'ENV LANG=C.UTF-8' \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["python3"]' \
    --message "stand-in for $BASE_IMAGE: debootstrap --variant=minbase $SUITE + python3" \
    - "$BASE_IMAGE" >/dev/null
say "tagged $BASE_IMAGE"
