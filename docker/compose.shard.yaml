# Three fleet servers sharding the sites of one shared registry, each site on
# two of them (docs/OPERATIONS.md, "Sharded servers with failover"), behind a
# Zenoh router, and a simulated fleet with the client retry policy.
#   FUSIONLOC_ADMIN_TOKEN=... docker compose -f docker/compose.shard.yaml up --build
# Upload through any server's admin API (8081, 8082 or 8083); every server sees it:
#   fusionloc models --server http://127.0.0.1:8081 --token "$FUSIONLOC_ADMIN_TOKEN" upload --site set01 --activate model.safetensors
# Kill one (docker compose -f docker/compose.shard.yaml kill -s SIGKILL server-2):
# its sites move to the other two and the fleet keeps getting poses.
x-server: &server
  build: { context: .., dockerfile: docker/Dockerfile }
  environment:
    # The admin API refuses a non-loopback address without a token.
    FUSIONLOC_ADMIN_TOKEN: ${FUSIONLOC_ADMIN_TOKEN:?set FUSIONLOC_ADMIN_TOKEN}
  # One registry folder shared by all servers (on several hosts: a shared
  # file system; see docs/OPERATIONS.md about concurrent uploads).
  volumes: ["registry:/var/lib/fusionloc/registry"]
  depends_on: [router]
  restart: unless-stopped

services:
  # Zenoh's router, embedded in fusionloc (eclipse/zenoh's zenohd works as well).
  router:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]

  server-1:
    <<: *server
    command: ["serve", "--shard", "--replicas", "2", "--server-id", "server-1",
              "--zenoh-connect", "tcp/router:7447", "--admin-listen", "0.0.0.0:8080",
              "--registry", "/var/lib/fusionloc/registry"]
    ports: ["8081:8080"]
  server-2:
    <<: *server
    command: ["serve", "--shard", "--replicas", "2", "--server-id", "server-2",
              "--zenoh-connect", "tcp/router:7447", "--admin-listen", "0.0.0.0:8080",
              "--registry", "/var/lib/fusionloc/registry"]
    ports: ["8082:8080"]
  server-3:
    <<: *server
    command: ["serve", "--shard", "--replicas", "2", "--server-id", "server-3",
              "--zenoh-connect", "tcp/router:7447", "--admin-listen", "0.0.0.0:8080",
              "--registry", "/var/lib/fusionloc/registry"]
    ports: ["8083:8080"]

  # One-shot: writes a small simulated set01 into the shared data volume.
  dataset:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["sim", "generate", "--site", "set01", "--stride", "10", "--out", "/data/set01"]
    volumes: ["data:/data"]

  fleet:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["robots", "--zenoh-connect", "tcp/router:7447", "--data", "/data/set01", "--site", "set01",
              "--count", "10", "--rate", "1.5", "--duration", "600", "--retry", "3"]
    volumes: ["data:/data"]
    depends_on:
      router: { condition: service_started }
      server-1: { condition: service_started }
      dataset: { condition: service_completed_successfully }

volumes:
  registry: {}
  data: {}
