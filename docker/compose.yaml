# A Zenoh router, the fleet server (with a persistent registry volume) and a
# simulated fleet, all on one compose network.
#   docker compose -f docker/compose.yaml up --build
# Then upload a model (see docs/API.md):
#   fusionloc models upload --server http://127.0.0.1:8080 --token "$FUSIONLOC_ADMIN_TOKEN" --site set01 --activate model.safetensors
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports: ["7447:7447"]

  server:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["serve", "--zenoh-connect", "tcp/router:7447", "--zenoh-listen", "tcp/0.0.0.0:7448",
              "--admin-listen", "0.0.0.0:8080", "--registry", "/var/lib/fusionloc/registry"]
    environment:
      # The admin API refuses a non-loopback address without a token.
      FUSIONLOC_ADMIN_TOKEN: ${FUSIONLOC_ADMIN_TOKEN:?set FUSIONLOC_ADMIN_TOKEN}
    volumes: ["registry:/var/lib/fusionloc/registry"]
    ports: ["8080:8080"]
    depends_on: [router]

  # One-shot: writes a small simulated set01 into the shared data volume.
  dataset:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["sim", "generate", "--site", "set01", "--stride", "10", "--out", "/data/set01"]
    volumes: ["data:/data"]

  fleet:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["robots", "--zenoh-connect", "tcp/router:7447", "--data", "/data/set01", "--site", "set01",
              "--count", "10", "--rate", "1.5", "--duration", "600"]
    volumes: ["data:/data"]
    depends_on:
      router: { condition: service_started }
      server: { condition: service_started }
      dataset: { condition: service_completed_successfully }

volumes:
  registry: {}
  data: {}
