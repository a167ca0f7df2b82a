# The secure deployment on one host with Docker Compose: the router and the four services, one image, the run
# logs in ./runs. Before `docker compose -f deploy/compose.yaml up`:
#   deploy/make-certs.sh deploy/certs router         # the CA, a certificate per role (the router's name: router) and
#                                                    # the run secret (certs/run.secret: every service's --secret)
#   python -c "from twinsync.transport.deploy import write_configs; write_configs('/certs', 'deploy/zenoh',
#              connect='tls/router:7447', listen='tls/0.0.0.0:7447')"     # the configs name the certs' mount point
# (or `twinsync up --deploy secure`, which does all of it in a temporary folder and needs no Docker).
name: twinsync
x-service: &service
  image: twinsync:latest
  build: {context: .., dockerfile: deploy/Dockerfile}
  depends_on: [router]
  volumes:
    - ./certs:/certs:ro
    - ./zenoh:/zenoh:ro
    - ../runs:/app/runs
    - ../configs:/app/configs:ro
  restart: on-failure
  environment: {MALLOC_MMAP_THRESHOLD_: "131072"}  # as the launcher sets it (services/runtime/launcher.py SERVICE_ENV)
services:
  router:
    <<: *service
    depends_on: []
    command: ["python", "-m", "twinsync.services.runtime.router", "--zenoh-config", "/zenoh/router.json5"]
  evaluator:
    <<: *service
    command: ["python", "-m", "twinsync.services.single.evaluator", "--zenoh-config", "/zenoh/evaluator.json5",
              "--secret", "/certs/run.secret", "--config", "/app/configs/paper.toml", "--log", "/app/runs/compose.mcap"]
  twin:
    <<: *service
    command: ["python", "-m", "twinsync.services.single.twin", "--zenoh-config", "/zenoh/twin.json5",
              "--secret", "/certs/run.secret", "--config", "/app/configs/paper.toml"]
  proxy:
    <<: *service
    command: ["python", "-m", "twinsync.services.single.proxy", "--zenoh-config", "/zenoh/proxy.json5",
              "--secret", "/certs/run.secret", "--config", "/app/configs/paper.toml"]
  plant:
    <<: *service
    depends_on: [router, evaluator, twin, proxy]
    command: ["python", "-m", "twinsync.services.single.plant", "--zenoh-config", "/zenoh/plant.json5",
              "--secret", "/certs/run.secret", "--config", "/app/configs/paper.toml"]
