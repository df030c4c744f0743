# gpcd daemon image: the release binary (weights and the default config compiled in) on
# Debian slim, run as an unprivileged user.
#
#   docker build -t gpcd --build-arg GPCD_GIT_SHA=$(git rev-parse --short HEAD) .
#   docker run --rm -p 127.0.0.1:7448:7448 -p 127.0.0.1:9464:9464 gpcd
#   docker exec <container> gpcd daemon --query-stats
#
# The container listens for zenoh on 0.0.0.0:7448 and serves /metrics, /healthz and
# /readyz on 0.0.0.0:9464 (GPCD_ZENOH_LISTEN, GPCD_PROMETHEUS below); publish those ports
# on loopback, or give the daemon an ACL first (config/zenoh-acl.json5, README). Any other
# setting: mount a config over /etc/gpcd/daemon.toml, or pass --set / GPCD_DAEMON_SET.
# Shared memory with zenoh processes outside the container needs `--ipc=host`; without it
# frames go over TCP.

# The toolchain the project is built and tested with (rust-version in Cargo.toml is the
# minimum).
ARG RUST_VERSION=1.95
ARG DEBIAN=bookworm

FROM rust:${RUST_VERSION}-slim-${DEBIAN} AS build
WORKDIR /src
COPY . .
# Shown by gpcd_build_info and in the JSON stats (`unknown` when not given).
ARG GPCD_GIT_SHA=unknown
ENV GPCD_GIT_SHA=${GPCD_GIT_SHA}
# The dependencies' source comes from Cargo.lock as committed (--locked). Debug line tables
# (the release profile keeps them for backtraces) are left out: 141 MB -> 32 MB.
RUN CARGO_PROFILE_RELEASE_STRIP=debuginfo cargo build --release --locked --bin gpcd \
    && install -D -m 755 target/release/gpcd /out/gpcd \
    && rm -rf target

FROM debian:${DEBIAN}-slim
RUN groupadd --system --gid 10001 gpcd \
    && useradd --system --uid 10001 --gid gpcd --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin gpcd
COPY --from=build /out/gpcd /usr/local/bin/gpcd
COPY config/daemon.toml /etc/gpcd/daemon.toml
ENV GPCD_DAEMON_CONFIG=/etc/gpcd/daemon.toml \
    GPCD_ZENOH_LISTEN=tcp/0.0.0.0:7448 \
    GPCD_PROMETHEUS=0.0.0.0:9464
USER gpcd:gpcd
WORKDIR /tmp
# zenoh (TCP), then /metrics, /healthz, /readyz (HTTP).
EXPOSE 7448 9464
# /readyz answers 200 once the session, every subscriber and worker are up and every
# worker is alive; bash's /dev/tcp keeps curl out of the image.
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/9464 && printf 'GET /readyz HTTP/1.0\\r\\n\\r\\n' >&3 && head -n 1 <&3 | grep -q ' 200 '"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/gpcd"]
# Info logs for the daemon only (`docker exec … gpcd daemon --query-stats` stays quiet);
# add "--log-format", "json" for a log collector.
CMD ["--log", "info", "daemon"]
