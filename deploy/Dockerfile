# syntax=docker/dockerfile:1.7
# matmap runtime image (CPU, onnxruntime). Build from the repository root:
#   docker build -f deploy/Dockerfile -t matmap:0.1.0 .
# The GPU variant is deploy/Dockerfile.gpu. deploy/README.md explains the layout.
#
# tests/deploy/test_image_install.py replays this file's builder-stage COPY/RUN steps and the
# runtime stage's ENV/ENTRYPOINT/HEALTHCHECK in a fresh virtual environment (no Docker engine
# in CI), so keep install steps as plain COPY and RUN lines under the paths used here.

# ---------------------------------------------------------------------------------------------
# builder: the pinned runtime dependency set + matmap itself, in a venv at its final path.
FROM python:3.11-slim-bookworm AS builder
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
COPY deploy/requirements-runtime.txt deploy/requirements-runtime.txt
COPY deploy/pip_check.py deploy/pip_check.py
RUN python -m venv /opt/matmap/venv
# --no-deps: the lock is the whole closure (deploy/pip_check.py below proves it: pip check, with
# open3d's unused viewer packages left out on purpose); wheels only, no builds.
RUN --mount=type=cache,target=/root/.cache/pip \
    /opt/matmap/venv/bin/pip install --no-deps --only-binary=:all: -r deploy/requirements-runtime.txt
COPY pyproject.toml README.md ./
COPY client client
COPY service service
COPY mapper mapper
COPY export export
COPY devkit devkit
# setuptools comes pinned from the lock, so the build needs no isolation download.
# matmap-client (client/: matmap, matmap.v1, matmap.client) first: the server depends on it.
RUN /opt/matmap/venv/bin/pip install --no-deps --no-build-isolation ./client
RUN /opt/matmap/venv/bin/pip install --no-deps --no-build-isolation .
RUN /opt/matmap/venv/bin/python deploy/pip_check.py
# The mapper's numba kernels, compiled once here into the venv (mapper/kernel_cache.py): a new
# container copies them into its empty /tmp at start and is SERVING in seconds instead of after a
# 36-52 s compile. NUMBA_CPU_NAME=generic (here and at run time): valid on any x86-64 host.
RUN NUMBA_CPU_NAME=generic /opt/matmap/venv/bin/python -m matmap.mapper.build_kernel_cache /opt/matmap/venv/numba-cache

# ---------------------------------------------------------------------------------------------
# runtime: slim Python + the shared libraries the wheels load: open3d links libusb, libudev,
# the GL/EGL loaders and X11 client libraries (tests/deploy checks every wheel with ldd);
# libgomp1 (OpenMP, ~0.3 MB) is linked by no locked wheel today, kept for OpenMP builds.
FROM python:3.11-slim-bookworm AS runtime
# apt pins: the versions python:3.11-slim-bookworm's Debian 12 archive carries (apt-cache policy on
# bookworm + bookworm-updates + bookworm-security; deploy/README.md says how to re-pin).
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libusb-1.0-0=2:1.0.26-1 libudev1=252.39-1~deb12u2 libgomp1=12.2.0-14+deb12u1 \
        libgl1=1.6.0-1 libegl1=1.6.0-1 libx11-6=2:1.8.4-2+deb12u2 \
    && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10001 matmap \
    && useradd --system --uid 10001 --gid 10001 --no-create-home \
        --home-dir /nonexistent --shell /usr/sbin/nologin matmap
COPY --from=builder /opt/matmap/venv /opt/matmap/venv
COPY deploy/models/default /opt/matmap/models/default
COPY deploy/healthcheck.py /opt/matmap/healthcheck.py
RUN mkdir -p /var/lib/matmap/snapshots \
    && chown 10001:10001 /var/lib/matmap/snapshots

# Everything the process writes goes to the snapshot volume or /tmp (an emptyDir/tmpfs when the
# root filesystem is read-only); byte-code is precompiled by pip, caches point at /tmp (numba's too: the kernels
# built into the venv above are copied there at start, MATMAP_NUMBA_CACHE_SEED).
# A container's loopback is unreachable from outside, so the image listens on all interfaces and
# says so explicitly (MATMAP_ALLOW_INSECURE_REMOTE=1: the server logs 'insecure remote access'
# while no MATMAP_AUTH_TOKENS / mTLS is configured; docs/security.md).
ENV PATH=/opt/matmap/venv/bin:${PATH} \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    HOME=/tmp \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/tmp/numba \
    NUMBA_CPU_NAME=generic \
    MATMAP_NUMBA_CACHE_SEED=/opt/matmap/venv/numba-cache \
    MATMAP_HOST=0.0.0.0 \
    MATMAP_PORT=50051 \
    MATMAP_METRICS_HOST=0.0.0.0 \
    MATMAP_METRICS_PORT=9100 \
    MATMAP_ALLOW_INSECURE_REMOTE=1 \
    MATMAP_MODEL_DIR=/opt/matmap/models/default \
    MATMAP_SNAPSHOT_DIR=/var/lib/matmap/snapshots \
    MATMAP_LOG_JSON=1
VOLUME ["/var/lib/matmap/snapshots"]
WORKDIR /var/lib/matmap
USER 10001:10001
EXPOSE 50051 9100
# start-period covers model load + warm-up (NOT_SERVING until then).
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "/opt/matmap/healthcheck.py"]
# Kubernetes and compose send SIGTERM: the server drains and snapshots sessions.
STOPSIGNAL SIGTERM
ENTRYPOINT ["matmap", "serve"]
