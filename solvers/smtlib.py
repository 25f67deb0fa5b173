"""Export a :class:`Query` as an SMT-LIB2 script for external solvers (z3, cvc5, dReal).

The script declares one ``Real`` per variable, asserts its bounds and every
constraint, and ends with ``(check-sat)``: unsat means no point exists.
Everything is exact and portable:

* constants are exact rationals written ``(/ 1.0 10.0)`` (a float bound is its exact
  double), negatives as ``(- ...)``; a query with a constant beyond the double range
  (or nonzero below the smallest double) is refused;
* ``Min``/``Max``/``Abs`` become ``ite`` (arguments bound once with ``let``);
* sin, cos, tan, exp are written as such (cvc5 with QF_NRAT, dReal); tanh through exp;
* pi, sqrt, log and fractional powers become fresh declared constants with
  defining assertions (``pi`` boxed by two rationals around it, ``s >= 0 and
  s*s = e`` for sqrt, ``exp(l) = e`` for log), which is exact for sqrt/log/powers
  and sound (an enclosure) for pi;
* strict relations stay strict.
"""

from __future__ import annotations

import re

import sympy as sp

from .base import OutOfDoubleRange, constants_in_range, exact, exact_exponent, is_finite
from .query import Query

# SMT-LIB reserved words and the theory symbols a solver might predefine.
_RESERVED = {
    "_", "!", "as", "let", "exists", "forall", "match", "par", "assert", "check-sat",
    "declare-fun", "define-fun", "BINARY", "DECIMAL", "HEXADECIMAL", "NUMERAL", "STRING",
    "true", "false", "not", "and", "or", "xor", "ite", "distinct", "abs", "div", "mod",
    "to_real", "to_int", "is_int", "sin", "cos", "tan", "exp", "log", "sqrt", "pi",
    "real", "Real", "Int", "Bool", "min", "max", "pow", "tanh", "sinh", "cosh", "asin",
    "acos", "atan", "atan2", "arcsin", "arccos", "arctan", "e", "exponential", "sine",
    "cosine", "tangent", "rem", "divisible", "power", "root-obj", "euler", "arith",
}
_RESERVED_LOWER = {w.lower() for w in _RESERVED}  # (solvers differ in case rules)
_SIMPLE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_LOGIC = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

# pi lies strictly between these (31 significant digits)
PI_LOW = sp.Rational(3141592653589793238462643383279, 10**30)
PI_HIGH = sp.Rational(3141592653589793238462643383280, 10**30)

_TRANSCENDENTAL = (sp.sin, sp.cos, sp.tan, sp.exp)
_LITERAL = re.compile(r"^(\(- )?(\(/ )?[0-9]+\.0( [0-9]+\.0\))?\)?$")


def _compound(term: str) -> bool:
    """True for a term worth binding once (not a symbol, not a numeral)."""
    return (" " in term or "(" in term) and not _LITERAL.match(term)


def numeral(value) -> str:
    """An exact SMT-LIB real literal: ``3.0``, ``(- 3.0)``, ``(/ 1.0 10.0)``."""
    q = exact(value)
    p, d = abs(q.numerator), q.denominator
    text = f"{p}.0" if d == 1 else f"(/ {p}.0 {d}.0)"
    return f"(- {text})" if q < 0 else text


