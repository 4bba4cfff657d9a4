# The ndmpc image: every role (router, leader, agent, supervisor, viewer) runs from it.
#
#   docker build -t ndmpc:local .                                  # from PyPI, on the pinned base
#   docker build --build-arg BASE=my-base --build-arg UID=$(id -u) -t ndmpc:local .
#
# Offline (what the tests do): put the project's wheel and all its dependencies' wheels in
# docker/wheels/ (scripts/docker-prepare does) and the build installs only from there.
# Two stages: the wheels and the build's leftovers stay in the first; the image holds the
# virtual environment and the compiled solvers of the bundled scenarios (agents start warm).
# Plain Dockerfile syntax: it builds with the classic builder and with BuildKit alike.
ARG BASE=python:3.11.11-slim-bookworm

FROM ${BASE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 NDMPC_CACHE=/opt/ndmpc-cache PATH=/opt/venv/bin:$PATH
# a C compiler for the solver's generated code (the offline base has it already)
RUN command -v gcc >/dev/null || (apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*)
COPY docker/wheels/ /wheels/
COPY pyproject.toml README.md LICENSE /src/
COPY src /src/src
RUN python3 -m venv /opt/venv \
 && if ls /wheels/ndmpc-*.whl >/dev/null 2>&1; then \
        pip install --no-cache-dir --no-index --find-links /wheels ndmpc; \
    else \
        pip install --no-cache-dir /src; \
    fi \
 && ndmpc warm paper pair solo tree7 faults \
 && chmod -R a+rwX /opt/ndmpc-cache

FROM ${BASE}
ARG UID=1000
ARG GID=1000
ENV PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NDMPC_CACHE=/opt/ndmpc-cache \
    MPLCONFIGDIR=/tmp/matplotlib \
    PATH=/opt/venv/bin:$PATH
# gcc at run time too: a scenario of another shape than the bundled ones is compiled on start
RUN command -v gcc >/dev/null || (apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*) \
 && groupadd --gid "$GID" ndmpc && useradd --uid "$UID" --gid "$GID" --create-home --shell /bin/sh ndmpc \
 && mkdir -m 1777 /keys /keys/supervisor /keys/leader \
 && for i in $(seq 1 32); do mkdir -m 1777 "/keys/agent$i"; done
# /keys/<role>: compose's key volume of each role starts as a copy of its folder, writable by
# whatever NDMPC_UID runs the supervisor, which writes every role's key (sticky: one user's key
# cannot be replaced by another's); a compose file with more than 32 agents needs more folders
COPY --from=build /opt/venv /opt/venv
COPY --from=build /opt/ndmpc-cache /opt/ndmpc-cache
USER ndmpc
WORKDIR /home/ndmpc
# runs/ is where the supervisor writes (mount it); the config comes from NDMPC_CONFIG (a path,
# or the name of a bundled scenario)
ENV NDMPC_CONFIG=paper
ENTRYPOINT ["ndmpc"]
