# Two commands on a fresh machine with python3 (>= 3.11) and pip:
#   make demo   installs the locked environment into .venv and runs the 4-robot co-simulation of the paper
#   make test   the same environment, then ruff, mypy and the test suite
# Both install exactly uv.lock (every extra included), with the uv version pinned in
# pyproject.toml ([tool.uv] required-version), bootstrapped from python3 and pip into .uv/.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= runs/paper
UV_HOME := .uv
UV := $(UV_HOME)/bin/uv
UV_VERSION := $(shell $(PY) -c "import tomllib; print(tomllib.load(open('pyproject.toml', 'rb'))['tool']['uv']['required-version'].lstrip('=='))")
# uv never downloads a Python: it uses $(PY); it finds the project's environment at $(VENV)
export UV_PYTHON_DOWNLOADS := never
export UV_PROJECT_ENVIRONMENT := $(VENV)

.PHONY: demo test check install lock test-latest clean screenshots foxglove-layout wire-docs

$(UV): pyproject.toml
	$(PY) -m venv $(UV_HOME)
	$(UV_HOME)/bin/python -m pip install --quiet 'uv==$(UV_VERSION)'
	touch $@

# uv sync is exact: whatever the lock does not name is removed from $(VENV)
$(BIN)/chatterfree: pyproject.toml uv.lock $(UV)
	$(UV) sync --quiet --locked --all-extras --python $(PY)
	touch $@

install: $(BIN)/chatterfree

demo: install
	$(BIN)/chatterfree run paper --out $(OUT)

# The static checks (config in pyproject.toml: ruff on the whole tree; mypy strict on the pure
# core and the transport, default elsewhere), then the tests; any failure stops the target.
check: install
	$(BIN)/ruff check .
	$(BIN)/mypy

test: check
	$(BIN)/python -m pytest -q -p no:cacheprovider

# uv.lock anew from pyproject.toml's ranges, taking the newest releases they allow
lock: $(UV)
	$(UV) lock --upgrade --python $(PY)

# The newest releases the ranges allow, in a fresh environment of their own (not the lock):
# ruff, mypy and the unit tests. Not part of CI: it tells us what the next releases break.
LATEST ?= .venv-latest
test-latest: $(UV)
	rm -rf $(LATEST)
	$(UV) venv --quiet --python $(PY) $(LATEST)
	$(UV) pip install --quiet --python $(LATEST)/bin/python --upgrade -e '.[test]'
	$(UV) pip list --python $(LATEST)/bin/python --format freeze > $(LATEST)/versions.txt
	$(LATEST)/bin/ruff check .
	$(LATEST)/bin/mypy
	$(LATEST)/bin/python -m pytest -q -p no:cacheprovider tests/unit

clean:
	rm -rf $(VENV) $(LATEST) $(UV_HOME) runs build *.egg-info

# The README's viewer screenshots from a real run, headless (needs a Vulkan driver, e.g. Debian's
# mesa-vulkan-drivers); and the Foxglove layout from its builder.
screenshots: install
	$(BIN)/python tools/screenshots.py --out docs/img --work runs/screenshots

foxglove-layout: install
	$(BIN)/python -m chatterfree.drawing.layout docs/foxglove-layout.json

# docs/wire.md and the packaged JSON Schema, from the key and wire tables (a test checks both)
wire-docs: install
	$(BIN)/python -m chatterfree.transport.wiredoc > docs/wire.md
	$(BIN)/python -m chatterfree.transport.wiredoc --schema > transport/chatterfree/transport/wire.schema.json
