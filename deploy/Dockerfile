# syntax=docker/dockerfile:1
# The vla-mesh image: the `vla-mesh` binary, which is also the mesh's zenohd (`vla-mesh zenohd`:
# a zenoh router in the same zenoh release as the mesh, without plugins).
# Build from the repository root:
#   docker build -f deploy/Dockerfile -t vla-mesh:latest .
# (deploy/compose.yaml does this itself.)

FROM rust:1.89-bookworm AS build
WORKDIR /src
# Only what the binary is built from: no target/, no tests, no local model folders.
COPY Cargo.toml Cargo.lock ./
# Build-time settings of zenoh (SO_LINGER 0 on its TCP links; see the file).
COPY .cargo .cargo
COPY protocol protocol
COPY services services
RUN cargo build --release --locked --bin vla-mesh

FROM debian:bookworm-slim
# curl: the compose health checks call /readyz with it.
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends curl ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --create-home --home-dir /var/lib/vla-mesh vla \
    && mkdir -p /models && chown vla /models
COPY --from=build /src/target/release/vla-mesh /usr/local/bin/vla-mesh
COPY deploy/zenoh /etc/vla-mesh/zenoh
USER vla
WORKDIR /var/lib/vla-mesh
# 7447: zenoh; 9400: /metrics, /healthz, /readyz (--metrics-listen).
EXPOSE 7447 9400
ENV RUST_LOG=info,zenoh=warn
CMD ["vla-mesh", "--help"]
