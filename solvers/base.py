"""The contract every verification backend follows.

A backend answers a :class:`~fpl_verify.solvers.query.Query` ("is there an x
in the box with every constraint true?") with an
:class:`~fpl_verify.solvers.query.Answer`:

* ``unsat``: the backend's procedure proved that no such x exists. Only a
  backend whose ``sound`` flag is true may have its unsat counted as a proof.
* ``candidate``: a point (and a box) where the constraints could not be
  refuted. For the interval and delta-complete backends this is delta-sat, not
  a proof of a real solution; ``stats['real_point']`` says whether the point
  satisfies the constraints when evaluated in floating point.
* ``unknown``: with the reason (timeout, refused query, solver error).

Soundness rule: :meth:`Backend.solve` turns every exception raised by a
backend's procedure into ``unknown``; a backend never answers unsat unless
its procedure proved it.

Shape after cvxpy's conic solver classes and pysmt's solver files (DESIGN.md
section 7): one small class per backend, its package imported lazily in
:meth:`Backend.available`, and a registry (``fpl_verify.solvers``) that lists
the backends with the reason when one cannot load.
"""

from __future__ import annotations

import math
import multiprocessing
import sys
import time
from abc import ABC, abstractmethod
from fractions import Fraction

import sympy as sp

from fpl_verify.errors import BadInput
from fpl_verify.expr import as_expr

from .query import CANDIDATE, UNKNOWN, Answer, Query

DEFAULT_DELTA = 1e-3
DEFAULT_TIMEOUT = 60.0


class Backend(ABC):
    """One decision procedure. Configure it in the constructor, then call :meth:`solve`."""

    name: str = "backend"
    sound: bool = False  # True when an unsat answer is a proof

    @classmethod
    @abstractmethod
    def available(cls) -> tuple[bool, str]:
        """``(True, version text)`` if the backend's package imports, else ``(False, why)``."""

    @abstractmethod
    def accepts(self, query: Query) -> str | None:
        """None if the backend takes this query, else the reason it refuses it."""

    @abstractmethod
    def _solve(self, query: Query, delta: float, timeout: float) -> Answer:
        """The procedure itself (called by :meth:`solve`, which guards it)."""

    @classmethod
    def version(cls) -> str:
        ok, text = cls.available()
        return text if ok else "unavailable"

    def solve(
        self, query: Query, *, delta: float = DEFAULT_DELTA, timeout: float = DEFAULT_TIMEOUT
    ) -> Answer:
        """Answer ``query``. ``delta``: box width (interval backends) or dReal's precision;
        exact backends ignore it. ``timeout``: seconds of wall time (a budget, not a promise
        to the millisecond)."""
        if not (delta > 0 and math.isfinite(delta)):
            raise BadInput(f"delta must be a positive number, got {delta}")
        if not timeout > 0:
            raise BadInput(f"timeout must be positive, got {timeout}")
        start = time.perf_counter()
        refused = self.accepts(query)
        if refused:
            return Answer(UNKNOWN, self.name, reason=f"refused: {refused}")
        try:
            answer = self._solve(query, delta, timeout)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:  # never unsat from a procedure that failed
            answer = Answer(UNKNOWN, self.name, reason=f"{self.name} failed: "
                            f"{type(exc).__name__}: {exc}")
        seconds = time.perf_counter() - start
        stats = dict(answer.stats)
        stats.setdefault("seconds", seconds)
        if answer.status == CANDIDATE and answer.point is not None and "real_point" not in stats:
            stats["real_point"] = real_point(query, answer.point)
        return Answer(answer.status, self.name, seconds, answer.point, answer.box,
                      answer.reason, stats, answer.candidates)


# --- helpers shared by the backends ---------------------------------------------------


DOUBLE_MAX = Fraction(sys.float_info.max)  # the largest finite double, exactly
DOUBLE_TINY = Fraction(math.ulp(0.0))  # the smallest positive (subnormal) double


class OutOfDoubleRange(ValueError):
    """A constant whose magnitude is beyond the largest double: no pair of finite doubles
    encloses it, so an interval or floating-point backend cannot take the query."""


