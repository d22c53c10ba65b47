# ComDrive — the two commands a new user needs: `make up` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install up test test-fast clean

install: $(STAMP)

# Idempotent: re-runs only when pyproject.toml changes. torch is pinned and installed
# first so that no dependency pulls an unpinned (multi-GB CUDA) build.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

up: install
	$(BIN)/comdrive up --scenario highway-4-2.0 --duration 30 --planner diffusion

test: install
	$(BIN)/python -m pytest -q

# The loop while developing: every test but those marked slow (real service processes, TLS,
# fuzzing, closed-loop episodes, training), about a minute. CI runs the full `make test`.
test-fast: install
	$(BIN)/python -m pytest -q -m "not slow"

clean:
	rm -rf $(VENV) .pytest_cache runs
