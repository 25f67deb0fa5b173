# The README's two commands: `make demo` (the main job) and `make test`.
# Both create the virtual environment and install the package on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint recheck bench install clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/fpl-verify validate examples/car.json
	$(BIN)/fpl-verify falsify examples/car.policy.json

lint: $(STAMP)
	$(BIN)/ruff check fpl_verify solvers tests benchmarks examples

test: lint
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) build *.egg-info
