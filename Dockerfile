# syntax=docker/dockerfile:1
# chatterfree: one image for every process of a run (entrypoint `chatterfree`).
#
#   docker build -t chatterfree:local .                        (compose.yaml builds it for you)
#   podman build --pull=never --network host --build-arg BASE=localhost/debian-python:bookworm -t chatterfree:local .
#
# BASE is any image with python3 (>= 3.11) and its venv module: the default is pulled from a
# registry; where none can be reached, build one locally (docs/deployment.md, "Containers
# without a registry"). Stage 1 installs the project and its dependencies into a virtual
# environment; stage 2 is BASE plus that environment only: no source tree, no test extras, no
# pip or build backend, no compiler.
ARG BASE=python:3.11-slim

FROM ${BASE} AS builder
# pip trusts the base image's system CA store: a network that inspects TLS works once its CA
# is in the base image (docs/deployment.md)
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_CERT=/etc/ssl/certs/ca-certificates.crt
WORKDIR /src
COPY pyproject.toml README.md ./
COPY consensus ./consensus
COPY transport ./transport
COPY runtime ./runtime
COPY world ./world
COPY agents ./agents
COPY recorder ./recorder
COPY ros2 ./ros2
COPY drawing ./drawing
COPY orchestrator ./orchestrator
COPY api ./api
RUN python3 -m venv /opt/chatterfree \
 && /opt/chatterfree/bin/pip install --quiet . \
 && /opt/chatterfree/bin/pip uninstall --quiet --yes pip setuptools \
 && /opt/chatterfree/bin/python -c "import chatterfree.orchestrator.cli"

FROM ${BASE}
ENV PYTHONUNBUFFERED=1 MPLBACKEND=Agg PATH=/opt/chatterfree/bin:${PATH}
COPY --from=builder /opt/chatterfree /opt/chatterfree
RUN useradd --create-home --uid 10001 --user-group chatterfree \
 && mkdir /data && chown chatterfree:chatterfree /data
# a new named volume mounted at /data takes this directory's owner, so the recorder can write there
USER chatterfree
WORKDIR /home/chatterfree
ENTRYPOINT ["chatterfree"]
CMD ["--help"]
