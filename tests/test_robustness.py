"""Robustness: the expression parser and the file loaders under random and mutated input.

Random token sequences and strings reach the whitelist parser; structurally
mutated versions of the example problem, policy and certificate files reach the
loaders and ``fpl-verify validate``. Every input is either accepted (and then
validate exits 0) or refused with BadInput (exit 3, exactly one stderr line, no
traceback); no injection string ever runs. The mutation engine is the one of
benchmarks/fuzz_files.py (which feeds 10^4 files through the CLI), driven here by
hypothesis. A solver crash or timeout during ``check``/``recheck`` is exit 4 or an
inconclusive answer, never a verdict.
"""

from __future__ import annotations

import builtins
import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
import sympy as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fpl_verify import cli
from fpl_verify import reach as _reach  # noqa: F401 (imported before any tripwire: dataclasses exec)
from fpl_verify.errors import BadInput
from fpl_verify.expr import RESERVED, exact_value, parse, to_text

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import fuzz_files  # noqa: E402  (the mutation engine, shared with the benchmark)

x1, x2, u = sp.symbols("x1 x2 u", real=True)
# and declared names that shadow internal or printed ones (fpl_verify.expr, the name
# boundary): lambdify's e for exp(1), reach's chord slopes, the shell's s, a kernel
# placeholder, a Python keyword, a lambdify Dummy's printed name
SHADOWING = ("e", "_lambda0", "_s", "x_0", "lambda", "Dummy_1")
SYMS = {"x1": x1, "x2": x2, "u": u} | {n: sp.Symbol(n, real=True) for n in SHADOWING}
MARKER = "ROBUSTNESS_PWNED"


# --- tripwires: nothing in the parser may evaluate text ------------------------------------


class Tripped(Exception):
    pass


@contextlib.contextmanager
def tripwires():
    """eval, exec, compile, os.system/popen, subprocess and sympy's string parser raise
    while the block runs; the names called are listed in the yielded list. The import
    system's own exec/compile (sympy imports some modules lazily) passes through."""
    # jsonschema is imported lazily by the schema check (skipped for a document that passed
    # before, fpl_verify/schema_cache.py); its import compiles annotations (typing): no file text
    import jsonschema  # noqa: F401
    import sympy.parsing.sympy_parser as sympy_parser

    called: list[str] = []

    import dataclasses

    def wire(name, original):
        def f(*args, **kwargs):
            caller = sys._getframe(1).f_code.co_filename
            # the import system, and the stdlib's dataclass machinery building a class's
            # __init__ (a module imported lazily defines dataclasses): no file text
            if caller.startswith("<frozen importlib") or caller == dataclasses.__file__:
                return original(*args, **kwargs)
            called.append(name)
            raise Tripped(name)
        return f

    saved = [(builtins, "eval"), (builtins, "exec"), (builtins, "compile"), (os, "system"),
             (os, "popen"), (subprocess, "Popen"), (sympy_parser, "parse_expr")]
    originals = [(obj, name, getattr(obj, name)) for obj, name in saved]
    for obj, name, value in originals:
        setattr(obj, name, wire(f"{getattr(obj, '__name__', obj)}.{name}", value))
    try:
        yield called
    finally:
        for obj, name, value in originals:
            setattr(obj, name, value)


def _parse_guarded(text):
    """parse(text) under the tripwires: the expression, or None when refused (BadInput).
    Any other exception, or a tripwire, fails the test."""
    with tripwires() as called:
        try:
            e = parse(text, SYMS)
        except BadInput as exc:
            assert str(exc) and "\n" not in str(exc), repr(str(exc))
            e = None
    assert not called, (text, called)
    return e


def _check_accepted(text, e):
    assert isinstance(e, sp.Basic)
    assert e.free_symbols <= set(SYMS.values()), (text, e.free_symbols)
    # every name in the text is declared, a function or a constant
    names = _names_in(text)
    assert names <= set(SYMS) | RESERVED, (text, names)
    # what was accepted prints back into the grammar and parses again, to itself
    assert parse(to_text(e), SYMS) == e, (text, to_text(e))


def _names_in(text: str) -> set[str]:
    import re

    return set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", re.sub(r"\d+\.?\d*[eE][+-]?\d+", "", text)))


