# Two commands do all the set-up: `make demo` runs the paper pipeline, `make test` the tests.
# Both create .venv on first use and install exactly what uv.lock holds.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.wolfpack-installed
# uv itself is pinned: the lock's format and `uv sync --locked` are its.
UV_VERSION := 0.13.15
# torch comes first, as the CPU build of the version the lock holds (PyPI's Linux wheel of the
# same version is a CUDA build pulling several GB).  On this kind of machine pip finds the CPU
# wheel on disk; elsewhere give its index: make test TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH_VERSION := $(shell $(PYTHON) -c "import tomllib; print(next(p['version'] for p in \
	tomllib.load(open('uv.lock', 'rb'))['package'] if p['name'] == 'torch'))")
TORCH_INDEX ?=
TORCH_FROM  := $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX),)
UV_SYNC := UV_PROJECT_ENVIRONMENT=$(VENV) $(BIN)/uv sync --locked --all-extras --inexact \
	--no-install-package torch --compile-bytecode
# Bytecode of our own packages, written beside them (__pycache__/, ignored by git).  Python does
# not write it when PYTHONDONTWRITEBYTECODE is set (it is, on these machines), and then every
# process compiles every module it imports from source: each agent, world, router and viewer
# process of a test run did (docs/dependencies.md#the-test-suite).  Up-to-date files are skipped.
# The top-level packages are pyproject.toml's (one list to keep), with tests and bench beside.
PACKAGES := $(shell $(PYTHON) -c "import tomllib; print(*sorted({p.split('.')[0] for p in \
	tomllib.load(open('pyproject.toml', 'rb'))['tool']['setuptools']['packages']}))") tests bench
COMPILE  := $(BIN)/python -m compileall -q -j 0 $(PACKAGES)
LATEST ?= .venv-latest

.PHONY: demo test lint format bench reproduce clean chromium lock upgrade lock-check test-latest

$(STAMP): pyproject.toml uv.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet uv==$(UV_VERSION)
	$(BIN)/python -m pip install --quiet --no-deps torch==$(TORCH_VERSION) $(TORCH_FROM)
	# everything else, torch's own dependencies included, from the lock (fails on a stale lock)
	$(UV_SYNC)
	touch $@

demo: $(STAMP)
	$(COMPILE)
	$(BIN)/wolfpack up --spec deploy/specs/grid-paper-trace.toml --evaluate bottom-row --viewer $(DEMO_ARGS)

# The browser test needs Debian's chromium (CI runs as root on a clean machine).
chromium:
	@command -v chromium >/dev/null || { \
	  echo "installing Debian's chromium for the browser test (apt-get)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }

test: $(STAMP) chromium
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(COMPILE)
	$(BIN)/python -m pytest -q -n auto --dist loadgroup

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# The lock: `make lock` after editing pyproject.toml's dependencies (keeps every other pin),
# `make upgrade` to move every pin to the newest release pyproject.toml allows.
lock: $(STAMP)
	$(BIN)/uv lock
upgrade: $(STAMP)
	$(BIN)/uv lock --upgrade
# Fails when uv.lock disagrees with pyproject.toml (.ci/run calls it first).
lock-check:
	test -x $(BIN)/uv || { test -x $(BIN)/python || $(PYTHON) -m venv $(VENV); \
	  $(BIN)/python -m pip install --quiet uv==$(UV_VERSION); }
	$(BIN)/uv lock --check

# Not part of CI: a throw-away venv with the newest releases pyproject.toml allows (no lock),
# then the whole suite, so an upgrade is one command to try.  torch stays the CPU build on disk.
test-latest: chromium
	rm -rf $(LATEST)
	$(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install --quiet uv==$(UV_VERSION)
	$(LATEST)/bin/python -m pip install --quiet torch==$(TORCH_VERSION) $(TORCH_FROM)
	VIRTUAL_ENV=$(LATEST) $(LATEST)/bin/uv pip install --quiet --resolution highest \
	  -e '.[dev,nn,viewer,arena]'
	VIRTUAL_ENV=$(LATEST) $(LATEST)/bin/uv pip list --format freeze | \
	  grep -iE '^(eclipse-zenoh|numpy|torch|msgpack|pymunk|rerun-sdk|pettingzoo|matplotlib)=='
	$(LATEST)/bin/python -m pytest -q -n auto --dist loadgroup -p no:cacheprovider

bench: $(STAMP)
	$(BIN)/python bench/train_throughput.py

reproduce: $(STAMP)
	$(BIN)/wolfpack study studies/reproduce-grid.toml --resume

clean:
	rm -rf $(VENV) $(LATEST) runs bench/out .pytest_cache .ruff_cache .hypothesis
