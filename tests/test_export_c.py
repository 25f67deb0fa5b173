"""export-c: the C99 policy compiled by the system compiler agrees with the Python policy."""

from __future__ import annotations

import ctypes
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from fpl_verify.basis import Basis, Policy
from fpl_verify.cli import main
from fpl_verify.export_c import CPrinter, NotPrintable, c_double, c_source, header_source
from fpl_verify.files import load_policy, problem_from_dict

CC = shutil.which("gcc") or shutil.which("cc")
ROOT_EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (gcc or cc) on PATH")


def _compile(tmp_path, policy: Policy, name: str = "p"):
    c = tmp_path / f"{name}.c"
    h = tmp_path / f"{name}.h"
    c.write_text(c_source(policy))
    h.write_text(header_source(policy))
    so = tmp_path / f"lib{name}.so"
    # the header and the source must agree: compile a unit that includes both
    both = tmp_path / f"{name}_both.c"
    both.write_text(f'#include "{h.name}"\n#include "{c.name}"\n')
    r = subprocess.run([CC, "-O2", "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror",
                        "-shared", "-fPIC", "-o", str(so), str(both), "-lm"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lib = ctypes.CDLL(str(so))
    fn = lib.policy
    fn.restype = None
    fn.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    return fn


def _evaluate(fn, X: np.ndarray, m: int) -> np.ndarray:
    out = np.empty((X.shape[0], m))
    u = (ctypes.c_double * m)()
    for k, x in enumerate(np.ascontiguousarray(X, float)):
        fn(x.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), u)
        out[k] = u[:]
    return out


def _states(problem, count: int, seed: int) -> np.ndarray:
    """Half from I, half from X (the policy is saturated on much of X)."""
    rng = np.random.default_rng(seed)
    return np.vstack([problem.initial_set.sample(rng, count // 2),
                      problem.domain.sample(rng, count - count // 2)])


def _agree(a: np.ndarray, b: np.ndarray, tol: float = 1e-12) -> float:
    err = np.abs(a - b) / np.maximum(1.0, np.abs(b))
    return float(err.max())


@needs_cc
@pytest.mark.parametrize("name", ["car.learned", "ducted_fan.learned"])
def test_compiled_policy_matches_python(examples_dir, tmp_path, name):
    policy = load_policy(examples_dir / f"{name}.policy.json")
    fn = _compile(tmp_path, policy)
    X = _states(policy.problem, 10_000, seed=3)
    U_c, U_py = _evaluate(fn, X, policy.problem.m), policy(X)
    assert _agree(U_c, U_py) <= 1e-12
    # the test would notice a wrong policy: a changed parameter or no saturation
    wrong = policy.with_theta(policy.theta * (1 + 1e-9))
    assert _agree(U_c, wrong(X)) > 1e-12
    assert _agree(U_c, policy.raw(X)) > 1e-3
    # both sides of the saturation are exercised
    U = policy.problem.input_box
    assert np.any(U_c == U.lower) and np.any(U_c == U.upper)
    assert np.any((U_c > U.lower) & (U_c < U.upper))


@needs_cc
def test_every_grammar_function_and_hostile_names(tmp_path):
    """The whitelist printer on every function of the grammar, with state names that are C
    keywords and library names: none may reach the C code as an identifier."""
    names = ["double", "u", "x", "main", "THETA", "policy"]
    d = {
        "format": "fpl-verify/problem/1", "name": "hostile", "states": names,
        "inputs": ["w1", "w2"],
        "dynamics": {n: "0" for n in names},
        "domain": {"lo": [0.2] * len(names), "hi": [2.0] * len(names)},
        "input_box": {"lo": [-5, -2], "hi": [5, 2]},
        "initial_set": {"lo": [0.5] * len(names), "hi": [1.5] * len(names)},
        "goal_set": {"lo": [0.9] * len(names), "hi": [1.1] * len(names)},
        "horizon": 1,
        "equilibrium": {"state": [1.0] * len(names), "input": [0, 0]},
        "mpc": {"stage_weights": [1] * (len(names) + 2), "terminal_weights": [1] * len(names),
                "step": 0.1, "horizon": 2},
        "basis": {"terms": ["sin(double) * cos(u)", "tan(x / 3)", "exp(-main) + log(THETA)",
                            "sqrt(policy) - abs(u - 1)", "tanh(2*x) ^ 3",
                            "min(double, u, 1.5) * max(x, 0.7)", "THETA^(-2) + policy^1.5",
                            "pi * 0.1 + 1e-3 * double"],
                  "degree": 2},
    }
    problem = problem_from_dict(d)
    basis = Basis.default(problem)
    rng = np.random.default_rng(0)
    policy = Policy(problem, basis, rng.normal(size=(2, basis.size)))
    src = c_source(policy)
    code = "\n".join(line for line in src.splitlines()
                     if not line.lstrip().startswith(("/*", "*")))
    idents = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", re.sub(r"\d+\.?\d*e[-+]?\d+", "", code)))
    allowed = {"include", "math", "h", "static", "const", "double", "THETA", "U_LO", "U_HI",
               "void", "policy", "x", "u", "t", "phi", "int", "i", "k", "for", "s",
               "sin", "cos", "tan", "exp", "log", "sqrt", "fabs", "tanh", "fmin", "fmax", "pow"}
    assert idents <= allowed, idents - allowed
    fn = _compile(tmp_path, policy)
    X = _states(problem, 2000, seed=5)
    assert _agree(_evaluate(fn, X, 2), policy(X)) <= 1e-12


def test_numbers_round_trip_exactly():
    for v in [0.1, -1.3776018043217695, 5e-324, 1.7976931348623157e308, -0.0, 3.0, 1 / 3]:
        text = c_double(v).strip("()")
        assert float(text) == v and str(np.copysign(1, float(text))) == str(np.copysign(1, v))
    assert c_double(sp.Rational(1, 10)) == c_double(0.1)
    with pytest.raises(NotPrintable):
        c_double(float("nan"))


def test_printer_refuses_what_is_not_whitelisted():
    x, z = sp.symbols("x z")
    pr = CPrinter((x,))
    assert pr(x**3) == "(x[0] * x[0] * x[0])"
    assert pr(x**-2) == "(1.0 / (x[0] * x[0]))"
    for bad in [z + x, sp.sinh(x), sp.Function("system")(x), sp.erf(x), sp.Piecewise((x, x > 0),
                                                                                     (0, True))]:
        with pytest.raises(NotPrintable):
            pr(bad)


def test_cli_writes_c_and_header(examples_dir, tmp_path, capsys):
    out = tmp_path / "policy.c"
    assert main(["export-c", str(examples_dir / "car.learned.policy.json"), "-o", str(out)]) == 0
    assert out.is_file() and (tmp_path / "policy.h").is_file()
    assert "void policy(const double x[4], double u[2])" in (tmp_path / "policy.h").read_text()
    # every parameter is printed so that it parses back to the same double
    policy = load_policy(examples_dir / "car.learned.policy.json")
    body = out.read_text().split("THETA[2][5] = {")[1].split("};")[0]
    printed = [float(t.strip("() ")) for t in re.findall(r"[-()0-9.e+]+", body)
               if re.search(r"\d", t)]
    assert printed == list(policy.theta.ravel())


def test_cli_bad_input(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert main(["export-c", str(bad), "-o", str(tmp_path / "p.c")]) == 3
    assert main(["export-c", str(tmp_path / "missing.json"), "-o", str(tmp_path / "p.c")]) == 3
    car = str(ROOT_EXAMPLES / "car.learned.policy.json")
    assert main(["export-c", car, "-o", str(tmp_path / "no" / "such" / "p.c")]) == 3
    assert main(["export-c", car, "-o", str(tmp_path / "p.h")]) == 3  # header = output
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("fpl-verify export-c:") for line in err)
