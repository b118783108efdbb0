# syntax=docker/dockerfile:1
# The polab worker: claims jobs from a server and trains them. Build from the repository root:
#   docker build -f docker/worker.Dockerfile --build-arg POLAB_VERSION=$(git rev-parse HEAD) .
#   docker build -f docker/worker.Dockerfile --target worker-gpu ...   (wgpu, Vulkan)
# Run: docker run -e POLAB_SERVER=http://server:8080 -e POLAB_TOKEN=... IMAGE

FROM lukemathwalker/cargo-chef:latest-rust-1.95-slim-bookworm AS chef
WORKDIR /src

FROM chef AS plan
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

# The CPU build: dependencies in their own layer, then the workspace.
FROM chef AS build
COPY --from=plan /src/recipe.json recipe.json
RUN cargo chef cook --release --locked --recipe-path recipe.json -p polab-cli
COPY . .
ARG POLAB_VERSION=unknown
ENV POLAB_VERSION=${POLAB_VERSION}
RUN cargo build --release --locked -p polab-cli && cp target/release/polab /usr/local/bin/polab

FROM chef AS build-gpu
COPY --from=plan /src/recipe.json recipe.json
RUN cargo chef cook --release --locked --recipe-path recipe.json -p polab-cli --features wgpu
COPY . .
ARG POLAB_VERSION=unknown
ENV POLAB_VERSION=${POLAB_VERSION}
RUN cargo build --release --locked -p polab-cli --features wgpu \
    && cp target/release/polab /usr/local/bin/polab

# What both workers share: Python with Gymnasium and MuJoCo for the bridged environments
# (POHalfCheetah-v0, gym:...), a non-root user, the work directory.
FROM debian:bookworm-slim AS runtime
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates python3 python3-venv \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/gym \
    && /opt/gym/bin/pip install --no-cache-dir "gymnasium[mujoco]>=1.0,<2" \
    && useradd --system --uid 10001 --home-dir /var/lib/polab --create-home polab
USER 10001
WORKDIR /var/lib/polab
# mimalloc keeps the pages it frees: a sequence layer's update frees and reallocates the same
# large buffers every step, and returning them made the kernel zero them again each time
# (docs/performance.md, "mimalloc's purging").
ENV POLAB_PYTHON=/opt/gym/bin/python \
    POLAB_WORK_DIR=/var/lib/polab/work \
    MUJOCO_GL=disable \
    MIMALLOC_PURGE_DELAY=-1
# SIGTERM: the worker checkpoints its jobs, hands them back to the queue and exits 0; give it
# the time to (docker stop -t, Kubernetes terminationGracePeriodSeconds).
STOPSIGNAL SIGTERM
ENTRYPOINT ["polab", "work"]

FROM runtime AS worker
COPY --from=build /usr/local/bin/polab /usr/local/bin/polab

FROM runtime AS worker-gpu
USER 0
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libvulkan1 mesa-vulkan-drivers \
    && rm -rf /var/lib/apt/lists/*
USER 10001
COPY --from=build-gpu /usr/local/bin/polab /usr/local/bin/polab
ENTRYPOINT ["polab", "work", "--backend", "gpu"]

# The default target: the CPU worker.
FROM worker
