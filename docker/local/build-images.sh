#!/bin/sh
# Builds the images of docker/compose.yaml with podman where no image registry is reachable:
# a Debian bookworm base made with debootstrap (python3 is 3.11 there), PostgreSQL and nginx from
# Debian's packages on it, and the project's image from docker/Dockerfile on the same base.
# Images that already exist are kept (remove them to rebuild); the project's image is rebuilt
# every time, podman's layer cache reusing what did not change.
#
#   sh docker/local/build-images.sh [WORK_DIR]      (WORK_DIR default var/deploy; run as root)
#
# Prints the project image's size and its build time, and writes them to WORK_DIR/image.txt.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
work=${1:-$root/var/deploy}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
rootfs_image=localhost/deci-rootfs:bookworm
base=${DECI_BASE_IMAGE:-localhost/deci-base:bookworm}
ca_bundle=${CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}  # the host's trust, for pip in the build
pg=${DECI_POSTGRES_IMAGE:-localhost/deci-postgres:bookworm}
nginx=${DECI_NGINX_IMAGE:-localhost/deci-nginx:bookworm}
image=${DECI_IMAGE:-localhost/deci:latest}
build="podman build --isolation chroot --format docker"  # docker format: it keeps HEALTHCHECK
mkdir -p "$work"

if ! podman image exists "$base"; then
    if ! podman image exists "$rootfs_image"; then
        rootfs="$work/rootfs-base"
        rm -rf "$rootfs"
        echo "debootstrap bookworm (python3, python3-venv) -> $rootfs_image"
        debootstrap --variant=minbase --include=python3,python3-venv bookworm "$rootfs" "$mirror" \
            > "$work/debootstrap.log" 2>&1 || { tail -n 20 "$work/debootstrap.log"; exit 1; }
        rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
        tar -C "$rootfs" -c . | podman import --change 'CMD ["/bin/bash"]' - "$rootfs_image"
        rm -rf "$rootfs"
    fi
    context="$work/base-context"
    mkdir -p "$context"
    cp "$ca_bundle" "$context/ca-certificates.crt"
    $build --build-arg ROOTFS_IMAGE="$rootfs_image" -f "$here/base.Containerfile" -t "$base" "$context"
fi
podman image exists "$pg" \
    || $build --build-arg BASE_IMAGE="$base" -f "$here/postgres.Containerfile" -t "$pg" "$here"
podman image exists "$nginx" \
    || $build --build-arg BASE_IMAGE="$base" -f "$here/nginx.Containerfile" -t "$nginx" "$here"

started=$(date +%s)
$build --build-arg BASE_IMAGE="$base" -f "$root/docker/Dockerfile" \
    --ignorefile "$root/docker/Dockerfile.dockerignore" -t "$image" "$root"
took=$(( $(date +%s) - started ))
size=$(podman image inspect --format '{{.Size}}' "$image")
echo "image $image: $(( size / 1000000 )) MB, built in ${took} s (base $base)" | tee "$work/image.txt"
