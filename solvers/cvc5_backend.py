"""cvc5: nonlinear real arithmetic with transcendental functions.

Polynomial queries (with Min/Max/Abs as if-then-else) run in logic QF_NRA
(cylindrical algebraic coverings: complete, a sat model is an exact real
algebraic point). Queries with sin, cos, tan, exp, pi run in QF_NRAT
(incremental linearisation): unsat is a proof, unknown is common and
legitimate, and a sat model there is treated as a candidate whose point is
checked in floating point (``stats['real_point']``). sqrt, log, tanh and
fractional powers are rewritten exactly (a fresh variable with its defining
equation, or through exp). Constants are exact rationals.

Undefined points: ``g/0`` is SMT-LIB's total division (an unspecified value: it can add
candidates, never remove a solution); ``sqrt(g)``, ``log(g)`` and ``g^(p/q)`` are defined
by equations with no solution where g is out of range (g < 0, g <= 0), so those points
are dropped, as codac drops them, and ``tan`` is cvc5's (``sin/cos``, total in the same
way). Right for a query's own constraints only: the verifier first proves every such g
in range wherever a certificate's queries meet it (:mod:`fpl_verify.definedness`).

cvc5 runs in a child process (:func:`~.base.run_isolated`): ``tlimit-per``
is set to the timeout, but cvc5 overshot it up to three-fold here, so the
child is also stopped from outside.
"""

from __future__ import annotations

import time
from fractions import Fraction
from functools import reduce

import sympy as sp

from fpl_verify.expr import fold

from .base import (
    POLYNOMIAL_EXTRAS,
    Backend,
    constants_in_range,
    exact,
    exact_exponent,
    functions_used,
    is_finite,
    run_isolated,
)
from .query import CANDIDATE, UNKNOWN, UNSAT, Answer, Query

SUPPORTED = POLYNOMIAL_EXTRAS | {"sin", "cos", "tan", "exp", "log", "tanh", "sqrt", "pi",
                                 "fractional power"}
TRANSCENDENTAL = {"sin", "cos", "tan", "exp", "log", "tanh", "pi"}


def _cvc5():
    import cvc5

    return cvc5


class _Builder:
    """sympy -> cvc5 terms, with auxiliary variables and their defining assertions."""

    def __init__(self, tm, query: Query):
        cvc5 = _cvc5()
        self.K = cvc5.Kind
        self.tm = tm
        self.real = tm.getRealSort()
        # named by position (as in every backend), never by the user's names
        self.xs = [tm.mkConst(self.real, f"x{i}") for i in range(len(query.variables))]
        self.index = dict(zip(query.variables, self.xs))
        self.side: list = []  # defining assertions of auxiliary variables
        self.aux = 0

    def num(self, v):
        q = exact(v)
        return self.tm.mkReal(f"{q.numerator}/{q.denominator}")

    def mk(self, kind, *args):
        return self.tm.mkTerm(kind, *args)

    def fresh(self, stem: str):
        self.aux += 1
        return self.tm.mkConst(self.real, f"fpl_{stem}{self.aux}")

    def power(self, base, exponent: sp.Rational):
        K = self.K
        exponent = exact_exponent(exponent)
        if exponent.is_Integer:
            k = int(exponent)
            if k == 0:
                return self.num(1)
            p = self.product(base, abs(k))
            return p if k > 0 else self.mk(K.DIVISION, self.num(1), p)
        # r = base^(p/q) with base >= 0:  r >= 0 and r^q = base^p (exact)
        p, q = int(exponent.p), int(exponent.q)
        r = self.fresh("pow")
        zero = self.num(0)
        self.side += [self.mk(K.GEQ, base, zero), self.mk(K.GEQ, r, zero)]
        rq = self.product(r, q)
        if p > 0:
            self.side.append(self.mk(K.EQUAL, rq, self.product(base, p)))
        else:
            self.side.append(self.mk(K.EQUAL, self.mk(K.MULT, rq, self.product(base, -p)),
                                     self.num(1)))
        return r

    def product(self, base, k: int):
        return base if k == 1 else self.mk(self.K.MULT, *([base] * k))

    def sqrt(self, a):
        K = self.K
        s = self.fresh("sqrt")
        zero = self.num(0)
        self.side += [self.mk(K.GEQ, s, zero), self.mk(K.EQUAL, self.mk(K.MULT, s, s), a)]
        return s

    def log(self, a):
        lg = self.fresh("log")
        self.side.append(self.mk(self.K.EQUAL, self.mk(self.K.EXPONENTIAL, lg), a))
        return lg

    def tanh(self, a):
        K = self.K
        e2 = self.mk(K.EXPONENTIAL, self.mk(K.MULT, self.num(2), a))
        one = self.num(1)
        return self.mk(K.DIVISION, self.mk(K.SUB, e2, one), self.mk(K.ADD, e2, one))

    def ite(self, cond, a, b):
        return self.mk(self.K.ITE, cond, a, b)

    def term(self, e: sp.Expr):
        K = self.K
        ops = {
            "add": lambda *a: self.mk(K.ADD, *a),
            "mul": lambda *a: reduce(lambda p, q: self.mk(K.MULT, p, q), a),
            "pow": self.power,
            "sin": lambda a: self.mk(K.SINE, a),
            "cos": lambda a: self.mk(K.COSINE, a),
            "tan": lambda a: self.mk(K.TANGENT, a),
            "exp": lambda a: self.mk(K.EXPONENTIAL, a),
            "log": self.log,
            "sqrt": self.sqrt,
            "tanh": self.tanh,
            "abs": lambda a: self.ite(self.mk(K.GEQ, a, self.num(0)), a, self.mk(K.NEG, a)),
            "min": lambda a, b: self.ite(self.mk(K.LEQ, a, b), a, b),
            "max": lambda a, b: self.ite(self.mk(K.GEQ, a, b), a, b),
            "pi": self.tm.mkPi,
        }
        return fold(e, self.index.__getitem__, self.num, ops)


