# syntax=docker/dockerfile:1
# chatterfree: one image for every process of a run (entrypoint `chatterfree`).
#
#   docker build -t chatterfree:local .                        (compose.yaml builds it for you)
#   podman build --pull=never --network host --build-arg BASE=localhost/debian-python:bookworm -t chatterfree:local .
#
# BASE is any image with python3 (>= 3.11) and its venv module: the default is pulled from a
# registry; where none can be reached, build one locally (docs/deployment.md, "Containers
# without a registry"). Stage 1 installs the project and the locked versions of its runtime
# dependencies (uv.lock, with the uv version pyproject.toml pins) into a virtual environment;
# stage 2 is BASE plus that environment only: no source tree, no test extras, no pip, uv or
# build backend, no compiler. The image carries what the roles need: the Rerun viewer
# (rerun-sdk) and pyarrow, about 680 MB, are left out; `chatterfree replay` and `--view` need
# a `pip install chatterfree` outside the image (docs/deployment.md).
ARG BASE=python:3.11-slim

FROM ${BASE} AS builder
# pip and uv trust the base image's system CA store: a network that inspects TLS works once its
# CA is in the base image (docs/deployment.md)
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_CERT=/etc/ssl/certs/ca-certificates.crt \
    UV_NATIVE_TLS=1 UV_NO_CACHE=1 UV_PYTHON_DOWNLOADS=never UV_LINK_MODE=copy
WORKDIR /src
COPY pyproject.toml uv.lock README.md ./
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
# the uv version and the build backend's pin come from pyproject.toml ([tool.uv]), the versions
# and hashes of the dependencies from uv.lock. The libraries' own test suites are dropped; the
# rest is compiled to bytecode here, since the image's user cannot write __pycache__ there and
# every role process would compile its imports again at each start.
RUN python3 -c "import tomllib; uv = tomllib.load(open('pyproject.toml', 'rb'))['tool']['uv']; \
print('uv' + uv['required-version']); open('/tmp/build.txt', 'w').write('\\n'.join(uv['build-constraint-dependencies']))" > /tmp/uv.txt \
 && python3 -m venv /opt/uv \
 && /opt/uv/bin/pip install --quiet -r /tmp/uv.txt \
 && /opt/uv/bin/uv export --quiet --frozen --no-dev --no-emit-project --no-emit-package rerun-sdk --no-emit-package pyarrow \
      --output-file /tmp/runtime.txt \
 && /opt/uv/bin/uv venv --quiet --python "$(command -v python3)" /opt/chatterfree \
 && /opt/uv/bin/uv pip install --quiet --python /opt/chatterfree/bin/python --require-hashes -r /tmp/runtime.txt \
 && /opt/uv/bin/uv pip install --quiet --python /opt/chatterfree/bin/python --no-deps --build-constraint /tmp/build.txt . \
 && find /opt/chatterfree/lib -depth -type d -name tests -exec rm -rf {} + \
 && /opt/chatterfree/bin/python -m compileall -q -j 0 /opt/chatterfree/lib \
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
