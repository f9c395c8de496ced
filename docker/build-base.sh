#!/bin/sh
# A Python 3.11 base image from Debian's packages (bookworm), for machines that reach Debian's
# mirror but no container registry; then: docker build --build-arg BASE=interdiff-base:bookworm
#   sh docker/build-base.sh [TAG]          (as root: debootstrap needs it)
set -eu
TAG="${1:-interdiff-base:bookworm}"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
ROOTFS="$(mktemp -d)"
trap 'rm -rf "$ROOTFS"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
  bookworm "$ROOTFS" "$MIRROR" >/dev/null
rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/*
tar -C "$ROOTFS" -c . | docker import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["/bin/sh"]' - "$TAG" >/dev/null
echo "$TAG"
