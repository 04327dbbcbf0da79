# The quadswarm image: `quadswarm airframe ...`, `quadswarm ground ...` (entrypoint quadswarm).
# Build context: the repository root (docker/compose.yaml builds it so):
#   docker build -f docker/Dockerfile -t quadswarm:latest .
# Without a registry or an index reachable from the build (docs/deployment.md):
#   docker/make-offline-image.sh
# which makes BASE_IMAGE=quadswarm-base:bookworm from Debian's packages, the wheels in
# docker/wheels/ on the host, and builds with --build-arg WHEELS=host.
#
# BASE_IMAGE: any Debian-like image with python3 (3.11) and its venv module.
# WHEELS=index (default): wheels built here from PyPI (gcc only in the builder: pymavlink may
#   compile from its sdist); WHEELS=host: install only from docker/wheels/ (no index).
ARG BASE_IMAGE=python:3.11-slim

# -- builder: a virtual environment with every dependency, and the project's wheel. The
#    dependencies' layers come first, so a changed project reuses them from the cache.
FROM ${BASE_IMAGE} AS builder
ARG WHEELS=index
# the classic builder keeps this stage as an untagged image: make-offline-image.sh removes it
LABEL quadswarm.stage=builder
WORKDIR /src
# docker/wheels/{deps,project}/ hold only a README unless the host built wheels there
COPY docker/wheels/deps/ /wheels/deps/
RUN set -e; \
    if [ "$WHEELS" = host ]; then \
        python3 -m venv /opt/venv; \
        /opt/venv/bin/pip install --no-cache-dir --no-index /wheels/deps/*.whl; \
    fi
COPY pyproject.toml README.md ./
COPY sitl/ sitl/
COPY ground/ ground/
COPY protocol/ protocol/
COPY docker/wheels/project/ /wheels/project/
RUN set -e; \
    if [ "$WHEELS" = index ]; then \
        apt-get update; \
        apt-get install -y --no-install-recommends gcc libc6-dev; \
        rm -rf /var/lib/apt/lists/*; \
        pip wheel --no-cache-dir --wheel-dir /wheels/deps .; \
        mv /wheels/deps/quadswarm-*.whl /wheels/project/; \
        python3 -m venv /opt/venv; \
        /opt/venv/bin/pip install --no-cache-dir --no-index /wheels/deps/*.whl; \
    elif [ "$WHEELS" != host ]; then \
        echo "WHEELS must be index or host, not '$WHEELS'" >&2; exit 2; \
    fi; \
    ls /wheels/project/quadswarm-*.whl

# -- final: the same base, no compiler, the venv, a non-root user
FROM ${BASE_IMAGE}
LABEL quadswarm.stage=final
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    NUMBA_CACHE_DIR=/home/quadswarm/.cache/numba \
    MPLCONFIGDIR=/home/quadswarm/.cache/matplotlib
RUN useradd --create-home --uid 1000 --user-group quadswarm
COPY --from=builder /opt/venv /opt/venv
COPY --from=builder /wheels/project/ /tmp/project/
RUN /opt/venv/bin/pip install --no-cache-dir --no-index --no-deps /tmp/project/*.whl \
    && rm -rf /tmp/project
# Bare scenario names (`--scenario paper`) resolve in ./scenarios/ first (ground/scenario.py);
# the installed package has no repository next to it, so the working directory carries them.
# compose mounts the host's scenarios at /scenarios and passes the full path instead.
WORKDIR /opt/quadswarm
COPY scenarios/ scenarios/
COPY docker/zenoh-router.json5 docker/zenoh-router.json5
# /out exists and belongs to the user, so a fresh named volume mounted there is writable
RUN mkdir -p /out /home/quadswarm/.cache/numba /home/quadswarm/.cache/matplotlib \
    && chown -R quadswarm:quadswarm /out /home/quadswarm/.cache
USER quadswarm
# WARM=1 (default): fly a short one-aircraft lockstep run once, so the numba kernels every
# airframe and ground process needs are compiled into NUMBA_CACHE_DIR in the image (valid on
# machines with this CPU; elsewhere they recompile at start, ~30 s of CPU per process)
ARG WARM=1
RUN if [ "$WARM" = 1 ]; then \
        quadswarm run --scenario hover --duration 0.2 --signing off --zenoh-auth off \
            --spin-us 0 --out /tmp/warm >/tmp/warm.log 2>&1 \
        || { cat /tmp/warm.log /tmp/warm/logs/* >&2; exit 1; }; \
        rm -rf /tmp/warm /tmp/warm.log; \
    fi
ENTRYPOINT ["quadswarm"]
CMD ["--help"]
