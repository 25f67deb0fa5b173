"""The interval kernel's two builds agree: the ahead-of-time extension module (what a
process loads from the kernel cache) and numba's JIT (the fallback) compile the same
source with the same flags, so every enclosure must be the same bits and every search
the same answer after the same number of boxes. Also: loading the AOT build does not
import numba, and the build is refused (JIT used) when forced off."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import sympy as sp
from fpl_verify.solvers import Constraint, Query, get_backend

from fpl_verify import interval_kernel as K
from fpl_verify.interval_kernel import build_tape, evaluate

x, y = sp.symbols("x y")


@pytest.fixture(scope="module")
def builds():
    aot = K.runtime()
    if aot.kind != "aot":
        pytest.skip("no ahead-of-time build here (no cache directory, compiler or pycc)")
    return aot, K._jit_runtime()


def _use(monkeypatch, rt):
    monkeypatch.setattr(K, "_MODULE", rt)


EXPRS = [sp.sin(x) * y + sp.cos(3 * x), sp.exp(x - y) / (1 + y**2), sp.sqrt(x + 2) * sp.log(y + 3),
         sp.tanh(x * y) - sp.tan(x / 2), sp.Min(x, y)**3 - sp.Abs(x) * sp.Max(x, 2 * y),
         (x + sp.Rational(1, 10))**5 - y**4]


def test_same_enclosures(builds, monkeypatch):
    rng = np.random.default_rng(7)
    c = rng.uniform(-1.5, 1.5, size=(4000, 2))
    w = rng.uniform(0, 0.5, size=(4000, 2)) * (rng.uniform(size=(4000, 1)) > 0.25)
    tape, gout = build_tape((x, y), EXPRS)
    out = []
    for rt in builds:
        _use(monkeypatch, rt)
        lo, hi, flags = evaluate(tape, c - w, c + w)
        glo, ghi, _ = evaluate(tape, c - w, c + w, registers=gout)
        out.append((lo, hi, flags, glo, ghi))
    for a, b in zip(*out):
        assert np.array_equal(a, b, equal_nan=True)


QUERIES = [
    Query((x, y), (-2, -2), (2, 2), (Constraint(x**2 + y**2 - 1, "<="),
                                     Constraint(x - 0.7, ">="), Constraint(y - 0.7, ">="))),
    Query((x, y), (-2, -2), (2, 2), (Constraint(x**2 + y**2 - 1, "<="),
                                     Constraint(x - 0.8, ">="), Constraint(y - 0.8, ">="))),
    Query((x, y), (-3, -3), (3, 3), (Constraint(sp.sin(x) * sp.cos(y) - 0.999, ">="),)),
]


@pytest.mark.parametrize("k", range(len(QUERIES)))
def test_same_search(builds, monkeypatch, k):
    answers = []
    for rt in builds:
        _use(monkeypatch, rt)
        a = get_backend("ivk", threads=1).solve(QUERIES[k], delta=1e-4, timeout=30)
        answers.append((a.status, a.stats["boxes"], a.point))
    assert answers[0] == answers[1]


def test_aot_load_imports_no_numba(builds):
    code = ("import sys; from fpl_verify.interval_kernel import runtime; "
            "rt = runtime(); print(rt.kind, 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=os.environ.copy(), timeout=120)
    assert out.stdout.split() == ["aot", "False"], out.stderr


def test_jit_when_forced(monkeypatch):
    monkeypatch.setenv("FPL_VERIFY_IVK", "jit")
    assert K._aot_runtime() is None


def test_a_failed_build_is_not_retried(monkeypatch, tmp_path):
    """A machine where the build fails (no compiler, no pycc) uses the JIT, and later
    processes do not try again (the failure is recorded beside where the build goes)."""
    monkeypatch.setenv("FPL_VERIFY_CACHE", str(tmp_path))
    monkeypatch.delenv("FPL_VERIFY_IVK", raising=False)
    calls = []

    def broken(path):
        calls.append(path)
        raise RuntimeError("no C compiler here")

    monkeypatch.setattr(K, "_build_aot", broken)
    assert K._aot_runtime() is None and len(calls) == 1
    assert K._aot_runtime() is None and len(calls) == 1
    assert "no C compiler" in next(tmp_path.glob("*.failed")).read_text()


def test_first_use_says_it_compiles(monkeypatch, tmp_path, capsys):
    import shutil

    if not (shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler: no ahead-of-time build is attempted here")
    monkeypatch.setenv("FPL_VERIFY_CACHE", str(tmp_path))
    monkeypatch.delenv("FPL_VERIFY_IVK", raising=False)

    def stop(outdir, name):
        raise RuntimeError("stopped by the test")

    monkeypatch.setattr(K, "_compile_aot", stop)
    assert K._aot_runtime() is None  # the JIT then
    err = capsys.readouterr().err
    assert "note: compiling the interval kernel once (about" in err, err
    assert not list(tmp_path.glob(".ivk-build-*"))  # the build directory is removed
