"""The whitelist expression parser: grammar, exactness, limits, round trip."""

from __future__ import annotations

from fractions import Fraction

import pytest
import sympy as sp
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from fpl_verify.errors import BadInput
from fpl_verify.expr import DOUBLE_MAX, MAX_DEPTH, exact_value, parse, to_text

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
        ("0.1*x", x * sp.Rational(3602879701896397, 2**55)),  # the double 0.1, exactly
        ("1e-3", sp.Rational(*Fraction(1e-3).as_integer_ratio())),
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
    try:
        e = parse(text, SYMS)
    except BadInput as exc:
        # The grammar's documented limit: an exact constant whose fraction needs more than
        # 300 digits is refused, e.g. (3e-2)^24 (3e-2 is the double's exact fraction).
        assert "out of range" in str(exc), (text, str(exc))
        assume(False)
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


# --- the number rule: a literal is the double nearest its spelling, exactly ---------------

NEAR_SIMPLE = ["10.0000001", "0.33333333", "2.718281828459045", "3.14159265358979",
               repr(1 / 7), "0.1", "1e-3", "9.999999999999999e+299", "1.0000000000000002",
               "12345678901234567891", "4251e-6"]


@pytest.mark.parametrize("text", NEAR_SIMPLE)
def test_literal_is_its_exact_double(text):
    want = sp.Rational(*Fraction(float(text)).as_integer_ratio())
    assert parse(text, SYMS) == want
    assert parse(f"{text}*x", SYMS) == want * x
    assert exact_value(float(text)) == want
    # the same number given as a JSON float
    assert parse(float(text), SYMS) == want
    # nothing is snapped to a nearby simple number
    assert parse(text, SYMS) not in (10, sp.Rational(1, 3), sp.E, sp.pi, sp.Rational(1, 7))


def test_exact_value_rule():
    assert exact_value(10**20 + 1) == int(float(10**20 + 1))  # a JSON integer: its double
    assert exact_value(sp.Float(0.1)) == exact_value(0.1)
    assert exact_value(sp.Rational(1, 3)) == sp.Rational(1, 3)
    assert exact_value(5e-324) == sp.Rational(1, 2**1074)
    assert exact_value(DOUBLE_MAX) == sp.Integer(int(DOUBLE_MAX))
    for bad in (float("inf"), float("-inf"), float("nan"), 10**400, -(10**309)):
        with pytest.raises(BadInput):
            exact_value(bad)
    for bad in (True, "1", None):
        with pytest.raises(TypeError):
            exact_value(bad)


@pytest.mark.parametrize("text, fragment", [
    ("1e309", "out of range"),
    ("17976931348623159e292", "beyond the double range"),
    ("9999999999e300", "beyond the double range"),
    ("0.000000000000000000000000000001e-300", "underflows to 0"),
    ("0.0001e-300", "out of range"),  # a subnormal: below the 1e-300 limit
    ("1e301*x", "out of range"),
    ("1e300*10*x", "out of range"),
    ("1e-300/10*x", "out of range"),
])
def test_literals_beyond_the_range(text, fragment):
    with pytest.raises(BadInput) as info:
        parse(text, SYMS)
    assert fragment in str(info.value)


def test_range_limits_are_the_doubles_themselves():
    assert parse("1e300", SYMS) == exact_value(1e300)
    assert parse("-1e-300*x", SYMS) == -exact_value(1e-300) * x


_doubles = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e300,
                     max_value=1e300).filter(lambda v: v == 0 or abs(v) >= 1e-300)


@settings(max_examples=300, deadline=None)
@given(_doubles, _doubles)
def test_numbers_round_trip_exactly(a, b):
    """What to_text writes reads back as the very same rational (doubles, products of
    doubles, quotients): a certificate's V must round-trip exactly."""
    for e in (exact_value(a) * x + exact_value(b), exact_value(a) * exact_value(b) * x,
              x / 3 + exact_value(a) / 7):
        try:
            text = to_text(e)
        except ValueError:
            continue
        try:
            back = parse(text, SYMS)
        except BadInput:  # a product out of the grammar's range: refused, never changed
            continue
        assert back == e, (e, text)
