# syntax=docker/dockerfile:1
# The polab server: REST API, store and queue. Build from the repository root:
#   docker build -f docker/server.Dockerfile --build-arg POLAB_VERSION=$(git rev-parse HEAD) .

FROM lukemathwalker/cargo-chef:latest-rust-1.95-slim-bookworm AS chef
WORKDIR /src

# The dependency graph alone, so that the next stage's layer changes only with Cargo.lock.
FROM chef AS plan
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

FROM chef AS build
COPY --from=plan /src/recipe.json recipe.json
RUN cargo chef cook --release --locked --recipe-path recipe.json -p polab-cli
COPY . .
# The version every execution records: the git commit, baked in at build time.
ARG POLAB_VERSION=unknown
ENV POLAB_VERSION=${POLAB_VERSION}
RUN cargo build --release --locked -p polab-cli && cp target/release/polab /usr/local/bin/polab

FROM debian:bookworm-slim AS server
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/polab --create-home polab
COPY --from=build /usr/local/bin/polab /usr/local/bin/polab
USER 10001
WORKDIR /var/lib/polab
# SQLite under the data volume unless POLAB_DATABASE_URL names PostgreSQL.
ENV POLAB_DATABASE_URL=sqlite:///var/lib/polab/polab.db \
    POLAB_BIND=0.0.0.0:8080 \
    POLAB_SERVER=http://127.0.0.1:8080
VOLUME ["/var/lib/polab"]
EXPOSE 8080
HEALTHCHECK --interval=15s --timeout=5s --start-period=10s --retries=3 CMD ["polab", "health"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["polab"]
CMD ["serve"]
