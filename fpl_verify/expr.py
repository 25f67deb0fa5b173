"""The expression grammar of model and policy files, and its whitelist parser.

Text from a file never reaches ``eval``, ``exec``, ``sympify`` or ``parse_expr``:
it is tokenised and parsed here by recursive descent into sympy objects built
from a fixed set of constructors.

Grammar (``^`` and ``**`` both mean power and bind right to left)::

    expr   := term (('+' | '-') term)*
    term   := unary (('*' | '/') unary)*
    unary  := ('+' | '-') unary | power
    power  := atom (('^' | '**') unary)?
    atom   := NUMBER | NAME | FUNC '(' expr (',' expr)* ')' | '(' expr ')'
    NUMBER := digits ['.' digits] [('e' | 'E') ['+' | '-'] digits]
    NAME   := a declared symbol, or the constant ``pi``
    FUNC   := sin cos tan exp log sqrt abs tanh (one argument), min max (two or more)

Numbers: every numeric literal (and every number of a file, see
:func:`exact_value`) means the IEEE double nearest its decimal spelling
(Python's ``float(text)``), taken as that double's EXACT binary value: ``0.1``
is 3602879701896397/36028797018963968, ``10.0000001`` is not 10, nothing is
"recognised" (no nsimplify). All arithmetic on them is then exact rational
arithmetic, so the model the backends see is exactly the one the file spells.
A literal that overflows a double, or a nonzero one that underflows to 0, is
refused. Limits keep a hostile file from exhausting memory or the stack:
length, nesting depth, node count and exponent size.
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Callable, Mapping
from fractions import Fraction

import sympy as sp

from .errors import BadInput

MAX_TEXT_LENGTH = 20_000
MAX_DEPTH = 60
MAX_NODES = 20_000
MAX_INT_EXPONENT = 64
MAX_DECIMAL_EXPONENT = 300
MAX_DIGITS = 40  # digits of one number literal

UNARY_FUNCTIONS: dict[str, Callable[[sp.Expr], sp.Expr]] = {
    "sin": sp.sin,
    "cos": sp.cos,
    "tan": sp.tan,
    "exp": sp.exp,
    "log": sp.log,
    "sqrt": sp.sqrt,
    "abs": sp.Abs,
    "tanh": sp.tanh,
}
VARIADIC_FUNCTIONS: dict[str, Callable[..., sp.Expr]] = {"min": sp.Min, "max": sp.Max}
CONSTANTS = {"pi": sp.pi}
RESERVED = set(UNARY_FUNCTIONS) | set(VARIADIC_FUNCTIONS) | set(CONSTANTS)

_TOKEN = re.compile(
    r"\s*(?:(?P<num>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)"
    r"|(?P<name>[A-Za-z_][A-Za-z0-9_]*)"
    r"|(?P<op>\*\*|[-+*/^(),]))"
)
NAME_PATTERN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")


def check_name(name: object, what: str = "symbol") -> str:
    """A declarable symbol name: an identifier that is not a function or constant."""
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise BadInput(f"{what} name {name!r} is not an identifier (letters, digits, _)")
    if name in RESERVED:
        raise BadInput(f"{what} name {name!r} is reserved (a function or constant)")
    return name


# --- the name boundary -----------------------------------------------------------------
# A file's names are identifiers (NAME_PATTERN) and become sympy Symbols of that name.
# Two rules keep them from colliding with anything internal:
# * every symbol the toolkit introduces itself (chord slopes, shell variables) is a
#   ``private_symbols`` Dummy, which equals no Symbol whatever the names, so no
#   substitution can mistake a user's symbol for it (a file can spell ``_lambda0``);
# * code printed from sympy trees (lambdify, the numba kernels, SMT-LIB, the solvers'
#   variables) never prints a user's name: arguments are placeholders (lambdify with
#   dummify, ``<arg>_<i>`` in the kernels) and solver variables are named by position,
#   so a state named ``e``, ``E``, ``lambda``, ``gamma`` or ``numpy`` means just itself.


def private_symbols(stem: str, count: int, **assumptions) -> tuple[sp.Dummy, ...]:
    """``count`` fresh internal symbols ``stem0, stem1, ...``: sympy Dummies, unequal to
    every symbol a file declares (and to every other Dummy)."""
    return tuple(sp.Dummy(f"{stem}{i}", **assumptions) for i in range(count))


def _tokenize(text: str) -> list[tuple[str, str, int]]:
    tokens = []
    pos = 0
    text = text.rstrip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            bad = text[pos:].lstrip()[:1]
            raise BadInput(f"unexpected character {bad!r} at column {pos + 1}")
        kind = m.lastgroup
        tokens.append((kind, m.group(kind), m.start(kind)))
        pos = m.end()
    tokens.append(("end", "", len(text)))
    return tokens


DOUBLE_MAX = 1.7976931348623157e308  # the largest finite double


def exact_value(value: object, what: str = "number") -> sp.Rational:
    """THE rule by which a number enters the model: the exact binary value of a double.

    A Python float (or numpy floating) is its own exact value; a Python int (a JSON
    integer) is first rounded to the nearest double, like any decimal spelling
    (``float(text)``); a sympy Rational is kept, a sympy Float is its exact binary
    value. Infinite, NaN or beyond-the-double-range values raise :class:`BadInput`.
    Never ``nsimplify``, never ``Rational(repr(x))``: 10.0000001 stays 10.0000001."""
    if isinstance(value, sp.Basic):
        if value.is_Rational:
            return value
        if value.is_Float:
            if not value.is_finite:
                raise BadInput(f"{what} {value} is not finite")
            return sp.Rational(value)  # the mpf's exact binary value
        raise TypeError(f"{what}: expected a number, got {value!r}")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{what}: expected a number, got {type(value).__name__}")
    try:
        d = float(value)  # an int rounds to nearest (OverflowError beyond the range)
    except OverflowError:
        raise BadInput(f"{what} {_short(value)} is beyond the double range "
                       f"(magnitude above {DOUBLE_MAX!r})") from None
    if math.isnan(d):
        raise BadInput(f"{what} is NaN")
    if math.isinf(d):
        raise BadInput(f"{what} {_short(value)} is not finite (beyond the double range)")
    p, q = Fraction(d).as_integer_ratio()
    return sp.Integer(p) if q == 1 else sp.Rational(p, q)


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 30 else text[:14] + "..." + text[-10:]


def is_double(r: sp.Rational) -> bool:
    """Whether a rational is exactly a (finite) double."""
    p, q = int(r.p), int(r.q)
    if q & (q - 1):  # not a power of two
        return False
    try:
        return Fraction(p / q) == Fraction(p, q)  # int / int is correctly rounded
    except OverflowError:
        return False


def _number(text: str) -> sp.Rational:
    mantissa, _, exponent = text.lower().partition("e")
    if exponent and abs(int(exponent)) > MAX_DECIMAL_EXPONENT:
        raise BadInput(f"number {text!r} is out of range")
    if len(mantissa) > MAX_DIGITS:
        raise BadInput(f"number {text!r} has too many digits")
    d = float(text)
    if math.isinf(d):
        raise BadInput(f"number {text!r} is beyond the double range")
    if d == 0 and any(ch in "123456789" for ch in mantissa):
        raise BadInput(f"number {text!r} underflows to 0 as a double")
    return _number_check(exact_value(d), f"number {text!r}")


def _in_range(c: sp.Expr) -> bool:
    """A number within 1e-300..1e300 in magnitude that is a double, or whose numerator
    and denominator are within 1e300 too (``((2/3)^64)^10`` is about 1e-113 but has
    a 306-digit denominator; the double nearest 1e-300 has a 316-digit one)."""
    if not c.is_Number or c == 0:
        return True
    if not (LIMIT_SMALL <= abs(c) <= LIMIT_LARGE):
        return False
    if not c.is_Rational:
        return True
    return (abs(c.p) <= LIMIT_LARGE and c.q <= LIMIT_LARGE) or is_double(c)


def _bounded(e: sp.Expr, col: int, distributed: bool = False) -> sp.Expr:
    """Refuse numeric sub-results outside the range of a double (no giant integers):
    a number, a product's numeric coefficient (``x/1e-300/1e-300`` is ``10^600 x``), and
    with ``distributed`` (a number times a sum, which sympy multiplies out) the
    coefficient of every term."""
    terms = e.args if distributed and e.is_Add else (e,)
    for t in terms:
        c = t.as_coeff_Mul()[0] if t.is_Mul else t
        if not _in_range(c):
            raise BadInput(f"constant near column {col + 1} is out of range (its magnitude "
                           "or its exact fraction's numerator or denominator beyond 1e300)")
    return e


def _number_check(value: sp.Expr, what: str) -> sp.Expr:
    if not _in_range(value):
        raise BadInput(f"{what} is out of range (magnitude beyond 1e300 or below 1e-300)")
    return value


# the doubles nearest 1e300 and 1e-300, exactly (so that the literals 1e300 and 1e-300
# themselves are in range)
LIMIT_LARGE = sp.Rational(*Fraction(1e300).as_integer_ratio())
LIMIT_SMALL = sp.Rational(*Fraction(1e-300).as_integer_ratio())


class _Parser:
    def __init__(self, text: str, symbols: Mapping[str, sp.Expr]):
        self.tokens = _tokenize(text)
        self.i = 0
        self.symbols = symbols
        self.depth = 0
        self.nodes = 0

    def peek(self) -> tuple[str, str, int]:
        return self.tokens[self.i]

    def take(self) -> tuple[str, str, int]:
        tok = self.tokens[self.i]
        self.i += 1
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise BadInput(f"expression has more than {MAX_NODES} tokens")
        return tok

    def expect(self, op: str) -> None:
        kind, value, col = self.take()
        if value != op or kind != "op":
            found = value or "end of text"
            raise BadInput(f"expected {op!r} at column {col + 1}, found {found!r}")

    def enter(self) -> None:
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise BadInput(f"expression is nested deeper than {MAX_DEPTH}")

    def parse(self) -> sp.Expr:
        e = self.expr()
        kind, value, col = self.peek()
        if kind != "end":
            raise BadInput(f"unexpected {value!r} at column {col + 1}")
        return e

    def expr(self) -> sp.Expr:
        self.enter()
        e = self.term()
        while self.peek()[1] in ("+", "-") and self.peek()[0] == "op":
            op = self.take()[1]
            rhs = self.term()
            e = _bounded(e + rhs if op == "+" else e - rhs, self.peek()[2])
        self.depth -= 1
        return e

    def term(self) -> sp.Expr:
        e = self.unary()
        while self.peek()[1] in ("*", "/") and self.peek()[0] == "op":
            op = self.take()[1]
            rhs = self.unary()
            if op == "/" and rhs == 0:
                raise BadInput("division by the constant zero")
            spread = (e.is_Number and rhs.is_Add) or (rhs.is_Number and e.is_Add)
            e = _bounded(e * rhs if op == "*" else e / rhs, self.peek()[2], spread)
        return e

    def unary(self) -> sp.Expr:
        kind, value, _ = self.peek()
        if kind == "op" and value in ("+", "-"):
            self.take()
            self.enter()
            e = self.unary()
            self.depth -= 1
            return -e if value == "-" else e
        return self.power()

    def power(self) -> sp.Expr:
        base = self.atom()
        kind, value, col = self.peek()
        if kind == "op" and value in ("^", "**"):
            self.take()
            self.enter()
            exponent = self.unary()
            self.depth -= 1
            if exponent.is_Integer and abs(int(exponent)) > MAX_INT_EXPONENT:
                raise BadInput(
                    f"integer exponent {exponent} at column {col + 1} exceeds {MAX_INT_EXPONENT}"
                )
            if base == 0 and exponent.is_Number and exponent < 0:  # 0^0 = 1 (as IEEE pow)
                raise BadInput(f"0 raised to a negative power at column {col + 1}")
            # a numeric base, or the coefficient sympy splits off ((2 x)^64 = 2^64 x^64):
            # refused before the exact power is computed (it could have millions of digits)
            coeff = base.as_coeff_Mul()[0] if base.is_Mul else base
            if coeff.is_Number and exponent.is_Number and coeff != 0:
                if abs(float(exponent) * math.log(abs(float(coeff)))) > 690:
                    raise BadInput(f"power at column {col + 1} is out of range")
            return _bounded(sp.Pow(base, exponent), col)
        return base

    def atom(self) -> sp.Expr:
        kind, value, col = self.take()
        if kind == "num":
            return _number(value)
        if kind == "name":
            if value in UNARY_FUNCTIONS or value in VARIADIC_FUNCTIONS:
                return self.call(value, col)
            if value in CONSTANTS:
                return CONSTANTS[value]
            if value not in self.symbols:
                raise BadInput(f"unknown symbol {value!r} at column {col + 1}")
            return self.symbols[value]
        if kind == "op" and value == "(":
            e = self.expr()
            self.expect(")")
            return e
        found = value or "end of text"
        raise BadInput(f"expected a number, a symbol or '(' at column {col + 1}, found {found!r}")

    def call(self, name: str, col: int) -> sp.Expr:
        self.expect("(")
        args = [self.expr()]
        while self.peek()[1] == ",":
            self.take()
            args.append(self.expr())
        self.expect(")")
        if name in UNARY_FUNCTIONS:
            if len(args) != 1:
                raise BadInput(f"{name} takes one argument, got {len(args)} at column {col + 1}")
            if name in ("log", "sqrt") and args[0].is_Number and args[0] <= 0:
                if not (name == "sqrt" and args[0] == 0):
                    raise BadInput(f"{name} of a non-positive constant at column {col + 1}")
            return UNARY_FUNCTIONS[name](args[0])
        if len(args) < 2:
            raise BadInput(f"{name} takes two or more arguments at column {col + 1}")
        return VARIADIC_FUNCTIONS[name](*args)


def parse(text: object, symbols: Mapping[str, sp.Expr]) -> sp.Expr:
    """Parse one expression of the grammar; ``symbols`` maps the declared names.

    Raises :class:`BadInput` (without a file or path; callers add them).
    """
    if not isinstance(text, str):
        if isinstance(text, bool) or not isinstance(text, (int, float)):
            raise BadInput(f"expected an expression string or a number, got {type(text).__name__}")
        value = exact_value(text)
        return _number_check(value, f"number {_short(text)}")
    if len(text) > MAX_TEXT_LENGTH:
        raise BadInput(f"expression is longer than {MAX_TEXT_LENGTH} characters")
    if not text.strip():
        raise BadInput("expression is empty")
    e = _Parser(text, symbols).parse()
    if e.has(sp.zoo, sp.oo, -sp.oo, sp.nan):
        raise BadInput("expression evaluates to an infinity or NaN")
    # sympy simplifies sqrt(-x^2) to I*|x| and (-8)^(1/3) to 2*(-1)^(1/3): not real
    if e.has(sp.I) or any(p.base.is_Number and p.base < 0 and not p.exp.is_Integer
                          for p in e.atoms(sp.Pow)):
        raise BadInput("expression is not real (an even root or a fractional power of a "
                       "negative number)")
    return e


def as_expr(value: object) -> sp.Expr:
    """A sympy object or a Python number as a sympy expression; text is refused.

    The one door from Python values into sympy: ``sympify`` would parse a string,
    and text must only ever go through :func:`parse`.
    """
    if isinstance(value, sp.Basic):
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return parse(value, {})
    raise TypeError(f"expected a sympy expression or a number, got {type(value).__name__} "
                    "(parse text with fpl_verify.expr.parse)")


# --- printing back into the grammar ------------------------------------------------

_PRINT_NAMES = {
    sp.sin: "sin",
    sp.cos: "cos",
    sp.tan: "tan",
    sp.exp: "exp",
    sp.log: "log",
    sp.Abs: "abs",
    sp.tanh: "tanh",
    sp.Min: "min",
    sp.Max: "max",
}


_CHUNK = 15  # digits per chunk: below 10^15 < 2^53, so every chunk literal is exact
_BASE = "1e15"  # a double exactly (10^15 < 2^53)


def _integer_text(n: int) -> str:
    """An integer in literals that are exact doubles (a literal means its double): as
    such when it is a double, else Horner form in 1e15 (``(a*1e15 + b)``)."""
    r = sp.Integer(n)
    if abs(n) <= 2**53:
        return str(n)
    if is_double(r):
        return repr(float(n))
    digits = str(abs(n))
    head = len(digits) % _CHUNK or _CHUNK
    text = digits[:head]
    for i in range(head, len(digits), _CHUNK):
        text = f"({text}*{_BASE} + {int(digits[i:i + _CHUNK])})"
    return f"(-{text})" if n < 0 else text


def _rational_text(r: sp.Rational) -> str:
    """A rational exactly: a double as its shortest repr (which reads back as that same
    double), else ``(p/q)`` with exact integer texts."""
    if r.is_Integer:
        return _integer_text(int(r))
    if is_double(r):
        return repr(float(r))
    return f"({_integer_text(int(r.p))}/{_integer_text(int(r.q))})"


def _power_text(base: str, n: int) -> str:
    """``base^n`` for an integer exponent beyond MAX_INT_EXPONENT (``x*x*...`` parses to
    one): the base-64 digits of n as nested powers, each literal exponent at most 64."""
    k = abs(n)
    factors, b = [], f"({base})"
    while k:
        k, d = divmod(k, MAX_INT_EXPONENT)
        if d:
            factors.append(f"{b}^({d})")
        b = f"({b}^({MAX_INT_EXPONENT}))"
    text = "(" + "*".join(factors) + ")"
    return text if n > 0 else f"({text})^(-1)"


def to_text(e: sp.Expr) -> str:
    """Print a sympy expression in the file grammar (round-trips through :func:`parse`)."""
    e = as_expr(e)
    if e.is_Symbol:
        return e.name
    if e is sp.pi:
        return "pi"
    if e is sp.E:  # sympy turns exp(1) into the constant E
        return "exp(1)"
    if e.is_Rational:
        return _rational_text(e)
    if e.is_Float:  # its exact binary value (never rounded to a double on the way)
        return _rational_text(exact_value(e))
    if e.is_Add:
        return "(" + " + ".join(to_text(a) for a in e.args) + ")"
    if e.is_Mul:
        return "(" + "*".join(to_text(a) for a in e.args) + ")"
    if e.is_Pow:
        base, exponent = e.args
        if exponent == sp.Rational(1, 2):
            return f"sqrt({to_text(base)})"
        if exponent.is_Integer and abs(int(exponent)) > MAX_INT_EXPONENT:
            return _power_text(to_text(base), int(exponent))
        return f"({to_text(base)})^({to_text(exponent)})"
    for cls, name in _PRINT_NAMES.items():
        if isinstance(e, cls):
            return f"{name}(" + ", ".join(to_text(a) for a in e.args) + ")"
    raise ValueError(f"expression {e} is outside the file grammar")


# --- folding a sympy tree into another algebra (casadi, codac, z3, ...) -------------


def fold(
    e: sp.Expr,
    symbol: Callable[[sp.Symbol], object],
    number: Callable[[sp.Rational | sp.Float], object],
    ops: Mapping[str, Callable[..., object]],
) -> object:
    """Rebuild ``e`` bottom-up with the given leaf and operator callbacks.

    ``ops`` keys: add, mul, pow (base, integer or rational exponent as a sympy
    number), sin, cos, tan, exp, log, sqrt, abs, tanh, min, max (two args),
    and optionally ``pi`` (a leaf). Shared sub-trees are built once.
    """
    cache: dict[sp.Expr, object] = {}

    def go(x: sp.Expr) -> object:
        hit = cache.get(x)
        if hit is not None:
            return hit
        if x.is_Symbol:
            r = symbol(x)
        elif x is sp.pi:
            r = ops["pi"]() if "pi" in ops else number(sp.Float(sp.pi, 30))
        elif x is sp.E:  # exp(1), which sympy evaluates to the constant E
            r = ops["exp"](number(sp.Integer(1)))
        elif x.is_Number:
            r = number(x)
        elif x.is_Add:
            r = ops["add"](*[go(a) for a in x.args])
        elif x.is_Mul:
            r = ops["mul"](*[go(a) for a in x.args])
        elif x.is_Pow:
            base, exponent = x.args
            if exponent == sp.Rational(1, 2) and "sqrt" in ops:
                r = ops["sqrt"](go(base))
            elif exponent.is_Number:
                r = ops["pow"](go(base), exponent)
            else:  # b^e = exp(e log b)
                r = ops["exp"](ops["mul"](go(exponent), ops["log"](go(base))))
        elif isinstance(x, (sp.Min, sp.Max)):
            name = "min" if isinstance(x, sp.Min) else "max"
            args = [go(a) for a in x.args]
            r = args[0]
            for a in args[1:]:
                r = ops[name](r, a)
        else:
            for cls, name in _PRINT_NAMES.items():
                if isinstance(x, cls) and name not in ("min", "max"):
                    r = ops[name](go(x.args[0]))
                    break
            else:
                raise ValueError(f"operation {type(x).__name__} is outside the grammar")
        cache[x] = r
        return r

    return go(as_expr(e))
