"""z3: exact nonlinear real arithmetic (nlsat) for polynomial queries.

The query is translated exactly: every constant is its exact rational (a
Python float bound is its exact double; 1/10 stays 1/10), ``Min``/``Max``/``Abs``
become if-then-else, integer powers become products, strict relations stay
strict. A sat model is an exact real solution (``stats['real_point']`` True
unless a division by zero hides in it); unsat is a proof.

Queries with sin, cos, tan, exp, log, tanh, sqrt, pi or fractional powers
are refused (:meth:`Z3Backend.accepts` says which operation): z3 has no sound
theory for them here, and replacing sin by a Taylor polynomial without a
remainder bound is unsound (DESIGN.md section 4). Use codac or cvc5 for those.

Division (a negative integer power) is SMT-LIB's total ``/``: ``g/0`` is an unspecified
value that z3 may choose. At a point where a divisor vanishes that can only add
solutions (a candidate whose point is not ``real_point``), never remove one, so an
unsat stays a proof about the points where the query is defined. That every divisor of
what a proof rests on is nonzero on B is an obligation of its own
(:mod:`fpl_verify.definedness`), asked before any other.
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
    exact,
    exact_exponent,
    functions_used,
    is_finite,
    real_point,
)
from .query import CANDIDATE, UNKNOWN, UNSAT, Answer, Query


def _z3():
    import z3

    return z3


def z3_terms(query: Query, ctx=None):
    """``(variables, assertions)`` as z3 terms in context ``ctx`` (bounds included)."""
    z3 = _z3()
    # named by position: z3 identifies constants by name, and two of a query's symbols may
    # share one (a user's state and an internal Dummy); see fpl_verify.expr
    xs = [z3.Real(f"x{i}", ctx) for i in range(len(query.variables))]
    index = dict(zip(query.variables, xs))

    def number(v):
        q = exact(v)
        return z3.RealVal(f"{q.numerator}/{q.denominator}", ctx)

    def power(base, exponent):
        exponent = exact_exponent(exponent)
        if not exponent.is_Integer:
            raise ValueError(f"z3 backend: fractional power {exponent}")
        k = int(exponent)
        if k == 0:
            return z3.RealVal(1, ctx)
        p = _int_power(base, abs(k))
        return p if k > 0 else z3.RealVal(1, ctx) / p

    ops = {
        "add": lambda *a: z3.Sum(*a) if len(a) > 2 else a[0] + a[1],
        "mul": lambda *a: reduce(lambda p, q: p * q, a),
        "pow": power,
        "abs": lambda a: z3.If(a >= 0, a, -a),
        "min": lambda a, b: z3.If(a <= b, a, b),
        "max": lambda a, b: z3.If(a >= b, a, b),
    }
    assertions = []
    for x, lo, hi in zip(xs, query.lower, query.upper):
        if is_finite(lo):  # an infinite bound is no constraint
            assertions.append(x >= number(lo))
        if is_finite(hi):
            assertions.append(x <= number(hi))
    for con in query.constraints:
        e = fold(con.expr, index.__getitem__, number, ops)
        zero = z3.RealVal(0, ctx)
        rel = con.relation
        if rel == "<=":
            assertions.append(e <= zero)
        elif rel == "<":
            assertions.append(e < zero)
        elif rel == ">=":
            assertions.append(e >= zero)
        elif rel == ">":
            assertions.append(e > zero)
        else:
            assertions.append(e == zero)
    return xs, assertions


def _int_power(base, k: int):
    """base**k (k >= 1) by repeated squaring, as products (nlsat's native form)."""
    result = None
    square = base
    while k:
        if k & 1:
            result = square if result is None else result * square
        k >>= 1
        if k:
            square = square * square
    return result


def model_value(v) -> tuple[float, Fraction | None]:
    """A z3 model value as (float, exact Fraction or None for an irrational algebraic)."""
    z3 = _z3()
    if z3.is_rational_value(v):
        q = Fraction(v.numerator_as_long(), v.denominator_as_long())
        return float(q), q
    if z3.is_algebraic_value(v):
        approx = v.approx(20)
        return float(Fraction(approx.numerator_as_long(), approx.denominator_as_long())), None
    return float(Fraction(str(v).rstrip('?'))), None  # never sympify solver text


class Z3Backend(Backend):
    """Exact and sound for polynomial queries; refuses transcendental ones."""

    name = "z3"
    sound = True

    def __init__(self, *, logic: str | None = "QF_NRA"):
        self.logic = logic

    @classmethod
    def available(cls) -> tuple[bool, str]:
        try:
            z3 = _z3()
        except Exception as exc:
            return False, f"z3-solver does not import: {exc}"
        return True, f"z3 {z3.get_version_string()}"

    def accepts(self, query: Query) -> str | None:
        extra = functions_used(query) - POLYNOMIAL_EXTRAS
        if extra:
            return (f"z3 takes polynomial queries only (with min/max/abs); this one uses "
                    f"{', '.join(sorted(extra))}, which z3 cannot bound soundly: use codac "
                    f"or cvc5")
        return None

    def _solve(self, query: Query, delta: float, timeout: float) -> Answer:
        z3 = _z3()
        start = time.perf_counter()
        ctx = z3.Context()
        xs, assertions = z3_terms(query, ctx)
        solver = z3.SolverFor(self.logic, ctx=ctx) if self.logic else z3.Solver(ctx=ctx)
        solver.set("timeout", max(1, int(timeout * 1000)))
        solver.add(*assertions)
        result = solver.check()
        seconds = time.perf_counter() - start
        stats = {"seconds": seconds}
        if result == z3.unsat:
            return Answer(UNSAT, self.name, reason="z3: unsat", stats=stats)
        if result == z3.sat:
            model = solver.model()
            values = [model_value(model.eval(x, model_completion=True)) for x in xs]
            point = tuple(f for f, _ in values)
            exact_point = [q for _, q in values]
            stats["real_point"] = _is_real_solution(query, point, exact_point)
            stats["exact_point"] = all(q is not None for q in exact_point)
            return Answer(CANDIDATE, self.name, point=point,
                          box=tuple((p, p) for p in point),
                          reason="z3: sat (an exact model)", stats=stats)
        why = solver.reason_unknown()
        if "timeout" in why or "canceled" in why:
            why = f"timeout after {timeout:g} s ({why})"
        return Answer(UNKNOWN, self.name, reason=f"z3: {why}", stats=stats)


def _is_real_solution(query: Query, point, exact_point) -> bool:
    """Exact check where the model is rational; z3's own model otherwise (an algebraic
    model is exact too: it is a solution unless it divides by zero)."""
    if all(q is not None for q in exact_point):
        sub = {s: sp.Rational(q.numerator, q.denominator)
               for s, q in zip(query.variables, exact_point)}
        for con in query.constraints:
            v = con.expr.xreplace(sub)
            if not v.is_Rational:  # zoo / nan: a division by zero
                return False
            if not con.holds(v):  # exact comparison with zero
                return False
        return True
    has_division = any(isinstance(n, sp.Pow) and n.exp.is_negative
                       for c in query.constraints for n in sp.preorder_traversal(c.expr))
    return True if not has_division else real_point(query, point)
