# The paper's 5-agent flight, one container per process:
#
#   docker compose up --exit-code-from supervisor     # returns the supervisor's exit code
#   docker compose --profile viewer up                # also serves the web viewer on :9090
#   docker compose down
#
# Containers reach each other only through the router, by service name. The supervisor waits
# for every agent and the leader (liveliness), so start order does not matter; when the
# flight is over every service exits by itself. Artefacts and flight.rrd land in ./runs/.
# Settings by environment: NDMPC_CONFIG, NDMPC_RUN_ID, NDMPC_ZENOH_CONNECT (see README).

x-ndmpc: &ndmpc
  image: ${NDMPC_IMAGE:-ndmpc:local}
  build:
    context: .
    args:
      BASE: ${NDMPC_BASE_IMAGE:-python:3.11-slim}
  environment: &env
    NDMPC_CONFIG: ${NDMPC_CONFIG:-/app/configs/paper.yaml}
    NDMPC_RUN_ID: ${NDMPC_RUN_ID:-compose}
    NDMPC_ZENOH_MODE: client
    NDMPC_ZENOH_CONNECT: tcp/router:7447
    NDMPC_NO_MULTICAST: "1"
    NDMPC_RERUN_CONNECT: ${NDMPC_RERUN_CONNECT:-}
  networks: [flight]

services:
  router:
    <<: *ndmpc
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--exit-with-supervisor"]
    environment:
      <<: *env
      NDMPC_ZENOH_MODE: router
      NDMPC_ZENOH_CONNECT: ""

  leader:
    <<: *ndmpc
    command: ["leader"]

  agent1:
    <<: *ndmpc
    command: ["agent", "--id", "1"]
  agent2:
    <<: *ndmpc
    command: ["agent", "--id", "2"]
  agent3:
    <<: *ndmpc
    command: ["agent", "--id", "3"]
  agent4:
    <<: *ndmpc
    command: ["agent", "--id", "4"]
  agent5:
    <<: *ndmpc
    command: ["agent", "--id", "5"]

  supervisor:
    <<: *ndmpc
    command: ["supervisor", "--out", "/runs/${NDMPC_RUN_ID:-compose}"]
    volumes:
      - ./runs:/runs

  viewer:
    <<: *ndmpc
    profiles: [viewer]
    entrypoint: ["rerun"]
    command: ["--serve-web", "--web-viewer-port", "9090", "--port", "9876"]
    ports:
      - "9090:9090"
      - "9876:9876"

networks:
  flight: {}
