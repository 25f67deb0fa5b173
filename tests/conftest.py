from __future__ import annotations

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
