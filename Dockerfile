# The ndmpc image: every role (router, leader, agent, supervisor, viewer) runs from it.
#
#   docker build -t ndmpc:local .                       # from PyPI, on python:3.11-slim
#   docker build --build-arg BASE=my-base -t ndmpc:local .
#
# Offline (what the tests do): put the project's wheel and all its dependencies' wheels in
# docker/wheels/ (pip wheel . -w docker/wheels) and the build installs only from there.
# The local problem is compiled to C at build time (gcc), so agents start with a warm cache.
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NDMPC_CACHE=/opt/ndmpc-cache \
    PATH=/opt/venv/bin:$PATH

# a C compiler for the solver's generated code (present in the offline base already)
RUN command -v gcc >/dev/null || (apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*)

COPY docker/wheels/ /wheels/
COPY pyproject.toml README.md /src/
COPY src /src/src
RUN python3 -m venv /opt/venv \
 && if ls /wheels/ndmpc-*.whl >/dev/null 2>&1; then \
        pip install --no-index --find-links /wheels ndmpc; \
    else \
        pip install /src; \
    fi \
 && rm -rf /wheels /root/.cache/pip

WORKDIR /app
COPY configs /app/configs
RUN ndmpc warm configs/*.yaml

# runs/ is where the supervisor writes (mount it); the config comes from NDMPC_CONFIG
ENV NDMPC_CONFIG=/app/configs/paper.yaml
ENTRYPOINT ["ndmpc"]
