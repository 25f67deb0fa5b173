"""Lyapunov-style reachability certificates: the data, the file format, the obligations.

A certificate for the closed loop ``f(x) = F(x, sat_U(pi(x)))`` (DESIGN.md section 3)
is a function V, a box B inside the domain X, levels ``0 < c_in < c_out`` and a
margin ``eps > 0``. With ``S = {x in B : V(x) <= c_out}`` the four obligations are

* start:    I is inside S (``I within B`` on the bounds, and no x in I has V > c_out);
* wall:     no x on a face of B has V <= c_out (and B lies inside X, on the bounds);
* goal:     no x in B with V <= c_in lies outside G (one query per face of G);
* decrease: no x in B with c_in <= V <= c_out has
  ``grad V(x) . f(x) > -eps - rate (V(x) - c_in)`` (``rate >= 0``; 0 is the plain form).

and before them *defined*: V, grad V, the closed loop, the policy and its basis are
defined on all of B (one query per partial subterm: ``log(g)`` needs no x in B with
g <= 0, and so on; see :mod:`fpl_verify.definedness`), since the backends silently drop
the points where an expression is undefined.

Each is a list of conjunctive :class:`~fpl_verify.solvers.query.Query` objects that
must all be unsat. Together: a trace from I cannot leave S through a face of B
(wall) or through V = c_out (decrease), V falls at rate at least eps while
c_in <= V, so it reaches ``{V <= c_in} within S``, which lies in G (goal), within
``(c_out - c_in) / eps`` time units; with ``rate > 0`` ``W = V - c_in + eps/rate``
obeys ``W' <= -rate W``, which gives the bound ``ln(1 + rate (c_out - c_in) / eps) / rate``.
A fifth obligation, ``time``, decided exactly in rationals (:func:`reach_time_bound`),
asks that bound to be at most the problem's horizon T: VERIFIED means every trace
from I reaches G within T and never leaves B, inside X.

Numbers follow the project's one rule (:func:`~fpl_verify.expr.exact_value`): the box
bounds, levels, eps, rate, P entries and centre enter the queries as the exact
rational value of their double (the variable bounds of every query are those
doubles); V is the file's text parsed by the whitelist grammar, whose literals mean
their doubles exactly too. So a re-check proves exactly what the file says. The
synthesis keeps these numbers short (a few significant digits, box bounds on a
dyadic grid).
"""

from __future__ import annotations

import datetime as _dt
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from fractions import Fraction
from pathlib import Path

import numpy as np
import sympy as sp

from . import __version__
from .definedness import checks, conditions, query_conditions
from .errors import BadInput
from .expr import exact_value, parse, private_symbols, to_text
from .problem import Box, Problem
from .solvers.query import CANDIDATE, UNKNOWN, UNSAT, Constraint, Query

CERTIFICATE_FORMAT = "fpl-verify/certificate/1"
KINDS = ("defined", "start", "wall", "goal", "decrease", "time")
DEFINED = "defined"  # the kind of the definedness obligations (fpl_verify.definedness)
EXACT = "exact"  # the "backend" of obligations decided on the bounds, without a solver

VERIFIED = "VERIFIED"
NOT_VERIFIED = "NOT VERIFIED"  # an obligation has a (possibly abstract) counterexample
UNKNOWN_VERDICT = "UNKNOWN"  # a query was not decided (timeout, refused, unknown)


# --- the time bound ----------------------------------------------------------------------
#
# The certificate proves "G within its bound"; VERIFIED needs bound <= T (the problem's
# horizon). The bound is computed from the same exact numbers the obligations use, in
# rationals: exactly for rate = 0, between rigorous rational bounds of the logarithm for
# rate > 0 (never a float: a rounding could turn bound > T by an ulp into <= T).


def proof_numbers(cert: Certificate) -> tuple[Fraction, Fraction, Fraction, Fraction]:
    """(c_in, c_out, eps, rate) exactly as :func:`obligations` reads them."""
    out = []
    for v in (cert.c_in, cert.c_out, cert.eps, cert.rate):
        r = exact_value(v)
        out.append(Fraction(int(r.p), int(r.q)))
    return tuple(out)


def _atanh_bounds(s: Fraction, terms: int) -> tuple[Fraction, Fraction]:
    """lo <= atanh(s) <= hi for 0 <= s < 1: the series sum s^(2j+1) / (2j+1), its first
    ``terms`` terms below (every term is positive), plus the tail's bound
    s^(2N+1) / ((2N+1) (1 - s^2)) above."""
    total, power, s2 = Fraction(0), s, s * s
    for j in range(terms):
        total += power / (2 * j + 1)
        power *= s2
    return total, total + power / ((2 * terms + 1) * (1 - s2))


