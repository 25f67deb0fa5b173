from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
sys.path.insert(0, str(EXAMPLES))  # the examples' Python modules (car.py, ducted_fan.py, ...)


@pytest.fixture(scope="session")
def examples_dir() -> Path:
    return EXAMPLES


@pytest.fixture(scope="session")
def car_problem():
    from fpl_verify.files import load_problem

    return load_problem(EXAMPLES / "car.json")


@pytest.fixture(scope="session")
def fan_problem():
    from fpl_verify.files import load_problem

    return load_problem(EXAMPLES / "ducted_fan.json")


@pytest.fixture(scope="session")
def duffing_problem():
    from fpl_verify.files import load_problem

    return load_problem(EXAMPLES / "duffing.json")


@pytest.fixture(autouse=True)
def _rounding_mode_is_restored():
    """Every test must leave the FPU in round-to-nearest: ``import codac`` switches it
    upward for the thread, which would make every later float computation round up."""
    from fpl_verify.solvers.rounding import get_mode

    before = get_mode()
    yield
    after = get_mode()
    assert after == before, f"the test left the rounding mode at {after} (was {before})"


def load_example(name: str):
    """Import examples/<name>.py by path (a benchmark script may share its name)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"fpl_example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# The CLI's falsify compiles the simulation kernel ahead of time on a cache miss (some
# seconds per problem; fpl_verify/sim_aot.py). The suite loads such builds where they exist
# but does not make them, except in tests/test_sim_aot.py, which sets the mode itself.
os.environ.setdefault("FPL_VERIFY_SIM_AOT", "load")