def exact(value) -> Fraction:
    """The exact rational value of a bound or constant: a Python float is its exact
    double, a sympy Rational or Float its exact value (a sympy Float is binary), a
    Python int the integer itself (ints in queries come from the toolkit; file numbers
    went through :func:`fpl_verify.expr.exact_value` before)."""
    if isinstance(value, Fraction):
        return value
    if isinstance(value, bool):
        raise TypeError("a boolean is not a number")
    if isinstance(value, int):
        return Fraction(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{value} is not finite")
        return Fraction(value)
    v = as_expr(value)
    if v.is_Rational:
        return Fraction(int(v.p), int(v.q))
    if v.is_Float:
        if not v.is_finite:
            raise ValueError(f"{v} is not finite")
        r = sp.Rational(v)  # exact binary value of the mpf
        return Fraction(int(r.p), int(r.q))
    raise TypeError(f"{value!r} is not a rational or floating-point number")


def _shown(q: Fraction) -> str:
    """A short text for a (possibly huge) rational: sign, leading digits, magnitude."""
    if q == 0:
        return "0"
    a = abs(q)
    e = len(str(a.numerator)) - len(str(a.denominator))  # 10^e within a factor 10 of a
    lead = float(a / Fraction(10) ** e) if abs(e) < 5000 else 1.0
    while lead >= 10:
        lead, e = lead / 10, e + 1
    while lead < 1:
        lead, e = lead * 10, e - 1
    return f"{'-' if q < 0 else ''}{lead:.6g}e{e:+d}"


def enclose(value) -> tuple[float, float]:
    """The tightest pair of doubles ``lo <= value <= hi`` (equal when exactly representable).

    ``Interval(0.1)`` in an interval library is the double nearest 1/10, not 1/10;
    this is what makes decimal constants sound (DESIGN.md section 4). A value beyond the
    largest double has no such finite pair: :class:`OutOfDoubleRange` (an enclosure
    ``(inf, inf)`` would make codac evaluate every expression holding it as empty and
    discard every box, i.e. answer unsat). A nonzero value below the smallest double
    is enclosed by 0 and that double."""
    q = exact(value)
    if abs(q) > DOUBLE_MAX:
        raise OutOfDoubleRange(f"constant {_shown(q)} is beyond the double range "
                               "(no pair of doubles encloses it)")
    d = q.numerator / q.denominator  # correctly rounded; finite here
    fd = Fraction(d)
    if fd == q:
        return d, d
    if fd < q:
        return d, math.nextafter(d, math.inf)
    return math.nextafter(d, -math.inf), d


def real_point(query: Query, point) -> bool:
    """Whether ``point`` satisfies every constraint (and the box) in floating point."""
    try:
        return bool(query.satisfied_at(point))
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return False


def is_finite(value) -> bool:
    """False for an infinite bound (a float or sympy infinity)."""
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError, OverflowError):
        return True  # a huge exact rational is finite


def finite_box(query: Query) -> str | None:
    """None if every variable bound is finite and within the double range, else a
    refusal reason."""
    for s, a, b in zip(query.variables, query.lower, query.upper):
        try:
            ea, eb = float(a), float(b)
        except OverflowError:
            return f"a bound of {s} is beyond the double range"
        except (TypeError, ValueError):
            return f"the bounds of {s} are not numbers"
        if not (math.isfinite(ea) and math.isfinite(eb)):
            return f"the box is unbounded in {s}; this backend needs finite bounds"
    return None


def constants_in_range(query: Query, *, tiny: bool = False) -> str | None:
    """None if every constant of the query (and every finite bound) lies within the
    double range, else the refusal reason ("constant ... beyond the double range").

    Interval and floating-point backends (codac, dReal) and the SMT-LIB export (read
    by solvers that parse numerals as doubles) refuse such queries, so that the verdict
    is UNKNOWN, never unsat. With ``tiny`` a nonzero constant below the smallest double
    is refused too (a reader may flush it to 0)."""
    values = [v for v in (*query.lower, *query.upper) if is_finite(v)]
    for con in query.constraints:
        values += [n for n in sp.preorder_traversal(con.expr) if isinstance(n, sp.Number)]
    for v in values:
        try:
            q = exact(v)
        except (TypeError, ValueError) as exc:
            return f"constant {v} is not a finite number ({exc})"
        if abs(q) > DOUBLE_MAX:
            return f"constant {_shown(q)} is beyond the double range"
        if tiny and 0 < abs(q) < DOUBLE_TINY:
            return f"constant {_shown(q)} is nonzero but below the smallest double"
    return None