class _Writer:
    def __init__(self, query: Query):
        self.query = query
        # one distinct SMT-LIB symbol per variable: its own name when that is a plain,
        # unreserved identifier not yet taken (two symbols may share a name: a user's
        # state and an internal Dummy), else a fresh v_<name>_<i>; fpl_ is the prefix of
        # the auxiliary names, never given to a variable
        self.taken: set[str] = set()
        self.names = {}
        for i, s in enumerate(query.variables):
            self.names[s] = self._symbol(s.name, i, self.taken)
            self.taken.add(self.names[s])
        self.aux_decls: list[str] = []
        self.aux_asserts: list[str] = []
        self.cache: dict[sp.Expr, str] = {}
        self.counter = 0
        self.pi_name: str | None = None

    @staticmethod
    def _symbol(name: str, i: int, taken: set[str]) -> str:
        if (_SIMPLE.match(name) and name.lower() not in _RESERVED_LOWER
                and not name.startswith("fpl_") and name not in taken):
            return name
        # (not |name|: SMT-LIB makes |abs| and abs the same symbol)
        safe = re.sub(r"[^A-Za-z0-9_]", "_", name)[:64]
        candidate, k = f"v_{safe}_{i}", 0
        while candidate in taken:
            k += 1
            candidate = f"v_{safe}_{i}_{k}"
        return candidate

    def fresh(self, stem: str) -> str:
        while True:
            self.counter += 1
            name = f"fpl_{stem}{self.counter}"
            if name not in self.taken:
                self.taken.add(name)
                return name

    def declare(self, stem: str) -> str:
        name = self.fresh(stem)
        self.aux_decls.append(f"(declare-fun {name} () Real)")
        return name

    def ite(self, kind: str, a: str, b: str) -> str:
        """min/max/abs with each non-atomic argument bound once by ``let``."""
        binds, names = [], []
        for arg in (a, b) if b is not None else (a,):
            if _compound(arg):
                t = self.fresh("t")
                binds.append(f"({t} {arg})")
                names.append(t)
            else:
                names.append(arg)
        if kind == "abs":
            (u,) = names
            body = f"(ite (>= {u} 0.0) {u} (- {u}))"
        else:
            u, v = names
            op = "<=" if kind == "min" else ">="
            body = f"(ite ({op} {u} {v}) {u} {v})"
        return f"(let ({' '.join(binds)}) {body})" if binds else body

    def term(self, e: sp.Expr) -> str:
        hit = self.cache.get(e)
        if hit is not None:
            return hit
        r = self._term(e)
        self.cache[e] = r
        return r

    def _term(self, e: sp.Expr) -> str:
        if e.is_Symbol:
            return self.names[e]
        if e is sp.pi:
            if self.pi_name is None:
                self.pi_name = self.declare("pi")
                self.aux_asserts.append(f"(assert (< {numeral(PI_LOW)} {self.pi_name}))")
                self.aux_asserts.append(f"(assert (< {self.pi_name} {numeral(PI_HIGH)}))")
            return self.pi_name
        if e is sp.E:  # exp(1), which sympy evaluates to the constant E
            return "(exp 1.0)"
        if e.is_Number:
            return numeral(e)
        if e.is_Add:
            return "(+ " + " ".join(self.term(a) for a in e.args) + ")"
        if e.is_Mul:
            return "(* " + " ".join(self.term(a) for a in e.args) + ")"
        if e.is_Pow:
            return self._power(*e.args)
        if isinstance(e, (sp.Min, sp.Max)):
            kind = "min" if isinstance(e, sp.Min) else "max"
            r = self.term(e.args[0])
            for a in e.args[1:]:
                r = self.ite(kind, r, self.term(a))
            return r
        if isinstance(e, sp.Abs):
            return self.ite("abs", self.term(e.args[0]), None)
        for fn in _TRANSCENDENTAL:
            if isinstance(e, fn):
                return f"({fn.__name__} {self.term(e.args[0])})"
        if isinstance(e, sp.tanh):  # tanh a = (exp(2a) - 1) / (exp(2a) + 1)
            t = self.fresh("t")
            body = f"(/ (- (exp {t}) 1.0) (+ (exp {t}) 1.0))"
            return f"(let (({t} (* 2.0 {self.term(e.args[0])}))) {body})"
        if isinstance(e, sp.log):  # l = log a  <=>  exp(l) = a
            name = self.declare("log")
            self.aux_asserts.append(f"(assert (= (exp {name}) {self.term(e.args[0])}))")
            return name
        raise ValueError(f"operation {type(e).__name__} is outside the query grammar")

    def _power(self, base: sp.Expr, exponent: sp.Expr) -> str:
        b = self.term(base)
        if exponent.is_Number:
            exponent = exact_exponent(exponent)
        if exponent.is_Integer:
            k = int(exponent)
            if k == 0:
                return "1.0"
            if abs(k) == 1:
                prod = b
            elif _compound(b):  # bind a compound base once
                t = self.fresh("t")
                prod = f"(let (({t} {b})) (* " + " ".join([t] * abs(k)) + "))"
            else:
                prod = "(* " + " ".join([b] * abs(k)) + ")"
            return prod if k > 0 else f"(/ 1.0 {prod})"
        if exponent.is_Rational:  # r = b^(p/q), b >= 0:  r >= 0 and r^q = b^p
            p, q = int(exponent.p), int(exponent.q)
            name = self.declare("pow")
            self.aux_asserts.append(f"(assert (>= {b} 0.0))")
            self.aux_asserts.append(f"(assert (>= {name} 0.0))")
            lhs = "(* " + " ".join([name] * q) + ")" if q > 1 else name
            if p > 0:
                rhs = "(* " + " ".join([b] * p) + ")" if p > 1 else b
                self.aux_asserts.append(f"(assert (= {lhs} {rhs}))")
            else:
                bp = "(* " + " ".join([b] * -p) + ")" if p < -1 else b
                self.aux_asserts.append(f"(assert (= (* {lhs} {bp}) 1.0))")
            return name
        # b^e = exp(e log b)
        return self.term(sp.exp(exponent * sp.log(base), evaluate=False))


def to_smt2(query: Query, *, logic: str | None = None) -> str:
    """The query as an SMT-LIB2 script. ``logic`` defaults to QF_NRA for polynomial
    queries (with min/max/abs) and QF_NRAT otherwise (cvc5's name; dReal reads QF_NRA).

    Raises :class:`~.base.OutOfDoubleRange` for a query with a constant beyond the double
    range or nonzero below the smallest double: solvers that read numerals as doubles
    (dReal) would see inf or 0 and could answer unsat wrongly."""
    refused = constants_in_range(query, tiny=True)
    if refused:
        raise OutOfDoubleRange(f"query {query.name!r}: {refused}")
    w = _Writer(query)
    lines_constraints = []
    for con in query.constraints:
        t = w.term(con.expr)
        rel = "=" if con.relation == "==" else con.relation
        lines_constraints.append(f"(assert ({rel} {t} 0.0))")
    transcendental = w.pi_name is not None or any(
        isinstance(n, (*_TRANSCENDENTAL, sp.tanh, sp.log)) or n is sp.E
        for c in query.constraints for n in sp.preorder_traversal(c.expr))
    if logic is None:
        logic = "QF_NRAT" if transcendental else "QF_NRA"
    if not _LOGIC.match(logic):
        raise ValueError(f"logic {logic!r} is not an SMT-LIB symbol")
    name = re.sub(r"[\r\n]+", " ", query.name)
    out = [f"; fpl-verify query: {name}", "; unsat = no point satisfies every constraint",
           f"(set-logic {logic})"]
    for s in query.variables:
        out.append(f"(declare-fun {w.names[s]} () Real)")
    out += w.aux_decls
    for s, lo, hi in zip(query.variables, query.lower, query.upper):
        v = w.names[s]
        if is_finite(lo):  # an infinite bound is no constraint
            out.append(f"(assert (<= {numeral(lo)} {v}))")
        if is_finite(hi):
            out.append(f"(assert (<= {v} {numeral(hi)}))")
    out += w.aux_asserts
    out += lines_constraints
    out += ["(check-sat)", "(exit)"]
    return "\n".join(out) + "\n"