TOKENS = ["x1", "x2", "u", "w", "zz", "x3", "X1", "pi", "E", "I", "e", "1", "0", "2.5", ".5",
          "1e3", "1e-3", "1e999", "9" * 45, "+", "-", "*", "/", "^", "**", "(", ")", ",",
          "sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh", "min", "max", "eval",
          "exec", "__import__", "os", ".", "system", "'", '"', ";", "lambda", ":", "[", "]",
          "{", "}", "=", "==", "<", "!", "@", "#", "\\", "\x00", "\u00e9", "\u202e", "\n",
          "import", "open", "Symbol", "sympify", "__class__", "if", "else", *SHADOWING,
          "_lambda1", "_z0", "oo", "zoo", "nan", "S", "N", "O", "Q", "gamma", "beta"]


@settings(max_examples=400, deadline=None)
@given(st.lists(st.sampled_from(TOKENS), max_size=25),
       st.lists(st.sampled_from(["", " ", "  ", "\t"]), min_size=25, max_size=25))
def test_random_token_sequences(tokens, spaces):
    text = "".join(t + s for t, s in zip(tokens, spaces))
    e = _parse_guarded(text)
    if e is not None:
        _check_accepted(text, e)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=80))
def test_random_strings(text):
    e = _parse_guarded(text)
    if e is not None:
        _check_accepted(text, e)


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_random_expressions_from_the_fuzzer(data):
    """The fuzzer's expression generator (mostly well-formed soups of the grammar)."""
    text = fuzz_files._random_expression(fuzz_files.DataChooser(data), ["x1", "x2", "u"])
    e = _parse_guarded(text)
    if e is not None:
        _check_accepted(text, e)


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(["car", "ducted_fan", "duffing"]), st.data())
def test_a_model_renamed_to_shadowing_names_is_the_same_model(example, data):
    """A declared name of an example renamed (everywhere) to one the machinery uses or
    prints itself: refused as a clash, or exactly the same dynamics, numerically (numpy
    and the numba kernels' source) and symbolically."""
    import numpy as np

    from fpl_verify.files import problem_from_dict
    from fpl_verify.simulate import generated_source

    text = (Path(__file__).parents[1] / "examples" / f"{example}.json").read_text()
    base = problem_from_dict(json.loads(text))
    doc = json.loads(text)
    old = data.draw(st.sampled_from(fuzz_files._declared_names(doc)))
    new = data.draw(st.sampled_from(fuzz_files.SHADOWING + list(SHADOWING)))
    try:
        p = problem_from_dict(fuzz_files._rename_everywhere(doc, old, new))
    except BadInput as exc:  # the new name clashes with another declared one
        assert new in _names_in(text) or new in RESERVED, (old, new, str(exc))
        return
    rng = np.random.default_rng(0)
    X, U = base.domain.sample(rng, 40), base.input_box.sample(rng, 40)
    np.testing.assert_allclose(p.rhs(X, U), base.rhs(X, U), rtol=1e-12, atol=1e-12)
    ren = dict(zip(p.states + p.inputs, base.states + base.inputs))
    assert tuple(e.xreplace(ren) for e in p.f) == base.f
    args = [("x", p.states), ("u", p.inputs)]
    assert generated_source("rhs_into", args, p.f) == generated_source(
        "rhs_into", [("x", base.states), ("u", base.inputs)], base.f)


def test_injection_strings_never_run(tmp_path):
    marker = tmp_path / MARKER
    for text in fuzz_files.injections(marker) + fuzz_files.GARBAGE:
        e = _parse_guarded(text)
        if e is not None:  # a few garbage strings are valid expressions ("0^0", "sin(x1)")
            _check_accepted(text, e)
    assert not marker.exists()
    for text in fuzz_files.injections(marker):
        assert _parse_guarded(text) is None, text


@pytest.mark.parametrize("text", [
    "x1/1e-300/1e-300",          # a coefficient of 10^600 (lambdify: int too large for a float)
    "(x1 + 1)*1e300*1e300",      # a number times a sum: sympy multiplies it out
    "((2*x1)^64)^64",            # 2^4096, computed exactly before any check
    "((((2*x1)^64)^64)^64)^64",  # a 5-million-digit integer
    "(-8)^(1/3)",                # 2*(-1)^(1/3): not real
    "sqrt(-x1^2)",               # I*|x1|
    "(-2)^x1",
    "0^-1",
])
def test_out_of_range_and_non_real_are_refused(text):
    assert _parse_guarded(text) is None


