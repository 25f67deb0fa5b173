"""The schema cache (fpl_verify/schema_cache.py) only skips work: a document is skipped only
if exactly it passed exactly this schema before; anything changed is validated again, and
a failure is never recorded."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from fpl_verify import files, schema_cache
from fpl_verify.errors import BadInput

PROBLEM = json.loads((Path(__file__).resolve().parents[1] / "examples" / "duffing.json")
                     .read_text())


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FPL_VERIFY_CACHE", str(tmp_path))
    return tmp_path


def _calls(monkeypatch):
    """Count the validations that really run (the jsonschema validator's use)."""
    real = files._validator
    calls = []

    def counting(kind):
        calls.append(kind)
        return real(kind)

    monkeypatch.setattr(files, "_validator", counting)
    return calls


def test_a_document_that_passed_is_not_validated_again(cache, monkeypatch):
    calls = _calls(monkeypatch)
    files.validate_schema(PROBLEM, "problem")
    files.validate_schema(copy.deepcopy(PROBLEM), "problem")
    assert calls == ["problem"]
    assert len(list((cache / "schema-ok").iterdir())) == 1


@pytest.mark.parametrize("change", [
    lambda d: d.update(horizon=10.0),  # 10 -> 10.0: another type, another document
    lambda d: d.update(horizon=11),
    lambda d: d["domain"]["lo"].__setitem__(0, -3.0000000000000004),
    lambda d: d.update(name="duffing2"),
    lambda d: d["mpc"].update(step=True),  # invalid: must be validated, and fail
])
def test_a_changed_document_is_validated_again(cache, monkeypatch, change):
    calls = _calls(monkeypatch)
    files.validate_schema(PROBLEM, "problem")
    d = copy.deepcopy(PROBLEM)
    change(d)
    try:
        files.validate_schema(d, "problem")
    except BadInput:
        pass
    assert calls == ["problem", "problem"]


def test_a_failure_is_never_recorded(cache, monkeypatch):
    calls = _calls(monkeypatch)
    bad = copy.deepcopy(PROBLEM)
    bad["horizon"] = "ten"
    for _ in range(2):
        with pytest.raises(BadInput, match="schema"):
            files.validate_schema(bad, "problem")
    assert calls == ["problem", "problem"]
    assert not (cache / "schema-ok").exists()


def test_another_schema_text_is_another_key(cache, monkeypatch):
    files.validate_schema(PROBLEM, "problem")
    assert schema_cache.passed(PROBLEM, "problem", files._schema_text("problem"))
    assert not schema_cache.passed(PROBLEM, "problem", files._schema_text("problem") + " ")
    assert not schema_cache.passed(PROBLEM, "policy", files._schema_text("problem"))


def test_other_types_and_no_cache_directory_record_nothing(cache, monkeypatch):
    d = copy.deepcopy(PROBLEM)
    d["domain"]["lo"] = tuple(d["domain"]["lo"])  # not a JSON list: never cached
    assert schema_cache._canonical(d) is None
    assert schema_cache._canonical({1: 2}) is None
    assert schema_cache._canonical([1]) != schema_cache._canonical([1.0]) \
        != schema_cache._canonical([True])
    monkeypatch.setenv("FPL_VERIFY_CACHE", "")
    calls = _calls(monkeypatch)
    files.validate_schema(PROBLEM, "problem")
    files.validate_schema(PROBLEM, "problem")
    assert calls == ["problem", "problem"]