def ln_bounds(z: Fraction, terms: int = 40) -> tuple[Fraction, Fraction]:
    """lo <= ln z <= hi for a rational z >= 1, in exact rationals: z = 2^k m with
    1 <= m < 2, ln m = 2 atanh((m - 1) / (m + 1)), ln 2 = 2 atanh(1/3)."""
    if z < 1:
        raise ValueError("ln_bounds needs z >= 1")
    k = max(z.numerator.bit_length() - z.denominator.bit_length() - 1, 0)
    while z / 2**k >= 2:
        k += 1
    m = z / 2**k
    m_lo, m_hi = _atanh_bounds((m - 1) / (m + 1), terms)
    two_lo, two_hi = _atanh_bounds(Fraction(1, 3), terms)
    return 2 * (k * two_lo + m_lo), 2 * (k * two_hi + m_hi)


def reach_time_bound(cert: Certificate, terms: int = 40) -> tuple[Fraction, Fraction]:
    """lo <= the certificate's time bound <= hi, exact rationals (equal when rate = 0):
    (c_out - c_in) / eps, or ln(1 + rate (c_out - c_in) / eps) / rate."""
    c_in, c_out, eps, rate = proof_numbers(cert)
    gap = c_out - c_in
    if rate == 0:
        return gap / eps, gap / eps
    lo, hi = ln_bounds(1 + rate * gap / eps, terms)
    return lo / rate, hi / rate


def meets_horizon(cert: Certificate, horizon: float) -> bool | None:
    """Whether the time bound is at most T (the double ``horizon``, exactly); None when
    the rational enclosure of the logarithm cannot decide it (the bound is within about
    1e-400 of T)."""
    T = Fraction(float(horizon))
    for terms in (40, 400):
        lo, hi = reach_time_bound(cert, terms)
        if hi <= T:
            return True
        if lo > T:
            return False
    return None


def upward_float(q: Fraction) -> float:
    """The least double >= q."""
    f = float(q)
    while Fraction(f) < q:
        f = math.nextafter(f, math.inf)
    return f


def seconds_text(q: Fraction, horizon: float | None = None) -> str:
    """q seconds rounded up to 4 significant digits, more when needed to keep the
    printed number on q's side of ``horizon`` (``q > T`` never prints as T)."""
    import decimal

    T = None if horizon is None else Fraction(float(horizon))
    for digits in range(4, 21):
        ctx = decimal.Context(prec=digits, rounding=decimal.ROUND_CEILING)
        d = ctx.divide(decimal.Decimal(q.numerator), decimal.Decimal(q.denominator))
        text = format(d.normalize(), "f")
        if T is None or (Fraction(text) <= T) == (q <= T):
            break
    return text


def horizon_text(horizon: float) -> str:
    text = repr(float(horizon))
    return text[:-2] if text.endswith(".0") else text


def time_obligation(cert: Certificate, problem: Problem) -> Obligation:
    """The time bound against the problem's horizon T, decided exactly (no solver)."""
    T = float(problem.horizon)
    hi = reach_time_bound(cert)[1]
    within = meets_horizon(cert, T)
    shown, t = seconds_text(hi, T), horizon_text(T)
    if within:
        return Obligation("time", "time[bound <= T]", decided=UNSAT,
                          note=f"proves G within {shown} s, the horizon T is {t} s")
    if within is None:
        return Obligation("time", "time[bound <= T]", decided=UNKNOWN,
                          note=f"the time bound (about {shown} s) cannot be separated from "
                               f"the horizon T = {t} s")
    return Obligation("time", "time[bound <= T]", decided=CANDIDATE,
                      note=f"proves G within {shown} s, the horizon T is {t} s: the bound "
                           "(from the levels, eps and rate) must be at most T")


# --- obligations -----------------------------------------------------------------------


@dataclass(frozen=True)
class Obligation:
    """One query of one obligation, or a condition decided exactly on the bounds.

    ``query`` is None when ``decided`` holds the answer ('unsat' or 'candidate',
    with ``witness`` the violating point)."""

    kind: str
    name: str
    query: Query | None = None
    decided: str | None = None
    witness: tuple[float, ...] | None = None
    note: str = ""
    # the same question over the level shell (see shell_decrease_query), for interval
    # backends; a point (z, s) of it is the state center + s z
    shell_query: Query | None = None
    shell_center: tuple[float, ...] | None = None
    # its whitening (z = L u, L as rows of floats), None when u = z (see _shell)
    shell_map: tuple[tuple[float, ...], ...] | None = None
    # a definedness obligation of a level-shell query: needed only where the shell
    # query is asked (interval backends)
    for_shell: bool = False


