"""The whitelist expression parser: grammar, exactness, limits, round trip."""

from __future__ import annotations

import pytest
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from fpl_verify.errors import BadInput
from fpl_verify.expr import MAX_DEPTH, parse, to_text

x, y = sp.symbols("x y", real=True)
SYMS = {"x": x, "y": y}


@pytest.mark.parametrize(
    "text, expected",
    [
        ("x + 2*y", x + 2 * y),
        ("-x^2", -(x**2)),
        ("x^2^3", x**8),  # right associative
        ("x**2", x**2),
        ("2^-1", sp.Rational(1, 2)),
        ("0.1*x", x / 10),  # decimals stay exact
        ("1e-3", sp.Rational(1, 1000)),
        ("sin(x)*cos(y) - tan(x)", sp.sin(x) * sp.cos(y) - sp.tan(x)),
        ("exp(x) + log(y) + sqrt(x) + tanh(y) + abs(x)",
         sp.exp(x) + sp.log(y) + sp.sqrt(x) + sp.tanh(y) + sp.Abs(x)),
        ("min(x, y, 3) + max(x, -1)", sp.Min(x, y, 3) + sp.Max(x, -1)),
        ("2*pi", 2 * sp.pi),
        ("(x + y) / (x - y)", (x + y) / (x - y)),
    ],
)
def test_grammar(text, expected):
    assert sp.simplify(parse(text, SYMS) - expected) == 0


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("__import__('os').system('true')", "unexpected character"),
        ("open", "unknown symbol 'open'"),
        ("x.real", "unexpected character '.'"),
        ("lambda: 1", "unexpected character ':'"),
        ("z + 1", "unknown symbol 'z'"),
        ("sin(x, y)", "one argument"),
        ("max(x)", "two or more"),
        ("x +", "expected a number"),
        ("(x", "expected ')'"),
        ("x y", "unexpected 'y'"),
        ("1/0", "division by the constant zero"),
        ("x^1000", "exceeds"),
        ("1e400", "out of range"),
        ("((((10^64)^64)^64)^64)", "out of range"),
        ("log(-2)", "non-positive"),
        ("", "empty"),
        ("(" * (MAX_DEPTH + 5) + "x" + ")" * (MAX_DEPTH + 5), "nested deeper"),
        ("x" + "+x" * 30000, "longer than"),
    ],
)
def test_refused(text, fragment):
    with pytest.raises(BadInput) as info:
        parse(text, SYMS)
    assert fragment in str(info.value)


def test_numbers_and_types():
    assert parse(3, SYMS) == 3
    assert parse(0.5, SYMS) == sp.Rational(1, 2)
    for bad in (None, True, [1], {"a": 1}, float("nan"), float("inf")):
        with pytest.raises(BadInput):
            parse(bad, SYMS)


_atoms = st.sampled_from(["x", "y", "2", "0.5", "pi", "3e-2"])


@st.composite
def _expressions(draw, depth=0):
    if depth > 3 or draw(st.booleans()):
        return draw(_atoms)
    kind = draw(st.sampled_from(["bin", "fn", "neg", "pow", "minmax"]))
    a = draw(_expressions(depth + 1))
    if kind == "bin":
        op = draw(st.sampled_from(["+", "-", "*"]))
        return f"({a} {op} {draw(_expressions(depth + 1))})"
    if kind == "fn":
        return f"{draw(st.sampled_from(['sin', 'cos', 'exp', 'tanh', 'abs']))}({a})"
    if kind == "neg":
        return f"-{a}"
    if kind == "pow":
        return f"({a})^{draw(st.integers(0, 4))}"
    return f"{draw(st.sampled_from(['min', 'max']))}({a}, {draw(_expressions(depth + 1))})"


@settings(max_examples=150, deadline=None)
@given(_expressions())
def test_round_trip(text):
    e = parse(text, SYMS)
    back = parse(to_text(e), SYMS)
    if back == e:
        return
    # sympy may re-associate (e.g. distribute -1 over a sum): compare as functions
    f, g = (sp.lambdify((x, y), v, modules="math") for v in (e, back))
    for point in ((0.3, -1.7), (1.1, 0.4), (-2.5, 2.2)):
        try:
            a = f(*point)
        except (ValueError, OverflowError, ZeroDivisionError):
            continue
        assert abs(a - g(*point)) <= 1e-9 * max(1.0, abs(a)), (text, to_text(e))


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="xy0123456789.+-*/^(),e sincomaxpl_'\"[]{};:", max_size=60))
def test_random_text_never_crashes(text):
    try:
        e = parse(text, SYMS)
    except BadInput:
        return
    assert isinstance(e, sp.Basic)
    assert e.free_symbols <= {x, y}
