#!/bin/bash
# Run liverreg under the other supported Debian release (bookworm <-> trixie) in a chroot.
#
#   tools/other-release.sh [RELEASE]              make test there (PYTEST_ARGS is passed on)
#   tools/other-release.sh [RELEASE] -- CMD...    run CMD in the repo there, venv activated:
#     tools/other-release.sh -- python -c 'import dolfinx; print(dolfinx.__version__)'
#     tools/other-release.sh -- python -m pytest tests -x -k mpi
#     tools/other-release.sh -- bash              (a shell)
#
# RELEASE defaults to trixie on a bookworm host and to bookworm on a trixie host.
# Needs root (debootstrap, mount, chroot). The rootfs (debootstrap minbase, then
# docker/packages.txt) is kept in $ROOTFS_CACHE/RELEASE, default
# /var/tmp/liverreg-rootfs/RELEASE, and reused; delete that dir to start afresh.
# The repo is bind-mounted at its own path, so the chroot sees the working tree as it
# is; its venv there is .venv-RELEASE. ../shared is bind-mounted read-only beside it.
set -euo pipefail

repo=$(cd "$(dirname "$0")/.." && pwd)
case $(. /etc/os-release && echo "$VERSION_CODENAME") in
    trixie) release=bookworm ;;
    *) release=trixie ;;
esac
if [ $# -gt 0 ] && [ "$1" != -- ]; then release=$1; shift; fi
if [ $# -gt 0 ] && [ "$1" = -- ]; then shift; fi
rootfs=${ROOTFS_CACHE:-/var/tmp/liverreg-rootfs}/$release
venv=.venv-$release

if [ "$(id -u)" -ne 0 ]; then
    echo "$0: needs root (debootstrap, mount, chroot)" >&2
    exit 1
fi

mkdir -p "$(dirname "$rootfs")"
exec 9>"$rootfs.lock"
flock 9  # the mounts below are shared by all users of this rootfs: one at a time

# Bootstrap into a side dir and rename it when done, so a half-made rootfs is never
# reused and the dir deleted on a retry never has anything mounted in it.
if [ ! -e "$rootfs/.bootstrapped" ]; then
    if [ -e "$rootfs" ]; then
        echo "$0: $rootfs is incomplete (no .bootstrapped): check nothing is mounted in it, delete it and retry" >&2
        exit 1
    fi
    if ! command -v debootstrap >/dev/null; then
        apt-get update
        DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends debootstrap
    fi
    rm -rf "$rootfs.partial"
    debootstrap --variant=minbase "$release" "$rootfs.partial" http://deb.debian.org/debian
    # A throwaway test system: skip dpkg's fsyncs (as Debian's docker images do).
    echo force-unsafe-io > "$rootfs.partial/etc/dpkg/dpkg.cfg.d/unsafe-io"
    touch "$rootfs.partial/.bootstrapped"
    mv "$rootfs.partial" "$rootfs"
fi

# For apt and pip inside: the host's name resolution.
cp -L /etc/resolv.conf "$rootfs/etc/resolv.conf"
[ -e "$rootfs/etc/hosts" ] || printf '127.0.0.1\tlocalhost\n::1\tlocalhost\n' > "$rootfs/etc/hosts"

mounts=()
unmount_all() {
    for m in "${mounts[@]}"; do
        # a process still exiting may hold it a moment; lazy detaches it from view anyway
        umount "$m" 2>/dev/null || { sleep 1; umount -l "$m"; }
    done
}
trap unmount_all EXIT
trap 'exit 130' INT TERM
# bind_mount SOURCE TARGET-INSIDE [mount options...]
bind_mount() {
    mkdir -p "$rootfs$2"
    mount --bind "${@:3}" "$1" "$rootfs$2"
    mounts=("$rootfs$2" "${mounts[@]}")
}
# Left over by a run that was killed (we hold the lock, so nobody uses them).
findmnt -rn -o TARGET | { grep "^$rootfs/" || true; } | sort -r | xargs -r -n1 umount -l

mount -t proc proc "$rootfs/proc"
mounts=("$rootfs/proc")
bind_mount /sys /sys -o ro
bind_mount /dev /dev          # MPI needs /dev/shm and /dev/pts as well
bind_mount /dev/pts /dev/pts
bind_mount /dev/shm /dev/shm
bind_mount "$repo" "$repo"
if [ -d "$repo/../shared" ]; then
    bind_mount "$repo/../shared" "$(dirname "$repo")/shared" -o ro
fi

# A clean environment: the host's PATH, pip settings etc. mean nothing in there.
env=(PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin HOME=/root
     LANG=C.UTF-8 TERM="${TERM:-dumb}" CI="${CI:-}" PYTEST_ARGS="${PYTEST_ARGS:-}"
     # MPI as root, on one machine, as the Makefile sets it
     OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
     OMPI_MCA_rmaps_base_oversubscribe=1 PRTE_MCA_rmaps_default_mapping_policy=:oversubscribe
     OMPI_MCA_btl_tcp_if_include=lo)
for v in http_proxy https_proxy no_proxy; do
    if [ -n "${!v:-}" ]; then env+=("$v=${!v}"); fi
done
in_chroot() {
    chroot "$rootfs" env -i "${env[@]}" bash -c 'cd "$0" && exec "$@"' "$repo" "$@"
}

in_chroot tools/install-packages.sh docker/packages.txt
in_chroot apt-get clean  # the downloaded .debs: half a GB
# pip in there trusts what the host trusts (e.g. the CA of a TLS-inspecting proxy).
if [ -f /etc/ssl/certs/ca-certificates.crt ]; then
    cp /etc/ssl/certs/ca-certificates.crt "$rootfs/etc/ssl/certs/ca-certificates.crt"
fi
if [ $# -eq 0 ]; then
    in_chroot make VENV="$venv" test
else
    in_chroot make VENV="$venv" venv
    in_chroot bash -c '. "$0/bin/activate" && exec "$@"' "$venv" "$@"
fi