@dataclass(frozen=True)
class ObligationResult:
    """A backend's answer to one obligation query.

    ``point`` is the (abstract) counterexample for a candidate; ``values`` the
    constraint expressions evaluated there in floating point; ``real`` whether the
    point violates the obligation in floating point (a real violation of the
    certificate, not necessarily a real trace of the closed loop)."""

    kind: str
    name: str
    status: str  # UNSAT, CANDIDATE or UNKNOWN
    backend: str
    seconds: float = 0.0
    reason: str = ""
    point: tuple[float, ...] | None = None
    values: tuple[float, ...] | None = None
    real: bool | None = None
    stats: Mapping = field(default_factory=dict)

    def to_json(self) -> dict:
        d = {"kind": self.kind, "name": self.name, "answer": self.status,
             "backend": self.backend, "seconds": round(float(self.seconds), 6)}
        if self.reason:
            d["reason"] = self.reason[:2000]
        if self.point is not None:
            d["point"] = [float(v) for v in self.point]
        if self.values is not None:
            d["values"] = [float(v) if np.isfinite(v) else None for v in self.values]
        if self.real is not None:
            d["real"] = bool(self.real)
        stats = {}
        for k, v in dict(self.stats).items():  # scalars only, finite
            if isinstance(v, (bool, np.bool_)):
                stats[str(k)] = bool(v)
            elif isinstance(v, (int, np.integer)):
                stats[str(k)] = int(v)
            elif isinstance(v, (float, np.floating)) and np.isfinite(v):
                stats[str(k)] = float(v)
            elif isinstance(v, str):
                stats[str(k)] = v[:200]
        if stats:
            d["stats"] = stats
        return d

    @classmethod
    def from_json(cls, d: Mapping) -> ObligationResult:
        return cls(d["kind"], d["name"], d["answer"], d["backend"], float(d["seconds"]),
                   d.get("reason", ""), tuple(d["point"]) if "point" in d else None,
                   tuple(np.nan if v is None else v for v in d["values"])
                   if "values" in d else None, d.get("real"), d.get("stats", {}))

    def describe(self) -> str:
        """One line: name, answer, where."""
        text = f"{self.name}: {self.status} ({self.backend}, {self.seconds:.2f}s)"
        if self.point is not None:
            pt = ", ".join(f"{v:.4g}" for v in self.point)
            text += f" at x = [{pt}]"
            if self.real is not None:
                text += " (violated in floating point)" if self.real else \
                    " (not violated in floating point: a delta-artefact)"
        if self.reason:
            text += f": {self.reason}"
        return text


