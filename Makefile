# The README's two commands: `make demo` (the main job) and `make test`.
# Both create the virtual environment and install the package on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint typecheck recheck bench install clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,sim]'
	touch $(STAMP)

install: $(STAMP)

# The main job: learn the one-car policy from the MPC (the paper's loop, 10^6
# simulations per candidate), then check it: falsifier, then a Lyapunov proof.
# check exits 0 (VERIFIED) or 2 (LIKELY CORRECT / UNKNOWN): both end the demo.
demo: $(STAMP)
	mkdir -p out
	$(BIN)/fpl-verify validate examples/car.json
	$(BIN)/fpl-verify learn examples/car.json -o out/car.policy.json
	$(BIN)/fpl-verify check out/car.policy.json --certificate out/car.certificate.json; \
	  rc=$$?; [ $$rc -eq 0 ] || [ $$rc -eq 2 ]

lint: $(STAMP)
	$(BIN)/ruff check fpl_verify solvers tests benchmarks examples

# mypy on the public API (the files and settings are in pyproject.toml, [tool.mypy])
typecheck: $(STAMP)
	$(BIN)/mypy

test: lint typecheck
	$(BIN)/python -m pytest -q -n 2 --durations=25

clean:
	rm -rf $(VENV) build *.egg-info
