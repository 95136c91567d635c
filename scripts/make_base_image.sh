#!/usr/bin/env bash
# The base image CI builds every image of its Docker stack from, where no image registry can be
# reached (python:3.11-slim, redis:7-alpine and postgres:17-alpine cannot be pulled): Debian
# bookworm made by debootstrap from the apt mirror this machine already uses, then `docker import`.
# It has python3 (3.11) and its venv module, and trusts what the host trusts: the host's CA bundle
# (and pip is told to use it), so pip inside a build reaches PyPI as pip on the host does.
#   scripts/make_base_image.sh [TAG]          (default handeye-ci/debian-bookworm)
# Does nothing when TAG exists. Needs root, debootstrap and a running dockerd. About 100 s.
set -euo pipefail

TAG="${1:-handeye-ci/debian-bookworm}"
if docker image inspect "$TAG" >/dev/null 2>&1; then
    echo "base image $TAG exists"
    exit 0
fi

# The mirror apt uses here (deb822 sources first, then a one-line sources.list): the only Debian
# mirror this machine is known to reach.
MIRROR="${DEBIAN_MIRROR:-}"
if [[ -z "$MIRROR" ]]; then
    MIRROR="$(awk '/^URIs:/ && $2 ~ /\/debian\/?$/ {print $2; exit}' /etc/apt/sources.list.d/*.sources 2>/dev/null || true)"
fi
if [[ -z "$MIRROR" ]]; then
    MIRROR="$(awk '$1 == "deb" && $2 ~ /\/debian\/?$/ {print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)"
fi
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
CA_BUNDLE="${CI_CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}"

ROOTFS="$(mktemp -d /var/tmp/handeye-rootfs.XXXXXX)"
LOG="$ROOTFS.log"
trap 'rm -rf "$ROOTFS" "$LOG"' EXIT

echo "debootstrap bookworm from $MIRROR into $ROOTFS"
# Retried once: a mirror hiccup on one of ~100 downloads should not fail CI.
for attempt in 1 2; do
    if debootstrap --variant=minbase --include=python3,python3-venv bookworm "$ROOTFS" "$MIRROR" \
        > "$LOG" 2>&1; then
        break
    fi
    tail -20 "$LOG" >&2
    [[ $attempt == 2 ]] && { echo "debootstrap failed twice" >&2; exit 1; }
    echo "debootstrap failed; trying again" >&2
    rm -rf "$ROOTFS" && mkdir -p "$ROOTFS"
done

# The host's trust store (it may hold a CA of this network's TLS proxy), and pip told to use it:
# a venv's pip otherwise trusts only the certifi bundle it vendors.
install -D -m 0644 "$CA_BUNDLE" "$ROOTFS/etc/ssl/certs/ca-certificates.crt"
printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' > "$ROOTFS/etc/pip.conf"
# The downloaded packages and indexes: 60 MB nobody needs in an image (builds run apt-get update).
rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/*

tar --numeric-owner -C "$ROOTFS" -c . \
    | docker import --change 'ENV LANG=C.UTF-8' --change 'CMD ["/bin/bash"]' - "$TAG" >/dev/null
echo "base image $TAG: $(docker image inspect -f '{{.Size}}' "$TAG" | awk '{printf "%d MB", $1 / 1e6}')"
