#!/usr/bin/env bash
# Build the quadswarm image where no container registry is reachable (docs/deployment.md).
#
#   docker/make-offline-image.sh [--base-only] [--wheels-only] [--tag IMAGE]
#
# 1. the base image (default quadswarm-base:bookworm) from Debian's packages:
#    `debootstrap --variant=minbase bookworm` with python3, python3-venv and passwd, then
#    `docker import`; kept in the engine and reused while it exists (delete it to rebuild);
# 2. the wheels of every dependency and of the project, built on the host with pip
#    (`pip wheel`: PyPI or pip's cache, or the wheels of the last build) into
#    docker/wheels/deps/ and docker/wheels/project/ (gitignored), with a Python of the
#    base's minor version (3.11: bookworm's);
# 3. `docker build -f docker/Dockerfile --build-arg BASE_IMAGE=<base> --build-arg WHEELS=host`
#    from the repository root: nothing in the build reaches an index or a registry. The
#    builder stage and the image are tagged too (quadswarm-cache:builder, :final): their
#    layers are the next build's cache (the dependencies; all of it for the same sources).
#
# Needs root (debootstrap), debootstrap, docker and a running engine. Environment:
#   QUADSWARM_BASE_IMAGE  base image tag            (default quadswarm-base:bookworm)
#   QUADSWARM_CACHE_IMAGE the builder stage's tag   (default quadswarm-cache:builder;
#                         the image's: the same repository, tag final)
#   QUADSWARM_MIRROR      Debian mirror             (default http://deb.debian.org/debian)
#   PYTHON                interpreter for pip wheel (default python3)
set -euo pipefail
cd "$(dirname "$0")/.."
BASE="${QUADSWARM_BASE_IMAGE:-quadswarm-base:bookworm}"
CACHE="${QUADSWARM_CACHE_IMAGE:-quadswarm-cache:builder}"
CACHE_FINAL="${CACHE%:*}:final"
MIRROR="${QUADSWARM_MIRROR:-http://deb.debian.org/debian}"
PY="${PYTHON:-python3}"
TAG="quadswarm:latest"
do_base=1 do_wheels=1 do_image=1
while [ $# -gt 0 ]; do
    case "$1" in
        --base-only) do_wheels=0 do_image=0 ;;
        --wheels-only) do_base=0 do_image=0 ;;
        --tag) TAG="$2"; shift ;;
        -h|--help) sed -n '2,23p' "$0"; exit 0 ;;
        *) echo "make-offline-image: unknown argument $1" >&2; exit 2 ;;
    esac
    shift
done
log() { echo "make-offline-image: $*" >&2; }

if [ "$do_base" = 1 ]; then
    if docker image inspect "$BASE" >/dev/null 2>&1; then
        log "base image $BASE exists (cached): kept"
    else
        command -v debootstrap >/dev/null || { log "debootstrap not installed (apt-get install debootstrap)"; exit 1; }
        root="$(mktemp -d /tmp/quadswarm-rootfs.XXXXXX)"
        trap 'rm -rf "$root"' EXIT
        t0=$(date +%s)
        log "debootstrap --variant=minbase bookworm into $root ($MIRROR)"
        debootstrap --variant=minbase --include=python3,python3-venv,passwd \
            bookworm "$root" "$MIRROR" >"$root.log" 2>&1 \
            || { tail -30 "$root.log" >&2; rm -f "$root.log"; exit 1; }
        rm -f "$root.log"
        rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
        tar -C "$root" -c . | docker import \
            --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
            --change 'CMD ["python3"]' - "$BASE" >/dev/null
        rm -rf "$root"
        trap - EXIT
        log "base image $BASE imported in $(( $(date +%s) - t0 )) s"
    fi
fi

if [ "$do_wheels" = 1 ]; then
    ver="$("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
    [ "$ver" = 3.11 ] || { log "$PY is Python $ver; the bookworm base has 3.11 (set PYTHON)"; exit 1; }
    t0=$(date +%s)
    W=docker/wheels
    mkdir -p "$W/deps" "$W/project"
    rm -f "$W"/project/*.whl
    # fixed timestamps: the same sources give the same wheel (docker's layer cache holds);
    # the dependencies' wheels from the last build when they still satisfy, else from PyPI
    export SOURCE_DATE_EPOCH=315532800
    # from a copy of what the image's build copies: setuptools' build/ in the checkout
    # would keep files deleted since
    src="$(mktemp -d /tmp/quadswarm-src.XXXXXX)"
    tar -c --exclude=__pycache__ --exclude='*.egg-info' --exclude='*.nbi' --exclude='*.nbc' \
        pyproject.toml README.md sitl ground protocol | tar -x -C "$src"
    "$PY" -m pip wheel --quiet --no-index --find-links "$W/deps" --wheel-dir "$W/deps" \
        "$src" >/dev/null 2>&1 \
        || "$PY" -m pip wheel --quiet --wheel-dir "$W/deps" "$src" >&2 \
        || { rm -rf "$src"; exit 1; }
    rm -rf "$src"
    mv "$W"/deps/quadswarm-*.whl "$W/project/"
    log "$(find "$W/deps" -name '*.whl' | wc -l) dependency wheels and $(cd "$W/project" && ls -- *.whl)" \
        "in $W in $(( $(date +%s) - t0 )) s"
fi

if [ "$do_image" = 1 ]; then
    t0=$(date +%s)
    blog="${TMPDIR:-/tmp}/quadswarm-build.$$"
    args=(-f docker/Dockerfile --build-arg BASE_IMAGE="$BASE" --build-arg WHEELS=host)
    # the classic builder (Debian's engine, a client without buildx); the builder stage is
    # tagged as well, so its layers (the dependencies) stay as the next build's cache
    for target in builder final; do
        if [ "$target" = builder ]; then t=(--target builder -t "$CACHE"); else t=(-t "$TAG"); fi
        DOCKER_BUILDKIT=0 docker build "${args[@]}" "${t[@]}" . >"$blog" 2>&1 \
            || { tail -40 "$blog" >&2; rm -f "$blog"; exit 1; }
    done
    rm -f "$blog"
    # the final image under a cache tag as well: removing $TAG then keeps its layers
    docker tag "$TAG" "$CACHE_FINAL"
    # earlier builds, untagged now
    docker image prune -f --filter label=quadswarm.stage >/dev/null || true
    log "image $TAG built from $BASE and docker/wheels in $(( $(date +%s) - t0 )) s" \
        "(cache: $BASE, $CACHE, $CACHE_FINAL)"
fi
