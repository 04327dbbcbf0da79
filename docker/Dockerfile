# The quadswarm image: `quadswarm airframe ...`, `quadswarm ground ...` (entrypoint quadswarm).
# Build context: the repository root (docker/compose.yaml builds it so):
#   docker build -f docker/Dockerfile -t quadswarm:latest .

# -- builder: wheels of the project and every dependency (gcc only here: pymavlink may
#    compile from its sdist), installed into a virtual environment the final stage copies
FROM python:3.11-slim AS builder
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md ./
COPY sitl/ sitl/
COPY ground/ ground/
COPY protocol/ protocol/
RUN pip wheel --no-cache-dir --wheel-dir /wheels . \
    && python -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir --no-index --find-links=/wheels quadswarm

# -- final: the same slim base, no compiler, the venv, a non-root user
FROM python:3.11-slim
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    NUMBA_CACHE_DIR=/home/quadswarm/.cache/numba \
    MPLCONFIGDIR=/home/quadswarm/.cache/matplotlib
RUN useradd --create-home --uid 1000 --user-group quadswarm
COPY --from=builder /opt/venv /opt/venv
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
ENTRYPOINT ["quadswarm"]
CMD ["--help"]