def exact_exponent(e) -> sp.Rational:
    """A power's exponent as an exact sympy Rational (a Float 2.0 is the Integer 2: x**2.0
    is defined for negative x, and must not go through exp(2 log x))."""
    q = exact(e)
    return sp.Integer(q.numerator) if q.denominator == 1 else sp.Rational(q.numerator,
                                                                           q.denominator)


MAX_ROOT_DEPTH = 8  # x^(p/2^k) as k nested square roots, k <= 8


def sqrt_depth(exponent) -> int | None:
    """k if the exponent is p/2^k (k <= MAX_ROOT_DEPTH), else None."""
    r = exact_exponent(exponent)
    q, k = int(r.q), 0
    while q % 2 == 0 and k <= MAX_ROOT_DEPTH:
        q //= 2
        k += 1
    return k if q == 1 and k <= MAX_ROOT_DEPTH else None


def powers_ok(query: Query) -> str | None:
    """None if every power is x^integer or x^(p/2^k) (nested square roots), else why not.

    The interval backends take no other powers: codac's pow with a real exponent has
    no backward contractor, and exp(r log x) would drop the solution x = 0."""
    for con in query.constraints:
        for node in sp.preorder_traversal(con.expr):
            if isinstance(node, sp.Pow):
                if not node.exp.is_Number:
                    return f"variable exponent in {node}"
                if sqrt_depth(node.exp) is None:
                    return (f"fractional power {node} (only p/2^k, k <= {MAX_ROOT_DEPTH}, "
                            "as nested square roots)")
    return None


def functions_used(query: Query) -> set[str]:
    """Names of the operations beyond + - * and integer powers: min, max, abs, sin, cos,
    tan, exp, log, tanh, sqrt, pi, 'fractional power'."""
    names = set()
    for c in query.constraints:
        for node in sp.preorder_traversal(c.expr):
            if isinstance(node, (sp.Min, sp.Max, sp.Function)):
                names.add(type(node).__name__.lower())
            elif node is sp.pi:
                names.add("pi")
            elif isinstance(node, sp.Pow) and node.exp.is_Number:
                r = exact_exponent(node.exp)
                if not r.is_Integer:
                    names.add("sqrt" if r == sp.Rational(1, 2) else "fractional power")
            elif isinstance(node, sp.Pow):
                names.add("variable power")
    return names


POLYNOMIAL_EXTRAS = {"min", "max", "abs"}  # case-split into polynomial pieces (ite)


# --- running a native solver in a child process ------------------------------------


def _isolated_main(conn, fn, args) -> None:
    try:
        result = ("ok", fn(*args))
    except BaseException as exc:  # report every failure to the parent
        result = ("error", f"{type(exc).__name__}: {exc}")
    try:
        conn.send(result)
    finally:
        conn.close()


def run_isolated(fn, args: tuple, timeout: float, grace: float = 2.0):
    """Run ``fn(*args)`` in a child process and return its (picklable) result.

    The child is killed after ``timeout + grace`` seconds (``TimeoutError``); a crash
    of native code (a segfault) or an exception in the child raises ``RuntimeError``.
    Native solvers do not always honour their own time limits (cvc5 overshot
    ``tlimit-per`` three-fold here), and a crash must not take the toolkit down.
    Inside a daemonic process (a multiprocessing pool worker), which may not have
    children, ``fn`` runs in-process instead."""
    if multiprocessing.current_process().daemon:
        return fn(*args)
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    receiver, sender = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_isolated_main, args=(sender, fn, args), daemon=True)
    proc.start()
    sender.close()
    try:
        if not receiver.poll(timeout + grace):
            raise TimeoutError(f"no answer within {timeout:g} s (the process was stopped)")
        try:
            kind, value = receiver.recv()
        except EOFError:
            proc.join(5)
            raise RuntimeError(f"the solver process died (exit code {proc.exitcode})") from None
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(5)
        receiver.close()
    if kind == "error":
        raise RuntimeError(f"in the solver process: {value}")
    return value