_KINDS = {"<=": "LEQ", "<": "LT", ">=": "GEQ", ">": "GT", "==": "EQUAL"}


def _value(term, tm) -> tuple[float, bool]:
    """A cvc5 model value as (float, exact) where exact means rational."""
    if term.isRealValue():
        q = Fraction(term.getRealValue())
        return float(q), True
    if term.isRealAlgebraicNumber():
        return _algebraic(term, tm), False
    return float(Fraction(str(term))), False  # never sympify solver text


def _algebraic(term, tm) -> float:
    """The root of the defining polynomial inside the isolating interval, by exact
    bisection (cvc5's interval is coarse, e.g. (5/4, 3/2) for sqrt 2)."""
    K = _cvc5().Kind
    lo = Fraction(term.getRealAlgebraicNumberLowerBound().getRealValue())
    hi = Fraction(term.getRealAlgebraicNumberUpperBound().getRealValue())
    try:
        poly = term.getRealAlgebraicNumberDefiningPolynomial(tm.mkVar(tm.getRealSort(), "w"))
    except RuntimeError:
        return float((lo + hi) / 2)

    def ev(t, x: Fraction) -> Fraction:
        k = t.getKind()
        if k in (K.CONST_RATIONAL, K.CONST_INTEGER):
            return Fraction(t.getRealValue())
        if k == K.VARIABLE:
            return x
        kids = [ev(ch, x) for ch in t]
        if k == K.ADD:
            return sum(kids, Fraction(0))
        if k == K.MULT:
            return reduce(lambda a, b: a * b, kids, Fraction(1))
        if k == K.SUB:
            return kids[0] - sum(kids[1:], Fraction(0))
        if k == K.NEG:
            return -kids[0]
        raise ValueError(f"unexpected kind {k} in a defining polynomial")

    try:
        f_lo = ev(poly, lo)
        if f_lo == 0 or (f_lo > 0) == (ev(poly, hi) > 0):
            return float((lo + hi) / 2)  # no sign change to follow
        for _ in range(70):
            mid = (lo + hi) / 2
            f_mid = ev(poly, mid)
            if f_mid == 0:
                return float(mid)
            if (f_mid > 0) == (f_lo > 0):
                lo, f_lo = mid, f_mid
            else:
                hi = mid
    except (ValueError, RuntimeError):
        pass
    return float((lo + hi) / 2)


