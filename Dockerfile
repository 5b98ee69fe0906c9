# syntax=docker/dockerfile:1
# chatterfree: one image for every process of a run (entrypoint `chatterfree`).
#   docker build -t chatterfree:local .        (compose.yaml builds it for you)
# Stage 1 builds the project's wheel (pure Python) and collects wheels of its dependencies;
# stage 2 installs them from that directory only, so no compiler, pip cache or source tree remain.

FROM python:3.11-slim AS builder
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY chatterfree ./chatterfree
COPY consensus ./consensus
COPY transport ./transport
COPY agents ./agents
COPY world ./world
COPY orchestrator ./orchestrator
RUN pip wheel --wheel-dir /wheels .

FROM python:3.11-slim
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1 MPLBACKEND=Agg
# the wheels are bind-mounted for this one step, so they never become a layer of the image
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-index --find-links=/wheels chatterfree \
 && useradd --create-home --uid 10001 --user-group chatterfree \
 && mkdir /data && chown chatterfree:chatterfree /data
# a new named volume mounted at /data takes this directory's owner, so the recorder can write there
USER chatterfree
WORKDIR /home/chatterfree
ENTRYPOINT ["chatterfree"]
CMD ["--help"]
