# CPU build of the fusionloc binary (server, trainer, simulator, fleet simulator).
#   docker build -f docker/Dockerfile -t fusionloc:cpu .
# The build step is the same command CI runs: `cargo build --release --locked`.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin fusionloc

FROM debian:bookworm-slim
RUN useradd --system --create-home --home-dir /var/lib/fusionloc fusionloc
COPY --from=build /src/target/release/fusionloc /usr/local/bin/fusionloc
USER fusionloc
WORKDIR /var/lib/fusionloc
VOLUME ["/var/lib/fusionloc/registry"]
# 7447: Zenoh (robots), 8080: admin API. The admin API binds 0.0.0.0 here, so it
# needs a token: docker run -e FUSIONLOC_ADMIN_TOKEN=... (it refuses to start without one).
EXPOSE 7447 8080
ENTRYPOINT ["fusionloc"]
CMD ["serve", "--zenoh-listen", "tcp/0.0.0.0:7447", "--admin-listen", "0.0.0.0:8080", "--registry", "/var/lib/fusionloc/registry"]
