# syntax=docker/dockerfile:1
#
# Tandem image: both binaries (`tandem`, the coordinator; `tandem-worker`),
# no ENTRYPOINT, so compose / Kubernetes / `docker run IMAGE tandem ...`
# choose the command.
#
#   docker build -f deploy/Dockerfile -t tandem .        # from the repo root
#
# The build context is the repo root. BuildKit (the default builder) reads
# the ignore file next to this one, deploy/Dockerfile.dockerignore, which
# keeps target/, .git/ and local stores out of the context; the legacy
# builder ignores it (and cannot run this file: it needs cache mounts).

FROM rust:1-bookworm AS builder
WORKDIR /src
COPY . .
# protox compiles the .proto in-process: no protoc. TLS is rustls/ring: no
# OpenSSL. The cache mounts keep the registry and target/ between builds;
# target/ is a cache mount, so copy the binaries out in the same step.
RUN --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/usr/local/cargo/git,sharing=locked \
    --mount=type=cache,target=/src/target,sharing=locked \
    cargo build --release --locked -p tandem-cli -p tandem-worker \
 && install -D -m 0755 -t /out target/release/tandem target/release/tandem-worker

FROM debian:bookworm-slim AS runtime
# ca-certificates: TLS to S3 and to a TLS coordinator. Unpinned on purpose:
# a bookworm point release replaces the old version in the archive.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 tandem \
 && useradd --system --uid 10001 --gid tandem --home-dir /var/lib/tandem \
      --create-home --shell /usr/sbin/nologin tandem
COPY --from=builder /out/tandem /out/tandem-worker /usr/local/bin/
# Numeric user, so Kubernetes `runAsNonRoot` can verify it without /etc/passwd.
USER 10001:10001
WORKDIR /var/lib/tandem
ENV RUST_BACKTRACE=1
EXPOSE 7070
CMD ["tandem", "--help"]
