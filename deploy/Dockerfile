# syntax=docker/dockerfile:1
# The vla-mesh image: the `vla-mesh` binary and a zenohd of the same zenoh release.
# Build from the repository root:
#   docker build -f deploy/Dockerfile -t vla-mesh:latest .
# (deploy/compose.yaml does this itself.)

FROM rust:1.89-bookworm AS build
WORKDIR /src
# Only what the binary is built from: no target/, no tests, no local model folders.
COPY Cargo.toml Cargo.lock ./
COPY protocol protocol
COPY services services
RUN cargo build --release --locked --bin vla-mesh
# zenohd at exactly the zenoh version Cargo.lock resolved for the mesh, so hub, worker-host
# routers and mesh processes speak the same protocol release.
RUN zenoh_version="$(awk '$0 == "name = \"zenoh\"" { getline; gsub(/"/, "", $3); print $3 }' Cargo.lock)" \
    && test -n "$zenoh_version" \
    && cargo install --locked zenohd --version "$zenoh_version" --root /out

FROM debian:bookworm-slim
# curl: the compose health checks call /readyz with it.
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends curl ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --create-home --home-dir /var/lib/vla-mesh vla \
    && mkdir -p /models && chown vla /models
COPY --from=build /src/target/release/vla-mesh /usr/local/bin/vla-mesh
COPY --from=build /out/bin/zenohd /usr/local/bin/zenohd
COPY deploy/zenoh /etc/vla-mesh/zenoh
USER vla
WORKDIR /var/lib/vla-mesh
# 7447: zenoh; 9400: /metrics, /healthz, /readyz (--metrics-listen).
EXPOSE 7447 9400
ENV RUST_LOG=info,zenoh=warn
CMD ["vla-mesh", "--help"]
