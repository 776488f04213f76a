# Two commands do all the set-up: `make demo` runs the paper pipeline, `make test` the tests.
# Both create .venv on first use.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.wolfpack-installed

.PHONY: demo test lint format bench reproduce clean chromium

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# The CPU build of torch first: a bare `torch` requirement would pull a multi-GB CUDA build.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev,nn,viewer,arena]'
	touch $@

demo: $(STAMP)
	$(BIN)/wolfpack up --spec deploy/specs/grid-paper-trace.toml --evaluate bottom-row --viewer $(DEMO_ARGS)

# The browser test needs Debian's chromium (CI runs as root on a clean machine).
chromium:
	@command -v chromium >/dev/null || { \
	  echo "installing Debian's chromium for the browser test (apt-get)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }

test: $(STAMP) chromium
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/python bench/train_throughput.py

reproduce: $(STAMP)
	$(BIN)/python bench/reproduce_grid.py

clean:
	rm -rf $(VENV) runs bench/out .pytest_cache .ruff_cache .hypothesis
