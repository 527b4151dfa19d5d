# facefit: build the release binary, then run the service on a slim Debian base as an
# unprivileged user. The data directory (SQLite database, photos, results) is a volume.
#
#   docker build -t facefit .
#   docker run -p 8080:8080 -v facefit-data:/var/lib/facefit facefit
#   docker run --rm -v facefit-data:/var/lib/facefit facefit keys create --data /var/lib/facefit --tenant NAME
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY crates crates
COPY src src
COPY api api
COPY assets assets
COPY benches benches
RUN cargo build --release --locked --bin facefit

FROM debian:bookworm-slim
# ca-certificates: webhooks to https URLs verify the receiver's certificate.
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home /var/lib/facefit facefit \
    && mkdir -p /var/lib/facefit && chown facefit /var/lib/facefit
COPY --from=build /src/target/release/facefit /usr/local/bin/facefit
USER 10001
WORKDIR /var/lib/facefit
ENV FACEFIT_DATA=/var/lib/facefit \
    FACEFIT_LISTEN=0.0.0.0:8080
VOLUME /var/lib/facefit
EXPOSE 8080
HEALTHCHECK --interval=15s --timeout=5s --start-period=10s --retries=3 CMD ["facefit", "healthcheck"]
# SIGTERM (docker stop) lets running fits finish within shutdown_grace_s (30 s): give
# `docker stop --time 40` or stop_grace_period accordingly.
STOPSIGNAL SIGTERM
ENTRYPOINT ["facefit"]
CMD ["serve"]