@pytest.mark.parametrize("text, value", [("(x1 - x1)^0", 1), ("exp(1)*x1", sp.E * x1)])
def test_constants_sympy_makes(text, value):
    e = _parse_guarded(text)
    assert e == value
    assert parse(to_text(e), SYMS) == e


def test_numbers_beyond_the_range_of_a_double_are_refused():
    for v in (1e-320, 5e-324, 10**400, -(10**301)):
        with pytest.raises(BadInput):
            parse(v, SYMS)
    assert parse(1e300, SYMS) == exact_value(1e300)  # the double, exactly


# --- numbers across magnitudes: the one rule, or a refusal ----------------------------------

_EDGE_SPELLINGS = ["1.7976931348623157e308", "1.7976931348623158e308", "1.7976931348623159e308",
                   "179769313486231580793728971405301e276", "5e-324", "2e-324", "3e-324",
                   "2.4703282292062328e-324", "2.2250738585072014e-308", "1e-300", "1e300",
                   "0.99999999999999999999e-300", "1.0000000000000000001e300", "0e999", "0.0"]


@st.composite
def _spellings(draw):
    if draw(st.booleans()):
        return draw(st.sampled_from(_EDGE_SPELLINGS))
    digits = draw(st.text(alphabet="0123456789", min_size=1, max_size=25))
    point = draw(st.integers(0, len(digits)))
    mantissa = digits[:point] + ("." + digits[point:] if point < len(digits) else "")
    if draw(st.booleans()):  # a spelling JSON takes too: no leading zeros, digits after '.'
        head = str(int(digits[:point] or "0"))
        tail = digits[point:]
        mantissa = head + ("." + tail if tail else "")
    return f"{mantissa}e{draw(st.integers(-345, 330))}"


@settings(max_examples=400, deadline=None)
@given(_spellings(), st.booleans())
def test_literals_across_magnitudes(text, negative):
    """A literal is its double exactly, within 1e-300..1e300; else refused (never inf,
    never a nonzero turned 0, never an approximation)."""
    text = ("-" if negative else "") + text
    try:
        e = parse(text, SYMS)
    except BadInput:
        v = float(text)
        mantissa, _, exponent = text.lower().lstrip("-").partition("e")
        textual = abs(int(exponent)) > 300 or len(mantissa) > 40  # the grammar's text limits
        assert textual or math.isinf(v) or not (1e-300 <= abs(v) <= 1e300) or v == 0 and \
            any(c in "123456789" for c in mantissa), text
        return
    v = float(text)
    assert e == exact_value(v), text
    assert v == 0 or 1e-300 <= abs(v) <= 1e300


@settings(max_examples=400, deadline=None)
@given(_spellings(), st.booleans())
def test_file_numbers_across_magnitudes(text, negative):
    """A JSON number is its double, or refused naming its path (json alone reads 1e999
    as inf and 1e-999 as 0)."""
    from fpl_verify.files import loads_strict

    text = ("-" if negative else "") + text
    try:
        json.loads(text)
    except ValueError:
        return  # not a JSON number at all (a leading zero, '.5'): not this test's business
    try:
        obj = loads_strict('{"box": {"lo": [0, ' + text + ']}}')
    except BadInput as exc:
        assert exc.path == "$.box.lo[1]", str(exc)
        v = float(text)
        assert math.isinf(v) or v == 0, text
        return
    v = obj["box"]["lo"][1]
    assert v == float(text) and math.isfinite(v)
    assert v != 0 or not any(c in "123456789" for c in text.lower().partition("e")[0])


# --- the file loaders under mutated files ---------------------------------------------------


@pytest.fixture(scope="session")
def seeds(tmp_path_factory):
    """The example files (and a duffing LQR policy with its certificate, made by
    ``fpl-verify check --certificate``) in a scratch directory: {name: (kind, path)}."""
    return fuzz_files.prepare(tmp_path_factory.mktemp("robustness"))


def _certificate_seed(seeds):
    names = [n for n, (kind, _) in seeds.items() if kind == "certificate"]
    if not names:
        pytest.skip("no certificate: `fpl-verify check --certificate` did not verify the duffing "
                    "LQR policy and proofs/ holds none")
    return names[0]


def _load(kind: str, path: Path):
    """The loader of ``kind``: the object, or the BadInput it raised."""
    from fpl_verify.files import load_any

    try:
        k, obj = load_any(path)
        if k == "certificate":
            from fpl_verify.certificate import load_certificate

            obj = load_certificate(path)
        if k == "reach certificate":
            from fpl_verify.verifier import load_reach_certificate

            obj = load_reach_certificate(path)
        return obj
    except BadInput as exc:
        return exc


