"""dReal 4: delta-complete satisfiability (``CheckSatisfiability(formula, delta)``).

dReal answers unsat (a proof: its interval arithmetic is outward rounded) or
delta-sat with a box: a candidate, not a real solution (the constraints hold
only weakened by delta). ``import dreal`` needs libibex 2.7.4, nlopt, Clp,
CoinUtils and BLAS/LAPACK from dReal's own Ubuntu packages
(``curl -fsSL https://raw.githubusercontent.com/dreal/dreal4/master/setup/ubuntu/22.04/install.sh
| sudo bash``, then ``pip install dreal``); where it does not import,
:meth:`DRealBackend.available` says why and the toolkit works without it.

Constants: dReal folds constant expressions in double arithmetic, so a
non-dyadic rational (1/10) is not written as a number: it becomes a fresh
variable boxed by the two doubles around it, as does pi (sound for unsat, and
the box is delta-sat anyway). Min/Max/Abs map to dReal's min/max/abs. dReal
runs in a child process so that the timeout holds and a crash of native code
becomes unknown.

Points where an expression is undefined (sqrt, log of a negative number, division by
zero) are dropped by dReal's interval contractors, as by codac: right for a query's own
constraints only; what a proof rests on is proven defined first
(:mod:`fpl_verify.definedness`).
"""

from __future__ import annotations

import math
import time
from functools import reduce

from fpl_verify.expr import fold

from .base import (
    Backend,
    constants_in_range,
    enclose,
    exact_exponent,
    finite_box,
    functions_used,
    powers_ok,
    run_isolated,
    sqrt_depth,
)
from .query import CANDIDATE, UNKNOWN, UNSAT, Answer, Query

SUPPORTED = {"min", "max", "abs", "sin", "cos", "tan", "exp", "log", "tanh", "sqrt", "pi",
             "fractional power"}


def _dreal():
    import dreal

    return dreal


def dreal_formula(query: Query):
    """``(variables, formula)`` in dReal's terms (bounds and constant enclosures included)."""
    dr = _dreal()
    xs = [dr.Variable(f"x{i}") for i in range(len(query.variables))]  # by position
    index = dict(zip(query.variables, xs))
    side = []
    constants: dict[tuple[float, float], object] = {}

    def enclosed(lo: float, hi: float):
        if lo == hi:
            return dr.Expression(lo)
        key = (lo, hi)
        if key not in constants:
            c = dr.Variable(f"fpl_c{len(constants)}")
            constants[key] = c
            side.extend([c >= lo, c <= hi])
        return dr.Expression(constants[key])

    def number(v):
        return enclosed(*enclose(v))

    def power(base, exponent):
        r = exact_exponent(exponent)
        k = sqrt_depth(r)
        if k is None:  # accepts() refuses these
            raise ValueError(f"power {r} is not p/2^k")
        for _ in range(k):  # x^(p/2^k) = (sqrt^k x)^p, defined for x >= 0
            base = dr.sqrt(base)
        p = int(r * 2**k)
        if p == 0:
            return dr.Expression(1.0)
        b = reduce(lambda u, v: u * v, [base] * abs(p))
        return b if p > 0 else 1.0 / b

    ops = {
        "add": lambda *a: reduce(lambda p, q: p + q, a),
        "mul": lambda *a: reduce(lambda p, q: p * q, a),
        "pow": power,
        "sin": dr.sin,
        "cos": dr.cos,
        "tan": dr.tan,
        "exp": dr.exp,
        "log": dr.log,
        "sqrt": dr.sqrt,
        "tanh": dr.tanh,
        "abs": dr.abs,
        "min": dr.min,
        "max": dr.max,
        "pi": lambda: enclosed(math.pi, math.nextafter(math.pi, 4.0)),  # math.pi < pi
    }
    parts = []
    for x, lo, hi in zip(xs, query.lower, query.upper):
        parts += [x >= enclose(lo)[0], x <= enclose(hi)[1]]
    for con in query.constraints:
        e = fold(con.expr, lambda s: dr.Expression(index[s]), number, ops)
        # strict relations relaxed to non-strict: sound for unsat; delta-sat regardless
        if con.relation in ("<=", "<"):
            parts.append(e <= 0)
        elif con.relation in (">=", ">"):
            parts.append(e >= 0)
        else:
            parts.append(e == 0)
    return xs, dr.And(*(parts + side))


def _run(query: Query, delta: float) -> dict:
    """The dReal call (in the child process); plain data out."""
    dr = _dreal()
    xs, formula = dreal_formula(query)
    config = dr.Config()
    config.precision = delta
    box = dr.CheckSatisfiability(formula, config)
    if box is None:
        return {"status": UNSAT}
    intervals = [(box[x].lb(), box[x].ub()) for x in xs]
    return {"status": CANDIDATE, "box": tuple(intervals),
            "point": tuple(box[x].mid() for x in xs)}


class DRealBackend(Backend):
    """dReal 4 where it imports (sound unsat; delta-sat candidates)."""

    name = "dreal"
    sound = True

    def __init__(self, *, isolate: bool = True):
        self.isolate = isolate

    @classmethod
    def available(cls) -> tuple[bool, str]:
        try:
            dr = _dreal()
        except Exception as exc:  # ImportError, or OSError for a missing libibex.so
            return False, (f"dReal does not import ({type(exc).__name__}: {exc}); it needs "
                           "libibex 2.7.4 etc. from dReal's Ubuntu packages, then "
                           "`pip install dreal`")
        return True, f"dreal {getattr(dr, '__version__', '?')}"

    def accepts(self, query: Query) -> str | None:
        extra = functions_used(query) - SUPPORTED
        if extra:
            return f"dReal backend cannot express {', '.join(sorted(extra))}"
        if not query.variables:
            return "the query has no variables"
        return powers_ok(query) or finite_box(query) or constants_in_range(query)

    def _solve(self, query: Query, delta: float, timeout: float) -> Answer:
        start = time.perf_counter()
        try:
            if self.isolate:
                out = run_isolated(_run, (query, delta), timeout, grace=0.0)
            else:
                out = _run(query, delta)
        except TimeoutError:
            return Answer(UNKNOWN, self.name, reason=f"timeout after {timeout:g} s",
                          stats={"seconds": time.perf_counter() - start})
        stats = {"seconds": time.perf_counter() - start}
        if out["status"] == UNSAT:
            return Answer(UNSAT, self.name, reason="dReal: unsat", stats=stats)
        return Answer(CANDIDATE, self.name, point=out["point"], box=out["box"],
                      reason=f"dReal: delta-sat (delta = {delta:g})", stats=stats)
