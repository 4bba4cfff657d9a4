# The paper's 5-agent flight, one container per process (Compose v2 `docker compose` and v1
# `docker-compose` both read this file):
#
#   docker compose up --exit-code-from supervisor     # returns the supervisor's exit code
#   docker compose --profile viewer up                # also the web viewer: http://localhost:9090
#   docker compose down
#
# Containers reach each other only through the router, by service name; the others start once
# the router answers (its healthcheck). The supervisor waits for every agent and the leader
# (liveliness), so their start order does not matter; an agent that fails restarts (agents
# rejoin a flight). When the flight is over every service exits by itself. Artefacts and
# flight.rrd land in ./runs/<run id>/ (NDMPC_RUNS_DIR), written as NDMPC_UID:NDMPC_GID
# (default 1000:1000; `NDMPC_UID=$(id -u) NDMPC_GID=$(id -g) docker compose up` for yours: the
# folder ships with the repository, so it is the cloner's). Settings by environment:
# NDMPC_CONFIG, NDMPC_RUN_ID, NDMPC_RERUN_CONNECT, NDMPC_IMAGE, NDMPC_BASE_IMAGE (README).
#
# Every message of the flight is authenticated with a flight key (README, Security): the router
# makes a fresh one for each `up`, before it answers, into the volume `flight-key`, which only the
# flight's containers mount (`docker compose down -v` removes it). A finished flight's folder is never
# overwritten: a second flight needs another NDMPC_RUN_ID (or remove runs/<run id>).

x-ndmpc: &ndmpc
  image: ${NDMPC_IMAGE:-ndmpc:local}
  build:
    context: .
    args:
      BASE: ${NDMPC_BASE_IMAGE:-python:3.11.11-slim-bookworm}
  user: "${NDMPC_UID:-1000}:${NDMPC_GID:-1000}"
  environment: &env
    NDMPC_CONFIG: ${NDMPC_CONFIG:-paper}
    NDMPC_RUN_ID: ${NDMPC_RUN_ID:-compose}
    NDMPC_ZENOH_MODE: client
    NDMPC_ZENOH_CONNECT: tcp/router:7447
    NDMPC_NO_MULTICAST: "1"
    NDMPC_KEY_FILE: /keys/flight.key
    NDMPC_RERUN_CONNECT: ${NDMPC_RERUN_CONNECT:-}
  networks: [flight]

# the flight's processes: after the router answers (and so the key is made), which they read
x-after-router: &after-router
  depends_on:
    router:
      condition: service_healthy
  volumes:
    - flight-key:/keys:ro

x-agent: &agent
  <<: [*ndmpc, *after-router]
  restart: on-failure

services:
  router:
    <<: *ndmpc
    # a fresh flight key per `up` (owner-only: the flight's user), then the router itself
    entrypoint: ["sh", "-c"]
    command: ["ndmpc make-key --out /keys/flight.key && exec ndmpc router --listen tcp/0.0.0.0:7447 --exit-with-supervisor"]
    volumes:
      - flight-key:/keys
    environment:
      <<: *env
      NDMPC_ZENOH_MODE: router
      NDMPC_ZENOH_CONNECT: ""
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]
      interval: 1s
      timeout: 3s
      retries: 60

  leader:
    <<: *agent
    command: ["leader"]

  agent1:
    <<: *agent
    command: ["agent", "--id", "1"]
  agent2:
    <<: *agent
    command: ["agent", "--id", "2"]
  agent3:
    <<: *agent
    command: ["agent", "--id", "3"]
  agent4:
    <<: *agent
    command: ["agent", "--id", "4"]
  agent5:
    <<: *agent
    command: ["agent", "--id", "5"]

  supervisor:
    <<: [*ndmpc, *after-router]
    command: ["supervisor", "--out", "/runs/${NDMPC_RUN_ID:-compose}"]
    volumes:
      - flight-key:/keys:ro
      - ${NDMPC_RUNS_DIR:-./runs}:/runs

  # replays the flight's recording once the supervisor has finished it, in the web viewer:
  # http://localhost:9090 loads it (live instead: NDMPC_RERUN_CONNECT=rerun+http://viewer:9876/proxy
  # and the viewer started with `replay --web --live`)
  viewer:
    <<: *ndmpc
    profiles: [viewer]
    command: ["replay", "/runs/${NDMPC_RUN_ID:-compose}/flight.rrd", "--web", "--bind", "0.0.0.0", "--port", "9090",
              "--viewer-port", "9091", "--grpc-port", "9876", "--no-browser", "--wait", "3600"]
    volumes:
      - ${NDMPC_RUNS_DIR:-./runs}:/runs:ro
    ports:
      - "127.0.0.1:9090:9090"
      - "127.0.0.1:9091:9091"
      - "127.0.0.1:9876:9876"

networks:
  flight: {}

volumes:
  flight-key: {}