def _validate(path: Path, capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    code = cli.main(["validate", str(path)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _check_mutated(seeds, name, data, capsys, kind=None):
    seed_kind, seed_path = seeds[name]
    marker = seed_path.parent / MARKER
    text = seed_path.read_text()
    mkind, raw = fuzz_files.mutate(text, fuzz_files.DataChooser(data), marker, kind)
    case = seed_path.with_name(f"case.{seed_path.name}")
    case.write_bytes(raw)
    with tripwires() as called:
        loaded = _load(seed_kind, case)
    assert not called, called
    code, out, err = _validate(case, capsys)
    assert "Traceback" not in err and "Traceback" not in out
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if isinstance(loaded, BadInput):
        assert code == 3, (mkind, code, err[-600:])
        assert len(lines) == 1, (mkind, err[-600:])
        assert out == ""
    else:
        assert code == 0, (mkind, code, err[-600:])
        assert f"valid {seed_kind}" in out
    assert not marker.exists(), mkind


SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                       HealthCheck.too_slow])


@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_mutated_car_problem(seeds, data, capsys):
    _check_mutated(seeds, "car.json", data, capsys)


@settings(max_examples=40, **SETTINGS)
@given(data=st.data())
def test_mutated_ducted_fan_problem(seeds, data, capsys):
    _check_mutated(seeds, "ducted_fan.json", data, capsys)


@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_mutated_car_policy(seeds, data, capsys):
    _check_mutated(seeds, "car.policy.json", data, capsys)


@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_mutated_embedded_policy(seeds, data, capsys):
    """car.policy.json with its problem embedded: mutations reach the problem loader."""
    _check_mutated(seeds, "car_embedded.policy.json", data, capsys)


@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_mutated_certificate(seeds, data, capsys):
    _check_mutated(seeds, _certificate_seed(seeds), data, capsys)


@settings(max_examples=30, **SETTINGS)
@given(data=st.data())
def test_mutated_shipped_proof(seeds, data, capsys):
    """The certificates shipped in proofs/ (copied with examples/, so that their relative
    references resolve)."""
    names = sorted(n for n in seeds if n.startswith("proofs/") and seeds[n][0] == "certificate")
    if not names:
        pytest.skip("proofs/ holds no certificate")
    _check_mutated(seeds, data.draw(st.sampled_from(names)), data, capsys)


@settings(max_examples=40, **SETTINGS)
@given(data=st.data())
def test_mutated_reach_certificate(seeds, data, capsys):
    """The reach certificate shipped in proofs/ (validate checks schema, hashes, states,
    settings and the cover tree; it never integrates)."""
    names = sorted(n for n in seeds if seeds[n][0] == "reach certificate")
    if not names:
        pytest.skip("proofs/ holds no reach certificate")
    _check_mutated(seeds, data.draw(st.sampled_from(names)), data, capsys)


@pytest.mark.parametrize("kind", fuzz_files.MUTATION_KINDS)
def test_every_mutation_kind_on_every_seed(seeds, kind, capsys):
    """Each mutation kind at least a few times on each seed (deterministic seeds)."""
    for name in sorted(seeds):
        ch = fuzz_files.RandomChooser(zlib.crc32(f"{name} {kind}".encode()))
        _check_mutated_with(seeds, name, ch, capsys, kind)


def _check_mutated_with(seeds, name, ch, capsys, kind):
    seed_kind, seed_path = seeds[name]
    marker = seed_path.parent / MARKER
    mkind, raw = fuzz_files.mutate(seed_path.read_text(), ch, marker, kind)
    case = seed_path.with_name(f"case.{seed_path.name}")
    case.write_bytes(raw)
    loaded = _load(seed_kind, case)
    code, out, err = _validate(case, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    if isinstance(loaded, BadInput):
        assert code == 3 and len(lines) == 1, (name, mkind, code, err[-600:])
    else:
        assert code == 0, (name, mkind, code, err[-600:])
    assert not marker.exists()


@settings(max_examples=25, **SETTINGS)
@given(data=st.data())
def test_rebound_certificate_is_rechecked_never_crashes(seeds, data, capsys):
    """The policy a certificate proves is mutated and the hashes updated: recheck re-proves
    it and answers with a verdict line (0, 1), a refusal (3) or a solver failure (4); a
    VERIFIED survives sampling of the four obligations."""
    name = _certificate_seed(seeds)
    cert_path = seeds[name][1]
    marker = cert_path.parent / MARKER
    _, raw = fuzz_files.rebind(cert_path, fuzz_files.DataChooser(data), marker)
    case = cert_path.with_name(f"case.{cert_path.name}")
    case.write_bytes(raw)
    capsys.readouterr()
    code = cli.main(["recheck", str(case)])
    cap = capsys.readouterr()
    assert code in (0, 1, 3, 4), (code, cap.out, cap.err)
    assert "Traceback" not in cap.err and "internal error" not in cap.err, cap.err
    assert len(cap.out.strip().splitlines()) == 1 and cap.out.startswith(str(case)), cap.out
    if code == 0:
        assert fuzz_files.spot_check(case) is None
    assert not marker.exists()


@pytest.mark.parametrize("edit", ["ragged P", "huge P", "huge center", "huge integer"])
def test_certificate_numbers_refused(seeds, capsys, edit):
    """Found by the fuzzer: these were internal errors (exit 4)."""
    name = _certificate_seed(seeds)
    cert_path = seeds[name][1]
    d = json.loads(cert_path.read_text())
    if edit == "ragged P":
        d["V"]["P"][0].append(1.0)
    elif edit == "huge P":
        d["V"]["P"][0][1] = d["V"]["P"][1][0] = 1e308
    elif edit == "huge center":
        d["V"]["center"][0] = 1e308
    else:
        d["box"]["hi"][0] = 10**400
    case = cert_path.with_name(f"case.{cert_path.name}")
    case.write_text(json.dumps(d))
    for argv in (["validate", str(case)], ["recheck", str(case)]):
        capsys.readouterr()
        code = cli.main(argv)
        cap = capsys.readouterr()
        assert code == 3, (edit, argv, cap.out, cap.err)
        assert "internal error" not in cap.err


def test_unreadable_and_endless_problem_paths_are_refused(seeds, tmp_path, capsys):
    """A policy naming /proc/self/pagemap (reports size 0, reads fail or never end) or a
    device: refused in one line, without reading without bound."""
    d = json.loads(seeds["car.policy.json"][1].read_text())
    for target in ("/proc/self/pagemap", "/dev/zero", "/dev/null", str(tmp_path)):
        d["problem"]["path"] = target
        f = tmp_path / "p.policy.json"
        f.write_text(json.dumps(d))
        code, out, err = _validate(f, capsys)
        assert code == 3 and len(err.strip().splitlines()) == 1, (target, err)


def test_subprocess_never_shows_a_traceback(seeds, tmp_path):
    """A few mutated files through a real `python -m fpl_verify validate`."""
    ch = fuzz_files.RandomChooser(7)
    for i, name in enumerate(["car.json", "car.policy.json", "car.json"]):
        kind, seed_path = seeds[name]
        _, raw = fuzz_files.mutate(seed_path.read_text(), ch, tmp_path / MARKER,
                                   ["injection", "bytes", "nest"][i])
        case = seed_path.with_name(f"sub{i}.{seed_path.name}")
        case.write_bytes(raw)
        r = subprocess.run([sys.executable, "-m", "fpl_verify", "validate", str(case)],
                           capture_output=True, text=True, timeout=120,
                           env={k: v for k, v in os.environ.items() if k != "FPL_VERIFY_DEBUG"})
        assert r.returncode in (0, 3), r.stderr
        assert "Traceback" not in r.stderr
        if r.returncode == 3:
            assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / MARKER).exists()


# --- a solver crash or timeout during check / recheck -------------------------------------------


@pytest.fixture()
def bound_certificate(seeds, tmp_path):
    """A copy of the duffing certificate with its policy and problem, in tmp_path."""
    name = _certificate_seed(seeds)
    src = seeds[name][1]
    for f in ("duffing.json", "duffing_long.json", "duffing.policy.json"):
        shutil.copy(src.parent / f, tmp_path / f)
    shutil.copy(src, tmp_path / "proof.json")
    return tmp_path / "proof.json"


def _patch_backend(monkeypatch, behaviour):
    """Every backend's procedure crashes, or answers unknown after a timeout."""
    from fpl_verify.solvers import base
    from fpl_verify.solvers.query import UNKNOWN, Answer

    def crash(self, query, delta, timeout):
        raise RuntimeError("simulated solver crash")

    def timed_out(self, query, delta, timeout):
        return Answer(UNKNOWN, self.name, reason=f"timeout after {timeout:g} s")

    fn = crash if behaviour == "crash" else timed_out
    for cls in _subclasses(base.Backend):
        if "_solve" in vars(cls):
            monkeypatch.setattr(cls, "_solve", fn)


def _subclasses(cls):
    out = []
    for c in cls.__subclasses__():
        out += [c] + _subclasses(c)
    return out


def _load_backends():
    from fpl_verify.verifier import get_backend_guarded

    get_backend_guarded("codac")  # imports the backend module (and its class)


@pytest.mark.parametrize("behaviour", ["crash", "timeout"])
def test_recheck_solver_failure_is_exit_4(bound_certificate, monkeypatch, capsys, behaviour):
    _load_backends()
    capsys.readouterr()
    assert cli.main(["recheck", str(bound_certificate)]) == 0  # the real proof holds
    _patch_backend(monkeypatch, behaviour)
    for argv in (["recheck", str(bound_certificate)],
                 ["check", "--certificate", str(bound_certificate)]):
        capsys.readouterr()
        code = cli.main(argv)
        cap = capsys.readouterr()
        assert code == 4, (argv, behaviour, cap.out, cap.err)
        assert "VERIFIED" not in cap.out.replace("NOT VERIFIED", "")
        assert "Traceback" not in cap.err


@pytest.mark.parametrize("behaviour", ["crash", "timeout"])
def test_check_solver_failure_is_never_a_verdict(bound_certificate, monkeypatch, capsys,
                                                 behaviour):
    """check POLICY: a crash is exit 4 (one stderr line); a timeout is exit 4 too
    (SOLVER TIMEOUT), never a verdict."""
    _load_backends()
    policy = bound_certificate.parent / "duffing.policy.json"
    _patch_backend(monkeypatch, behaviour)
    capsys.readouterr()
    code = cli.main(["check", str(policy), "--samples", "0", "--searches", "0", "--quiet"])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    if behaviour == "crash":
        assert code == 4, (code, cap.out, cap.err)
        assert len(cap.err.strip().splitlines()) == 1
    else:
        assert code == 4, (code, cap.out, cap.err)
        assert not cap.out.startswith(("VERIFIED", "FALSIFIED")), cap.out


@pytest.mark.parametrize("backend", ["codac", "z3"])
def test_real_timeouts_are_never_a_verdict(bound_certificate, capsys, backend):
    """No mock: a timeout of 1e-9 s per query. recheck: UNKNOWN, exit 4; check POLICY:
    SOLVER TIMEOUT, exit 4, neither VERIFIED nor FALSIFIED."""
    capsys.readouterr()
    code = cli.main(["recheck", str(bound_certificate), "--timeout", "1e-9",
                     "--backend", backend])
    cap = capsys.readouterr()
    assert code == 4, (cap.out, cap.err)
    assert "UNKNOWN" in cap.out and "timeout" in cap.out
    policy = bound_certificate.parent / "duffing.policy.json"
    code = cli.main(["check", str(policy), "--samples", "0", "--searches", "0", "--quiet",
                     "--timeout", "1e-9", "--backend", backend])
    cap = capsys.readouterr()
    assert code == 4, (code, cap.out, cap.err)
    assert not cap.out.startswith(("VERIFIED", "FALSIFIED")), cap.out


@pytest.mark.parametrize("step", [1e-320, 5e-324])
def test_subnormal_steps_are_refused(seeds, tmp_path, capsys, step):
    """Found by the fuzzer: an MPC step of 1e-320 validated, then falsify crashed on
    ceil(horizon / step) = ceil(inf) (exit 4); 5e-324 / 4 is 0; a --step of 1e-320 too."""
    d = json.loads(seeds["car_embedded.policy.json"][1].read_text())
    d["problem"]["mpc"]["step"] = step
    f = tmp_path / "tiny.policy.json"
    f.write_text(json.dumps(d))
    code, _, err = _validate(f, capsys)
    assert code == 3 and "$.problem.mpc.step" in err, err
    capsys.readouterr()
    code = cli.main(["falsify", str(seeds["car.policy.json"][1]), "--step", "1e-320",
                     "--quiet"])
    assert code == 3, capsys.readouterr().err