def _run(query: Query, timeout: float) -> dict:
    """The cvc5 call itself (runs in the child process); returns plain data."""
    cvc5 = _cvc5()
    tm = cvc5.TermManager()
    solver = cvc5.Solver(tm)
    transcendental = bool(functions_used(query) & TRANSCENDENTAL)
    solver.setLogic("QF_NRAT" if transcendental else "QF_NRA")
    solver.setOption("produce-models", "true")
    solver.setOption("tlimit-per", str(max(1, int(timeout * 1000))))
    b = _Builder(tm, query)
    K = cvc5.Kind
    for x, lo, hi in zip(b.xs, query.lower, query.upper):
        if is_finite(lo):  # an infinite bound is no constraint
            solver.assertFormula(b.mk(K.GEQ, x, b.num(lo)))
        if is_finite(hi):
            solver.assertFormula(b.mk(K.LEQ, x, b.num(hi)))
    zero = b.num(0)
    for con in query.constraints:
        solver.assertFormula(b.mk(getattr(K, _KINDS[con.relation]), b.term(con.expr), zero))
    for side in b.side:
        solver.assertFormula(side)
    result = solver.checkSat()
    out = {"logic": "QF_NRAT" if transcendental else "QF_NRA"}
    if result.isUnsat():
        out["status"] = UNSAT
    elif result.isSat():
        values = [_value(solver.getValue(x), tm) for x in b.xs]
        out["status"] = CANDIDATE
        out["point"] = tuple(v for v, _ in values)
        out["exact"] = all(e for _, e in values)
    else:
        out["status"] = UNKNOWN
        out["why"] = str(result.getUnknownExplanation())
    return out


class Cvc5Backend(Backend):
    """Sound unsat; polynomial queries complete (QF_NRA), transcendental ones often unknown."""

    name = "cvc5"
    sound = True

    def __init__(self, *, isolate: bool = True):
        self.isolate = isolate

    @classmethod
    def available(cls) -> tuple[bool, str]:
        try:
            cvc5 = _cvc5()
        except Exception as exc:
            return False, f"cvc5 does not import ({exc}); pip install cvc5"
        return True, f"cvc5 {getattr(cvc5, '__version__', '?')}"

    def accepts(self, query: Query) -> str | None:
        extra = functions_used(query) - SUPPORTED
        if extra:
            return f"cvc5 backend cannot express {', '.join(sorted(extra))}"
        # cvc5's arithmetic is exact, but its transcendental reasoning and our float
        # model checks are not made for constants no double holds: refused (UNKNOWN)
        return constants_in_range(query)

    def _solve(self, query: Query, delta: float, timeout: float) -> Answer:
        start = time.perf_counter()
        try:
            if self.isolate:
                out = run_isolated(_run, (query, timeout), timeout, grace=1.0)
            else:
                out = _run(query, timeout)
        except TimeoutError:
            return Answer(UNKNOWN, self.name, reason=f"timeout after {timeout:g} s "
                          "(cvc5 stopped from outside)",
                          stats={"seconds": time.perf_counter() - start})
        stats = {"seconds": time.perf_counter() - start, "logic": out["logic"]}
        if out["status"] == UNSAT:
            return Answer(UNSAT, self.name, reason="cvc5: unsat", stats=stats)
        if out["status"] == CANDIDATE:
            point = out["point"]
            polynomial = out["logic"] == "QF_NRA"
            if polynomial and not _has_division(query):
                # a QF_NRA model is an exact real (algebraic) solution
                stats["real_point"] = True
            stats["exact_point"] = out["exact"]
            return Answer(CANDIDATE, self.name, point=point, box=tuple((p, p) for p in point),
                          reason="cvc5: sat" + ("" if polynomial else
                                                " (transcendental: model checked in floats)"),
                          stats=stats)
        why = out.get("why", "")
        if "TIMEOUT" in why.upper():
            why = f"timeout after {timeout:g} s"
        return Answer(UNKNOWN, self.name, reason=f"cvc5: unknown ({why})", stats=stats)


def _has_division(query: Query) -> bool:
    return any(isinstance(n, sp.Pow) and n.exp.is_negative
               for c in query.constraints for n in sp.preorder_traversal(c.expr))
