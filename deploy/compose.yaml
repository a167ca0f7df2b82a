# The secure deployment on one host with Docker Compose (v2: `docker compose`; the v1 `docker-compose` does not
# take the top-level `name`): the router and the four services, one image, the run logs in ./runs. Before
# `docker compose -f deploy/compose.yaml up`:
#   deploy/make-certs.sh deploy/certs router         # the CA, a certificate per role (the router's name: router) and
#                                                    # the run secret (certs/run.secret: every service's --secret)
#   mkdir -p runs
#   export TWINSYNC_UID=$(id -u) TWINSYNC_GID=$(id -g)   # the services read the keys (0600) and write runs/ as you
# deploy/zenoh/ holds every role's Zenoh configuration, naming the certificates at their mount point /certs
# (twinsync.transport.deploy.write_configs; tests/test_deploy.py checks they are what it writes).
# (Or `twinsync up --deploy secure`, which does all of it in a temporary folder and needs no Docker.)
# A PLC's OPC UA server as the plant (the edge, profile opcua; deploy/edge.toml names its nodes, docs/deploy.md):
#   docker compose -f deploy/compose.yaml --profile opcua up edge   # the router, evaluator, twin, proxy and the edge
name: twinsync
x-service: &service
  image: twinsync:latest
  build: {context: .., dockerfile: deploy/Dockerfile}
  user: "${TWINSYNC_UID:-10001}:${TWINSYNC_GID:-10001}"
  volumes:
    - ./certs:/certs:ro
    - ./zenoh:/zenoh:ro
    - ../runs:/app/runs
    - ../configs:/app/configs:ro
  restart: on-failure
  environment: {MALLOC_MMAP_THRESHOLD_: "131072"}  # as the launcher sets it (services/runtime/launcher.py SERVICE_ENV)
  healthcheck: &alive  # the image's: PID 1 is the service's twinsync process
    test: ["CMD", "python", "-c",
           "import sys, twinsync; sys.exit(b'twinsync' not in open('/proc/1/cmdline', 'rb').read())"]
    interval: 10s
    timeout: 5s
    start_period: 10s
    retries: 3
x-after-router: &after-router
  router: {condition: service_healthy}
services:
  router:
    <<: *service
    command: ["python", "-m", "twinsync.services.runtime.router", "--zenoh-config", "/zenoh/router.json5"]
    healthcheck:  # healthy once it accepts connections on its TLS port
      <<: *alive
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
      interval: 2s
      start_period: 5s
  evaluator:  # its log: runs/<time>-<arch>-<clock>-seed<seed>-<run id>.mcap (the default: one file per run)
    <<: *service
    depends_on: *after-router
    command: ["python", "-m", "twinsync.services.single.evaluator", "--zenoh-config", "/zenoh/evaluator.json5",
              "--secret", "/certs/run.secret", "--config", "/app/configs/paper.toml"]
  twin:
    <<: *service
    depends_on: *after-router
    command: ["python", "-m", "twinsync.services.single.twin", "--zenoh-config", "/zenoh/twin.json5",
              "--secret", "/certs/run.secret", "--config", "/app/configs/paper.toml"]
  proxy:
    <<: *service
    depends_on: *after-router
    command: ["python", "-m", "twinsync.services.single.proxy", "--zenoh-config", "/zenoh/proxy.json5",
              "--secret", "/certs/run.secret", "--config", "/app/configs/paper.toml"]
  plant:  # last: the others wait for its start (each also waits for the liveliness of those it needs)
    <<: *service
    depends_on:
      <<: *after-router
      evaluator: {condition: service_started}
      twin: {condition: service_started}
      proxy: {condition: service_started}
    command: ["python", "-m", "twinsync.services.single.plant", "--zenoh-config", "/zenoh/plant.json5",
              "--secret", "/certs/run.secret", "--config", "/app/configs/paper.toml"]
  edge:  # the plant's place taken by a PLC's OPC UA server: the plant's role and certificate, Basic256Sha256 only
    <<: *service
    profiles: [opcua]
    volumes:
      - ./certs:/certs:ro
      - ./zenoh:/zenoh:ro
      - ./opcua:/opcua:ro  # `twinsync deploy init`'s opcua/: edge.der, edge-key.pem, and the PLC's plc.der
      - ./edge.toml:/app/edge.toml:ro
      - ../runs:/app/runs
    depends_on:
      <<: *after-router
      evaluator: {condition: service_started}
      twin: {condition: service_started}
      proxy: {condition: service_started}
    command: ["python", "-m", "twinsync.services.edge.opcua", "--zenoh-config", "/zenoh/plant.json5",
              "--secret", "/certs/run.secret", "--config", "/app/edge.toml"]
