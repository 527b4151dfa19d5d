# facefit: build the release binary, then ship it on a slim Debian base.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY crates crates
COPY src src
COPY assets assets
COPY benches benches
RUN cargo build --release --locked --bin facefit

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home /var/lib/facefit facefit \
    && mkdir -p /var/lib/facefit && chown facefit /var/lib/facefit
COPY --from=build /src/target/release/facefit /usr/local/bin/facefit
USER facefit
WORKDIR /var/lib/facefit
ENTRYPOINT ["facefit"]
CMD ["--help"]
