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
# Every message of the flight is authenticated with role keys (README, Security): the supervisor
# makes a fresh master key for each `up` (kept in its own container) and writes each role's key
# into that role's volume (key-leader, key-agent1 ...), which only that role's container mounts
# besides the supervisor's; the others start once it has (its healthcheck). The router holds no
# key. `docker compose down -v` removes the volumes. A finished flight's folder is never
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
    NDMPC_KEY_FILE: /keys
    NDMPC_RERUN_CONNECT: ${NDMPC_RERUN_CONNECT:-}
  networks: [flight]

# the leader and the agents: after the router answers and the supervisor has written their keys
x-agent: &agent
  <<: *ndmpc
  depends_on:
    router:
      condition: service_healthy
    supervisor:
      condition: service_healthy
  restart: on-failure

services:
  router:
    <<: *ndmpc
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--exit-with-supervisor"]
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
    volumes: [key-leader:/keys/leader:ro]

  agent1:
    <<: *agent
    command: ["agent", "--id", "1"]
    volumes: [key-agent1:/keys/agent1:ro]
  agent2:
    <<: *agent
    command: ["agent", "--id", "2"]
    volumes: [key-agent2:/keys/agent2:ro]
  agent3:
    <<: *agent
    command: ["agent", "--id", "3"]
    volumes: [key-agent3:/keys/agent3:ro]
  agent4:
    <<: *agent
    command: ["agent", "--id", "4"]
    volumes: [key-agent4:/keys/agent4:ro]
  agent5:
    <<: *agent
    command: ["agent", "--id", "5"]
    volumes: [key-agent5:/keys/agent5:ro]

  supervisor:
    <<: *ndmpc
    depends_on:
      router:
        condition: service_healthy
    # a fresh master key per `up`, every role's key into its volume (owner-only: the flight's
    # user), healthy from then on; then the supervisor itself
    entrypoint: ["sh", "-c"]
    command: ["rm -f /keys/supervisor/written && ndmpc make-key --out /keys --split --agents 5
               && touch /keys/supervisor/written && exec ndmpc supervisor --out /runs/${NDMPC_RUN_ID:-compose}"]
    healthcheck:
      test: ["CMD", "test", "-f", "/keys/supervisor/written"]
      interval: 1s
      timeout: 3s
      retries: 120
    volumes:
      - key-leader:/keys/leader
      - key-agent1:/keys/agent1
      - key-agent2:/keys/agent2
      - key-agent3:/keys/agent3
      - key-agent4:/keys/agent4
      - key-agent5:/keys/agent5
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
  key-leader: {}
  key-agent1: {}
  key-agent2: {}
  key-agent3: {}
  key-agent4: {}
  key-agent5: {}