# --- the certificate -------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Certificate:
    """V, B, c_in < c_out, eps; after a check also the backend, delta and every answer.

    ``P`` (n, n) and ``center`` (n,) are set when V is the quadratic
    ``(x - center)' P (x - center)``; V itself is the ground truth."""

    states: tuple[sp.Symbol, ...]
    V: sp.Expr
    box: Box
    c_in: float
    c_out: float
    eps: float
    P: np.ndarray | None = None
    center: tuple[float, ...] | None = None
    origin: str = ""  # how V was found: "lyapunov(Q=...)", "sdp", "user", ...
    backend: str = ""
    backend_version: str = ""
    delta: float = 0.0
    timeout: float = 0.0
    results: tuple[ObligationResult, ...] = ()
    policy_path: str | None = None  # as written in the file (relative to the certificate)
    policy_sha256: str | None = None
    problem_sha256: str | None = None
    provenance: Mapping = field(default_factory=dict)
    rate: float = 0.0  # the decrease's proportional part (see the module docstring)

    def __post_init__(self):
        for name in ("c_in", "c_out", "eps", "rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v)):
                raise BadInput(f"{name} must be a finite number", path=f"$.{name}")
            object.__setattr__(self, name, float(v))
        if not 0 < self.c_in < self.c_out:
            raise BadInput(f"the levels must satisfy 0 < c_in < c_out (c_in = {self.c_in}, "
                           f"c_out = {self.c_out})", path="$.c_in")
        if not self.eps > 0:
            raise BadInput(f"eps must be positive, got {self.eps}", path="$.eps")
        if self.rate < 0:
            raise BadInput(f"rate must be non-negative, got {self.rate}", path="$.rate")
        if self.box.dim != len(self.states):
            raise BadInput(f"box has dimension {self.box.dim}, expected {len(self.states)}",
                           path="$.box")
        if not isinstance(self.V, sp.Expr):  # text must go through expr.parse, never sympify
            raise BadInput("V must be a sympy expression (parse text with fpl_verify.expr.parse)",
                           path="$.V")
        extra = self.V.free_symbols - set(self.states)
        if extra:
            raise BadInput(f"V uses undeclared symbol(s) {sorted(map(str, extra))}", path="$.V")
        if self.P is not None:
            P = np.array(self.P, dtype=float)
            n = len(self.states)
            if P.shape != (n, n) or not np.all(np.isfinite(P)):
                raise BadInput(f"P must be a finite {n} x {n} matrix", path="$.V.P")
            P.setflags(write=False)
            object.__setattr__(self, "P", P)

    # --- construction ---
    @classmethod
    def quadratic(cls, states: Sequence[sp.Symbol], P: np.ndarray, center: Sequence[float],
                  box: Box, c_in: float, c_out: float, eps: float, origin: str = "",
                  rate: float = 0.0) -> Certificate:
        """V = (x - center)' P (x - center), its text canonical (it round-trips the file)."""
        P = 0.5 * (np.asarray(P, float) + np.asarray(P, float).T)
        center = tuple(float(c) for c in center)
        V = quadratic_form(states, P, center)
        return cls(tuple(states), V, box, c_in, c_out, eps, P, center, origin, rate=rate)

    def with_results(self, results: Sequence[ObligationResult], *, backend: str,
                     backend_version: str, delta: float, timeout: float) -> Certificate:
        return replace(self, results=tuple(results), backend=backend,
                       backend_version=backend_version, delta=float(delta),
                       timeout=float(timeout),
                       provenance={"tool": f"fpl-verify {__version__}", "date": _now()})

    def bound_to(self, policy_path: str | None, policy_sha256: str | None,
                 problem_sha256: str | None) -> Certificate:
        return replace(self, policy_path=policy_path, policy_sha256=policy_sha256,
                       problem_sha256=problem_sha256)

    # --- facts ---
    @property
    def kind(self) -> str:
        return "quadratic" if self.P is not None else "polynomial"

    @property
    def reach_time(self) -> float:
        """The bound on the time to reach {V <= c_in} (inside G): (c_out - c_in) / eps,
        or ln(1 + rate (c_out - c_in) / eps) / rate when rate > 0; a double at or above
        the exact bound of the numbers the obligations use (:func:`reach_time_bound`)."""
        return upward_float(reach_time_bound(self)[1])

    @property
    def verdict(self) -> str:
        return verdict_of(self.results)

    @property
    def seconds(self) -> float:
        return float(sum(r.seconds for r in self.results))

    def failures(self) -> tuple[ObligationResult, ...]:
        return tuple(r for r in self.results if r.status != UNSAT)

    def value(self, X: np.ndarray) -> np.ndarray:
        """V at points X (B, n) -> (B,)."""
        return _lambdified(self.V, self.states)(np.atleast_2d(np.asarray(X, float)))

    # --- file form ---
    def to_dict(self) -> dict:
        d = {
            "format": CERTIFICATE_FORMAT,
            "policy": {"path": self.policy_path, "sha256": self.policy_sha256},
            "problem": {"sha256": self.problem_sha256},
            "states": [s.name for s in self.states],
            "V": {"kind": self.kind, "text": to_text(self.V), "origin": self.origin},
            "box": {"lo": list(self.box.lo), "hi": list(self.box.hi)},
            "c_in": self.c_in,
            "c_out": self.c_out,
            "eps": self.eps,
            "rate": self.rate,
            "reach_time": self.reach_time,
            "solver": {"backend": self.backend, "version": self.backend_version,
                       "delta": self.delta, "timeout": self.timeout},
            "obligations": [r.to_json() for r in self.results],
            "verdict": self.verdict,
            "seconds": round(self.seconds, 6),
            "provenance": dict(self.provenance) or {"tool": f"fpl-verify {__version__}",
                                                    "date": _now()},
        }
        if self.P is not None:
            d["V"]["P"] = [[float(v) for v in row] for row in self.P]
            d["V"]["center"] = list(self.center)
        if self.policy_path is None:
            del d["policy"]["path"]
        if self.policy_sha256 is None:
            del d["policy"]["sha256"]
        if self.problem_sha256 is None:
            del d["problem"]["sha256"]
        return d

    def save(self, path: str | os.PathLike) -> None:
        from .files import write_json_atomic

        write_json_atomic(path, self.to_dict())


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def verdict_of(results: Sequence[ObligationResult]) -> str:
    if not results:
        return UNKNOWN_VERDICT
    if any(r.status == CANDIDATE for r in results):
        return NOT_VERIFIED
    if all(r.status == UNSAT for r in results):
        return VERIFIED
    return UNKNOWN_VERDICT


def quadratic_form(states: Sequence[sp.Symbol], P: np.ndarray, center: Sequence[float]) -> sp.Expr:
    """``(x - c)' P (x - c)`` with the entries' exact double values, written as text and
    parsed back, so that the expression is exactly the one a certificate file spells."""
    n = len(states)
    d = [s - exact_value(c, "center") if c != 0 else s for s, c in zip(states, center)]
    terms = []
    for i in range(n):
        for j in range(i, n):
            coef = exact_value(P[i, j], "P entry") * (1 if i == j else 2)  # exact
            if coef != 0:
                terms.append(coef * d[i] * d[j])
    V = sp.Add(*terms)
    return parse(to_text(V), {s.name: s for s in states})


_LAMBDA_CACHE: dict = {}


def _lambdified(expr: sp.Expr, states: Sequence[sp.Symbol]):
    key = (sp.srepr(expr), tuple(sp.srepr(s) for s in states))
    fn = _LAMBDA_CACHE.get(key)
    if fn is None:
        from .terms import numpy_function

        raw = numpy_function((states,), expr)

        def fn(X, raw=raw):
            out = raw(tuple(X.T))
            return np.broadcast_to(np.asarray(out, float), (X.shape[0],)).copy()

        if len(_LAMBDA_CACHE) > 64:
            _LAMBDA_CACHE.clear()
        _LAMBDA_CACHE[key] = fn
    return fn


# --- the four obligations as queries ------------------------------------------------------


def derivative(V: sp.Expr, states: Sequence[sp.Symbol], f: Sequence[sp.Expr]) -> sp.Expr:
    """The Lie derivative ``grad V(x) . f(x)``."""
    return sp.Add(*[sp.diff(V, x) * fx for x, fx in zip(states, f) if sp.diff(V, x) != 0])


@dataclass(frozen=True)
class Piece:
    """The closed loop on one saturation region: ``f`` where every ``region`` constraint
    holds (inputs fixed at a bound or left free)."""

    label: str
    f: tuple[sp.Expr, ...]
    region: tuple[Constraint, ...] = ()


def saturation_pieces(policy) -> list[Piece]:
    """The closed loop ``F(x, sat_U(pi(x)))`` split into its 3^m saturation regions.

    For each input: ``pi_j(x) <= lo_j`` (u_j = lo_j), ``lo_j <= pi_j(x) <= hi_j``
    (u_j = pi_j(x)) or ``pi_j(x) >= hi_j`` (u_j = hi_j). The regions cover the box, so a
    condition holds everywhere iff it holds on each piece; each piece is free of
    min/max, which exact solvers (z3's nlsat) and contractors handle far better."""
    import itertools

    problem = policy.problem
    U = problem.input_box
    raw = policy.raw_expressions()
    names = [u.name for u in problem.inputs]
    out = []
    for case in itertools.product(("lo", "free", "hi"), repeat=problem.m):
        us, region, label = [], [], []
        for j, c in enumerate(case):
            lo, hi = exact_value(U.lo[j]), exact_value(U.hi[j])
            if c == "lo":
                us.append(lo)
                region.append(Constraint(raw[j] - lo, "<="))
            elif c == "hi":
                us.append(hi)
                region.append(Constraint(hi - raw[j], "<="))
            else:
                us.append(raw[j])
                region += [Constraint(lo - raw[j], "<="), Constraint(raw[j] - hi, "<=")]
            label.append(f"{names[j]}={c}")
        sub = dict(zip(problem.inputs, us))
        out.append(Piece(",".join(label), tuple(e.xreplace(sub) for e in problem.f),
                         tuple(region)))
    return out


def obligations(cert: Certificate, problem: Problem, f: Sequence[sp.Expr] | Sequence[Piece],
                system: Sequence[sp.Expr] = ()) -> list[Obligation]:
    """Every query of the obligations, in the order defined, start, wall, goal, decrease,
    then the time bound against T (:func:`time_obligation`). All must be unsat. ``f`` is
    the closed loop (sympy, over the states), or its :func:`saturation_pieces` (one
    decrease query per piece); ``system`` the expressions
    the closed loop rests on (:func:`fpl_verify.definedness.policy_expressions`; by
    default ``f`` itself). The definedness obligations come first: V, grad V and
    ``system`` defined on B, then the partial subterms of each query that are not
    literally among those (see :mod:`fpl_verify.definedness`)."""
    xs = tuple(problem.states)
    if tuple(s.name for s in cert.states) != tuple(s.name for s in xs):
        raise BadInput("the certificate's states " + str([s.name for s in cert.states])
                       + " are not the problem's " + str([s.name for s in xs]), path="$.states")
    V = cert.V.xreplace(dict(zip(cert.states, xs)))
    n = len(xs)
    B, I, G, X = cert.box, problem.initial_set, problem.goal_set, problem.domain
    c_in, c_out, eps, rate = map(exact_value, (cert.c_in, cert.c_out, cert.eps, cert.rate))
    pieces = list(f) if f and isinstance(f[0], Piece) else [Piece("", tuple(f))]
    if not system:
        system = [e for p in pieces for e in p.f] + [r.expr for p in pieces for r in p.region]
    rests_on = conditions([V, *(sp.diff(V, x) for x in xs), *system])
    defined = [_defined(ch) for ch in checks(rests_on, xs, B.lo, B.hi)]
    out: list[Obligation] = []

    # start: I within B (exact), and no x in I with V(x) > c_out.
    outside = [i for i in range(n) if I.lo[i] < B.lo[i] or I.hi[i] > B.hi[i]]
    if outside:
        i = outside[0]
        corner = np.clip(B.center, I.lower, I.upper)
        corner[i] = I.lo[i] if I.lo[i] < B.lo[i] else I.hi[i]
        out.append(Obligation("start", "start[I in B]", decided=CANDIDATE,
                              witness=tuple(map(float, corner)),
                              note=f"I leaves B in {xs[i].name}"))
    else:
        out.append(Obligation("start", "start[I in B]", decided=UNSAT,
                              note="I lies inside B (compared on the bounds)"))
    out.append(Obligation("start", "start", Query(xs, I.lo, I.hi,
                                                  (Constraint(V - c_out, ">"),), "start")))

    # wall: B inside X (exact), and no x on a face of B with V <= c_out.
    outside = [i for i in range(n) if B.lo[i] < X.lo[i] or B.hi[i] > X.hi[i]]
    if outside:
        i = outside[0]
        point = np.clip(X.center, B.lower, B.upper)
        point[i] = B.lo[i] if B.lo[i] < X.lo[i] else B.hi[i]
        out.append(Obligation("wall", "wall[B in X]", decided=CANDIDATE,
                              witness=tuple(map(float, point)),
                              note=f"B leaves the domain X in {xs[i].name}"))
    else:
        out.append(Obligation("wall", "wall[B in X]", decided=UNSAT,
                              note="B lies inside the domain X (compared on the bounds)"))
    for i in range(n):
        for side, bound in (("lo", B.lo[i]), ("hi", B.hi[i])):
            lo, hi = list(B.lo), list(B.hi)
            lo[i] = hi[i] = bound
            face_V = V.xreplace({xs[i]: exact_value(bound)})
            name = f"wall[{xs[i].name}={side}]"
            out.append(Obligation("wall", name, Query(xs, tuple(lo), tuple(hi),
                                                      (Constraint(face_V - c_out, "<="),), name)))

    # goal: no x in B with V <= c_in outside G, one half-space at a time.
    for i in range(n):
        for side in ("hi", "lo"):
            name = f"goal[{xs[i].name}{'>' if side == 'hi' else '<'}{side}]"
            lo, hi = list(B.lo), list(B.hi)
            if side == "hi":
                g = G.hi[i]
                if g >= B.hi[i]:
                    out.append(Obligation("goal", name, decided=UNSAT,
                                          note=f"G covers B above in {xs[i].name}"))
                    continue
                lo[i] = max(lo[i], g)
                rel = Constraint(xs[i] - exact_value(g), ">")
            else:
                g = G.lo[i]
                if g <= B.lo[i]:
                    out.append(Obligation("goal", name, decided=UNSAT,
                                          note=f"G covers B below in {xs[i].name}"))
                    continue
                hi[i] = min(hi[i], g)
                rel = Constraint(exact_value(g) - xs[i], ">")
            out.append(Obligation("goal", name, Query(
                xs, tuple(lo), tuple(hi), (rel, Constraint(V - c_in, "<=")), name)))

    # decrease: no x in B with c_in <= V <= c_out and grad V . f > -eps - rate (V - c_in).
    margin = eps + rate * (V - c_in) if rate != 0 else eps
    shell = _shell(cert, xs, V)
    for piece in pieces:
        name = f"decrease[{piece.label}]" if piece.label else "decrease"
        Vdot = derivative(V, xs, piece.f)
        q = Query(xs, B.lo, B.hi, piece.region + (
            Constraint(c_in - V, "<="), Constraint(V - c_out, "<="),
            Constraint(Vdot + margin, ">")), name)
        sq = shell_decrease_query(shell, xs, B, piece, c_in, c_out, eps, rate, name) \
            if shell is not None else None
        out.append(Obligation("decrease", name, q, shell_query=sq,
                              shell_center=shell[1] if sq is not None else None,
                              shell_map=_float_map(shell[5]) if sq is not None else None))
    out.append(time_obligation(cert, problem))  # the bound those four give, against T
    return defined + _query_definedness(out, {c.key for c in rests_on}) + out


def _defined(check, for_shell: bool = False) -> Obligation:
    if check.query is None:
        return Obligation(DEFINED, check.name, decided=UNKNOWN, note=check.refusal,
                          for_shell=for_shell)
    return Obligation(DEFINED, check.name, check.query, for_shell=for_shell)


def _query_definedness(obls: Sequence[Obligation], proven: set) -> list[Obligation]:
    """Definedness obligations for the partial subterms of each query's constraints that
    are not literally among ``proven`` (keys proven on B): over the query's box, under the
    constraints before the one they occur in. A level-shell query (other variables) gets
    its own, marked ``for_shell``."""
    out: list[Obligation] = []
    asked: set = set()
    for ob in obls:
        for q, shell in ((ob.query, False), (ob.shell_query, True)):
            if q is None:
                continue
            for k, c in query_conditions(q, set() if shell else proven):
                where = q.constraints[:k]
                key = (c.key, q.variables, q.lower, q.upper, where)
                if key in asked:
                    continue
                asked.add(key)
                out += [_defined(ch, shell) for ch in
                        checks([c], q.variables, q.lower, q.upper, where, place=q.name)]
    return out


WHITEN_FROM = 3  # states: from this many on, the level shell is asked in whitened coordinates


def _shell(cert: Certificate, xs, V):
    """For a quadratic V = (x - c)' P (x - c): (Vz(z) = V(c + z) as an exact homogeneous
    quadratic, c as floats, zs, R with R_i >= max |u_i| on the shell, per axis, proved in
    rationals, c exact, L), else None.

    The shell's own variables u are z = L u with L an exact rational lower-triangular
    matrix (a short-digit Cholesky factor of P^-1, so that Vz(L u) is close to |u|^2:
    the shell is nearly a sphere) from ``WHITEN_FROM`` states on, and L = None (u = z)
    below. Any nonsingular L gives the same set of states; whitening only makes
    interval boxes fit the shell (a 4-state cart-pole's free piece, linearised plant:
    11.6 M boxes in z, 139 k in u)."""
    if cert.center is None:
        return None
    zs = private_symbols("z", len(xs), real=True)  # (a file may name a state _z0)
    cs = [exact_value(c, "center") for c in cert.center]
    Vz = sp.expand(V.xreplace({x: c + z for x, c, z in zip(xs, cs, zs)}))
    try:
        poly = sp.Poly(Vz, *zs)
    except sp.PolynomialError:
        return None
    if poly.is_zero or any(sum(m) != 2 for m in poly.monoms()):
        return None  # not a homogeneous quadratic about the center
    n = len(xs)
    P = sp.Matrix(n, n, lambda i, j: sp.Rational(1, 2) * sp.diff(Vz, zs[i], zs[j]))
    lam = float(np.linalg.eigvalsh(np.array(P.tolist(), dtype=float)).min())
    if not lam > 0:
        return None
    mu = exact_value(0.999 * lam)
    if not (P - mu * sp.eye(n)).is_positive_definite:  # exact: z'Pz >= mu |z|^2
        return None
    L = _whitening(P) if n >= WHITEN_FROM else None
    M = P if L is None else L.T * P * L  # exact rationals: u'Mu = Vz(L u)
    # |u_i| <= sqrt((M^-1)_ii) on {u'Mu = 1} (Cauchy-Schwarz in the M inner product):
    # per axis, from the exact inverse, so that an elongated V gets a box, not a cube
    Minv = M.inv(method="LU")
    R = tuple(_sqrt_bound(Minv[i, i], up=True) for i in range(n))
    return Vz, tuple(float(c) for c in cs), zs, R, cs, L


def _whitening(P: sp.Matrix) -> sp.Matrix | None:
    """An exact lower-triangular L with short dyadic entries, L L' close to P^-1 (so
    L' P L is close to the identity), or None when rounding made it singular."""
    from .proving.levels import round_sig

    Pf = np.array(P.tolist(), dtype=float)
    try:
        Lf = np.linalg.cholesky(np.linalg.inv(Pf))
    except np.linalg.LinAlgError:
        return None
    n = len(Pf)
    L = sp.Matrix(n, n, lambda i, j: exact_value(round_sig(float(Lf[i, j]), 4))
                  if i >= j else sp.Integer(0))
    if any(L[i, i] == 0 for i in range(n)):
        return None
    return L


def _float_map(L) -> tuple[tuple[float, ...], ...] | None:
    return None if L is None else tuple(tuple(float(v) for v in L.row(i)) for i in range(L.rows))


def _sqrt_bound(q: sp.Rational, up: bool) -> float:
    """A double below (above if ``up``) sqrt(q), checked in rationals."""
    r = math.sqrt(float(q))
    step = math.inf if up else -math.inf
    r = math.nextafter(math.nextafter(r, step), step)
    while (exact_value(r) ** 2 < q) if up else (exact_value(r) ** 2 > q):
        r = math.nextafter(r, step)
    return max(r, 0.0)


def shell_decrease_query(shell, xs, B: Box, piece: Piece, c_in, c_out, eps, rate, name
                         ) -> Query:
    """The decrease query over the level shell, for interval backends.

    With x = c + s z, V(x) = s^2 Vz(z) for a quadratic V, so the annulus is
    ``Vz(z) = 1, c_in <= s^2 <= c_out`` and, since grad V(c + s z) = s grad Vz(z),
    ``(V' + margin) / s^2 = grad Vz(z) . f(c + s z) / s + margin / s^2``. The same set
    of states, an exact reparametrisation; but near the inner level this function is
    about -z' Q z, bounded away from 0, where V' itself shrinks like s^2: interval
    branch-and-contract then needs boxes of a fixed size instead of ever smaller ones
    (the triple integrator: 283 boxes instead of 26,599). With a whitening L (see
    :func:`_shell`) z = L u, u the query's variables: the same states again."""
    Vz, _, zs, R, cs, L = shell
    n = len(zs)
    (s,) = private_symbols("s", 1, positive=True)
    if L is None:
        us, zu = tuple(zs), list(zs)
    else:
        us = private_symbols("u", n, real=True)
        zu = list(L * sp.Matrix(us))  # z as exact linear forms in u
    at = {x: c + s * z for x, c, z in zip(xs, cs, zu)}
    on_z = dict(zip(zs, zu))
    lie = sp.Add(*[sp.diff(Vz, z).xreplace(on_z) * fx.xreplace(at)
                   for z, fx in zip(zs, piece.f)])
    margin = eps + rate * (s**2 - c_in) if rate != 0 else eps
    cons = [Constraint(sp.expand(Vz.xreplace(on_z)) - 1, "=="),
            Constraint(c_in - s**2, "<="), Constraint(s**2 - c_out, "<=")]
    for i, (c, z) in enumerate(zip(cs, zu)):
        cons.append(Constraint(exact_value(B.lo[i]) - c - s * z, "<="))
        cons.append(Constraint(c + s * z - exact_value(B.hi[i]), "<="))
    cons += [Constraint(r.expr.xreplace(at), r.relation) for r in piece.region]
    # expanded, so that s cancels in every polynomial term (one occurrence of s per term
    # is what keeps interval evaluation tight)
    cons.append(Constraint(sp.expand(lie / s + margin / s**2), ">"))
    lo = tuple(-r for r in R) + (_sqrt_bound(c_in, up=False),)
    hi = tuple(R) + (_sqrt_bound(c_out, up=True),)
    return Query(tuple(us) + (s,), lo, hi, tuple(cons), name + "[shell]")


def policy_obligations(cert: Certificate, policy) -> list[Obligation]:
    """The obligations for a policy's closed loop, its decrease split by saturation; the
    definedness ones first (V, grad V, the saturated closed loop, the policy and its basis
    on B)."""
    from .definedness import policy_expressions

    return obligations(cert, policy.problem, saturation_pieces(policy),
                       policy_expressions(policy))


# --- reading a certificate file -----------------------------------------------------------


def certificate_from_dict(d: Mapping, file: str | None = None) -> Certificate:
    """Build a Certificate from its file form (schema-checked; V by the whitelist parser)."""
    from .files import validate_schema

    validate_schema(d, "certificate", file)
    try:
        names = d["states"]
        if len(set(names)) != len(names):
            raise BadInput("state names must be distinct", path="$.states")
        from .expr import check_name

        for k in names:
            check_name(k, "state")
        states = tuple(sp.Symbol(k, real=True) for k in names)
        try:
            V = parse(d["V"]["text"], {s.name: s for s in states})
        except BadInput as exc:
            raise exc.located(path_prefix="$.V.text") from None
        try:
            box = Box(tuple(d["box"]["lo"]), tuple(d["box"]["hi"]))
        except BadInput as exc:
            raise BadInput(exc.problem, path="$.box") from None
        P = center = None
        if "P" in d["V"]:
            if "center" not in d["V"]:
                raise BadInput("a quadratic V needs its center", path="$.V.center")
            try:
                P = np.array(d["V"]["P"], dtype=float)
            except (ValueError, TypeError):  # ragged rows
                raise BadInput("P must be a square matrix of numbers", path="$.V.P") from None
            center = tuple(float(c) for c in d["V"]["center"])
            n = len(states)
            if P.shape != (n, n) or len(center) != n:
                raise BadInput(f"P must be {n} x {n} and center of length {n}", path="$.V.P")
            if not np.allclose(P, P.T, rtol=0, atol=0):
                raise BadInput("P must be symmetric", path="$.V.P")
            try:
                Vq = quadratic_form(states, P, center)
            except (TypeError, ValueError, OverflowError, BadInput):  # beyond 1e300
                raise BadInput("P's entries (doubled off the diagonal) or the center are out "
                               "of the expression range 1e-300..1e300", path="$.V.P") from None
            if sp.expand(V - Vq) != 0:
                raise BadInput("V's text is not the quadratic form of P about the center",
                               path="$.V.text")
        solver = d["solver"]
        results = tuple(ObligationResult.from_json(r) for r in d["obligations"])
        return Certificate(
            states, V, box, d["c_in"], d["c_out"], d["eps"], P, center, d["V"].get("origin", ""),
            solver["backend"], solver["version"], float(solver["delta"]),
            float(solver["timeout"]), results, d["policy"].get("path"),
            d["policy"].get("sha256"), d["problem"].get("sha256"), d.get("provenance", {}),
            d.get("rate", 0.0))
    except BadInput as exc:
        raise exc.located(file=file) from None


def load_certificate(path: str | os.PathLike) -> Certificate:
    from .files import read_json

    obj = read_json(path)
    if not isinstance(obj, dict):
        raise BadInput("expected a JSON object", file=str(path), path="$")
    return certificate_from_dict(obj, str(path))


def resolve_policy_path(cert: Certificate, cert_path: str | os.PathLike) -> Path:
    """The policy file a certificate names, relative to the certificate's directory."""
    if not cert.policy_path:
        raise BadInput("the certificate names no policy file", file=str(cert_path),
                       path="$.policy.path")
    p = Path(cert.policy_path)
    return p if p.is_absolute() else Path(cert_path).resolve().parent / p
