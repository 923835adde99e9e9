# A POET run on one Docker (or Podman) host: the coordinator and N workers of one process
# each (README, Running on a cluster).  From this folder:
#
#   mkdir -m 700 secrets && openssl rand -hex 32 > secrets/run.secret && chmod 644 secrets/run.secret
#   docker compose up -d --scale worker=8
#   docker compose exec coordinator poet status --db /var/lib/poet/run.sqlite
#
# The secret is a compose secret: a file mounted at /run/secrets/poet-secret, never in an
# environment variable or in this file.  Compose mounts it as it is on the host, so the
# container's user (uid 10001) needs read access: the folder's mode 700 keeps it private
# on the host.  The workers reach the coordinator over the project's private network;
# nothing is published on the host.
name: poet

x-image: &image
  image: ${POET_IMAGE:-localhost/poet-zenoh:0.1.0}
  build:
    context: ../..
    dockerfile: deploy/container/Dockerfile

services:
  coordinator:
    <<: *image
    command: ["coordinator", "--preset", "${POET_PRESET:-default}"]
    environment:
      POET_LISTEN: tcp/0.0.0.0:7447
    volumes:
      - run:/var/lib/poet
      - cache:/var/cache/poet
    secrets:
      - source: poet_secret
        target: poet-secret
    healthcheck:
      test: ["CMD", "poet-entrypoint", "health"]
      interval: 10s
      timeout: 5s
      start_period: 60s
      retries: 3
    # SIGTERM ends it at once, keeping the last committed iteration; `up` resumes it.
    stop_grace_period: 30s
    restart: unless-stopped

  worker:
    <<: *image
    command: ["worker"]
    environment:
      POET_CONNECT: tcp/coordinator:7447
      POET_PROCESSES: "1"
    volumes:
      - cache:/var/cache/poet
    secrets:
      - source: poet_secret
        target: poet-secret
    depends_on:
      coordinator:
        condition: service_healthy
    stop_grace_period: 10s
    # A worker never exits because it lost its coordinator (it retries by itself); exit
    # code 3 (refused for good: another version, a ban) and 2 (bad settings) are failures
    # too, which compose cannot tell apart: such a worker is restarted, and refused again.
    restart: on-failure

volumes:
  run: {}
  cache: {}

secrets:
  poet_secret:
    file: ${POET_SECRET_PATH:-./secrets/run.secret}
