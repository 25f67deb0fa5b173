"""Validated reachability of the closed loop: flowpipes from a cover of I into G.

Two engines: this module's, codac's intervals from Python one box and one step at a time
(below; a reach certificate without an "engine" field is re-checked by it), and the
compiled validated Taylor engine "taylor<p>" of :mod:`fpl_verify.proving.flowpipe`
(numba, batched over many sets, splitting a set in flight where it grows), which
``check --method reach`` uses by default; :func:`prove` and :func:`recheck_cover`
dispatch to it. Both stop where the enclosure lies in a
:class:`fpl_verify.proving.flowpipe.Target` (G by default, or an ellipsoid).

Where no single Lyapunov certificate exists (the car: every trace from the corners of
I turns past |a| = pi/2, where sin(a) stops growing), reachability is proved directly:
I is covered by boxes, and from each box a *validated* integrator encloses every
trace of the continuous closed loop ``x' = f(x) = F(x, sat_U(pi(x)))`` until the
enclosure lies inside G.

One step of length h from the set ``{c + B r : r in [r]}`` (c a point, B a point
matrix, [r] an interval vector; Lohner's parallelepiped representation, which keeps
the wrapping effect of a rotating, contracting flow small):

1. a priori enclosure (Picard-Lindeloef): a box E with ``X + [0,h] f(E) within E``,
   X the box hull of the set; then every trace stays in E on [t, t+h];
2. Taylor with the Lagrange remainder: ``x(t+h) = x0 + h f(x0) + R``,
   ``R in (h^2/2) J_f(E) f(E)`` (J_f an interval Jacobian; sat's derivative is
   [0, 1] where its argument straddles a bound, a superset of Clarke's, which is
   what the mean-value inclusion of a Lipschitz map needs);
3. mean value form of the Euler part: ``x0 + h f(x0) in c + h f(c) + A B [r]`` with
   ``A = I + h J_f(hull(X, c))``;
4. new frame: c' a point near the centre, B' the Q of a QR factorisation of mid(A B),
   ``[r'] = inv(B') (c + h f(c) + R - c') + (inv(B') A B) [r]`` with inv(B') an
   interval enclosure of the inverse (codac ``inverse_enclosure``), so that
   ``c' + B' [r']`` contains every x(t+h) whatever rounding produced c' and B'.

Every interval operation is codac's (outward rounded, in round-upward mode, see
:mod:`fpl_verify.solvers.rounding`); c' and B' are plain doubles, which needs no
care (step 4 is sound for any invertible B'). A step whose interval evaluation is
empty or unbounded (a division by an interval holding 0) fails: no claim is made.
Functions that are only partly defined on a box (sqrt, log, fractional powers,
tan) are refused, since codac would silently evaluate them on the defined part, in
the dynamics, the policy and its basis alike; every divisor is proven nonzero on the
domain X (where every trace is followed) before integrating (:func:`divisors_reason`).

Claims, per box J of the cover (each one a proof obligation, "unsat" when proved):
every trace from J stays inside the domain X until ``t_J`` and lies in G at
``t_J <= T`` (the problem's horizon). Together over a cover of I: every trace from
I reaches G within T without leaving X. The cover is a bisection tree of I (exact:
children share the double at which their parent is split), so a re-check rebuilds
it from the file and integrates each leaf again.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from .expr import private_symbols
from .problem import Box

MAX_LEAVES = 200_000  # a cover file with more leaves is refused (a recheck must end)

REACHED = "reached"
LEFT = "left the domain"
BLEW_UP = "enclosure too wide"
HORIZON = "horizon"
STALLED = "step size underflow"


@dataclass(frozen=True)
class ReachSettings:
    """step: initial step length h (halved when the a priori enclosure fails, grown
    back by 1.5x after a success, never above ``step``); ``max_width``: a box whose
    enclosure grows wider than this (in any state, relative to the domain's width) is
    given up (its children are tried); ``min_step``: below it the step fails."""

    step: float = 0.02
    kink_step: float = 0.002
    max_width: float = 0.5
    min_step: float = 1e-6
    max_steps: int = 50000

    def to_json(self) -> dict:
        return {"step": self.step, "kink_step": self.kink_step, "max_width": self.max_width,
                "min_step": self.min_step, "max_steps": self.max_steps}


@dataclass(frozen=True)
class Flowpipe:
    """The validated integration from one box: ``status`` (REACHED or why not),
    ``time`` (when the enclosure entered G, or when it stopped), ``steps``,
    ``width`` (n,) the widest enclosure seen per state, ``hull`` (lo, hi) of every a
    priori enclosure (the region the traces visit)."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    status: str
    time: float
    steps: int
    width: tuple[float, ...]
    hull_lo: tuple[float, ...]
    hull_hi: tuple[float, ...]
    seconds: float = 0.0

    @property
    def reached(self) -> bool:
        return self.status == REACHED


def refused_reason(exprs: Sequence[sp.Expr]) -> str | None:
    """Why the integrator cannot take these expressions (None if it can): every partial
    function but division (:mod:`fpl_verify.definedness`). codac evaluates sqrt, log,
    fractional powers on the defined part of a box only, so a flowpipe could pass where
    the closed loop is undefined; tan is refused with them. A division by an interval
    holding 0 gives an unbounded or empty enclosure, which fails the step; the divisors
    are also proven nonzero on X before any integration (:func:`divisors_reason`)."""
    from .definedness import NONZERO, conditions

    for c in conditions(exprs):
        if c.need == NONZERO and not isinstance(c.term, sp.tan):
            continue
        return (f"{sp.sstr(c.term)[:80]} is only partly defined on a box (or outside the "
                "functions the validated integrator takes); the reach method refuses it")
    return None


def divisors_reason(policy, timeout: float = 60.0) -> str | None:
    """None if every divisor of the closed loop, its policy and basis is proven nonzero
    on the domain X (codac), else why not. Traces are only followed inside X, so with
    this every expression the integrator evaluates is defined where it is evaluated."""
    from .definedness import NONZERO, checks, conditions, policy_expressions
    from .verifier import get_backend_guarded, solve_guarded

    conds = [c for c in conditions(policy_expressions(policy)) if c.need == NONZERO]
    if not conds:
        return None
    pr = policy.problem
    be = get_backend_guarded("codac")
    for ch in checks(conds, pr.states, pr.domain.lo, pr.domain.hi, place="X"):
        a = solve_guarded(be, ch.query, delta=1e-3, timeout=timeout)
        if a.status != "unsat":
            where = f" at x = {list(a.point)}" if a.point is not None else ""
            return (f"the closed loop is not proven defined on X: {ch.name}: {a.status}"
                    f"{where}{': ' + a.reason if a.reason else ''}")
    return None


PIECEWISE = (sp.Min, sp.Max, sp.Abs, sp.sign, sp.Heaviside, sp.Piecewise)


def piecewise_reason(policy) -> str | None:
    """Why the integrator cannot take this model (None if it can): it splits the closed
    loop only at the saturation of the inputs; abs, min or max of the dynamics or of
    the policy's own terms would need pieces of their own."""
    what = (("the dynamics", policy.problem.f), ("the policy", policy.raw_expressions()))
    for where, exprs in what:
        for e in exprs:
            for node in sp.preorder_traversal(e):
                if isinstance(node, PIECEWISE):
                    name = {"Abs": "abs"}.get(type(node).__name__, type(node).__name__.lower())
                    return (f"{name} in {where} is piecewise; the validated integrator takes "
                            "only the inputs' saturation as pieces (use --method lyapunov)")
    return None


class ClosedLoop:
    """The closed loop in codac's terms, built once per process (codac objects do not
    cross process boundaries).

    ``f`` the saturated closed loop (min/max: Lipschitz, not smooth) and ``raw`` the
    unsaturated policy; per saturation region (each input at its lower bound, free, or
    at its upper bound) the smooth closed loop's Taylor coefficients
    ``x^(j) = (L_f)^(j-1) f`` for j = 1 .. order + 1, built on first use."""

    def __init__(self, states: Sequence[sp.Symbol], inputs: Sequence[sp.Symbol],
                 dynamics: Sequence[sp.Expr], raw: Sequence[sp.Expr], U: Box, order: int = 4):
        from .expr import exact_value
        from .solvers.rounding import import_codac, upward

        self.states = tuple(states)
        self.inputs = tuple(inputs)
        self.dynamics = tuple(dynamics)
        self.raw_exprs = tuple(raw)
        self.bounds = tuple((exact_value(a), exact_value(b)) for a, b in zip(U.lo, U.hi))
        self.U = U
        self.order = int(order)
        self.n = len(states)
        sat = [sp.Min(sp.Max(e, lo), hi) for e, (lo, hi) in zip(raw, self.bounds)]
        f = [e.xreplace(dict(zip(inputs, sat))) for e in dynamics]
        reason = refused_reason(f)
        if reason is not None:
            raise ValueError(reason)
        self.m = len(inputs)
        affine = all(not sp.diff(e, u).has(*inputs) for e in dynamics for u in inputs)
        with upward():
            self.c = import_codac()
            self.f = self._function(f)
            self.raw = self._function(list(raw))
            self.surrogate = self.H = None
            if affine:
                # f~(x, l) = F(x, l o pi(x)) and H(x) = dF/du: where the inputs straddle a
                # bound, sat(pi_j) = l_j pi_j + e_j with e_j in a computed interval
                # (private: a file may name a state _lambda0)
                lam = private_symbols("lambda", self.m, real=True)
                sub = {u: lj * e for u, lj, e in zip(inputs, lam, raw)}
                self.surrogate = self._function([e.xreplace(sub) for e in dynamics],
                                                self.states + tuple(lam))
                zero = dict.fromkeys(inputs, 0)
                self.H = self._function([sp.diff(e, u).xreplace(zero) for e in dynamics
                                         for u in inputs])
        self._pieces: dict[tuple[str, ...], list] = {}

    @classmethod
    def of(cls, policy, order: int = 4) -> ClosedLoop:
        pr = policy.problem
        return cls(pr.states, pr.inputs, pr.f, policy.raw_expressions(), pr.input_box, order)

    def _function(self, exprs, variables=None):
        from .expr import fold
        from .solvers.codac_backend import codac_ops

        c = self.c
        variables = self.states if variables is None else variables
        X = c.VectorVar(len(variables))
        index = {s: i for i, s in enumerate(variables)}
        ops = codac_ops(c)
        comps = []
        from .errors import SolverFailure
        from .solvers.base import OutOfDoubleRange

        for e in exprs:
            try:
                v = fold(e, lambda s: X[index[s]], ops["number"], ops)
            except OutOfDoubleRange as exc:  # no interval encloses it: no verdict
                raise SolverFailure(f"reach: in the closed loop, {exc}") from None
            if isinstance(v, c.Interval):  # a constant component
                v = v + 0.0 * X[0]
            comps.append(v)
        return c.AnalyticFunction([X], c.vec(*comps))

    def piece(self, case: tuple[str, ...]) -> list:
        """The Taylor coefficient functions [x^(1), ..., x^(order+1)] on one region."""
        hit = self._pieces.get(case)
        if hit is not None:
            return hit
        us = []
        for j, k in enumerate(case):
            lo, hi = self.bounds[j]
            us.append(lo if k == "lo" else hi if k == "hi" else self.raw_exprs[j])
        f = [e.xreplace(dict(zip(self.inputs, us))) for e in self.dynamics]
        coefs = [list(f)]
        for _ in range(self.order):
            prev = coefs[-1]
            coefs.append([sp.Add(*[sp.diff(p, x) * fx for x, fx in zip(self.states, f)])
                          for p in prev])
        from .solvers.rounding import upward

        with upward():
            out = [self._function(cf) for cf in coefs]
        self._pieces[case] = out
        return out

    def region(self, box) -> tuple[str, ...] | None:
        """Each input's saturation case on ``box`` (a codac IntervalVector), or None if
        an input's raw value straddles one of its bounds there."""
        u = self.raw.eval(box)
        if not _bounded(u):
            return None
        out = []
        for j, (a, b) in enumerate(zip(self.U.lo, self.U.hi)):
            lo, hi = u[j].lb(), u[j].ub()
            # U's bounds are doubles, so comparing doubles is exact
            if hi <= a:
                out.append("lo")
            elif lo >= b:
                out.append("hi")
            elif lo >= a and hi <= b:
                out.append("free")
            else:
                return None
        return tuple(out)


def chord(c, lo: float, hi: float, a: float, b: float):
    """(l, [e]) with ``sat(z) - l z in [e]`` for every z in [lo, hi], sat = clip to [a, b]:
    l the chord slope; sat - l z is piecewise linear in z, so its extremes are at the
    ends and at the bounds inside, evaluated in (outward-rounded) intervals."""

    def sat(z):
        return min(max(z, a), b)

    lam = (sat(hi) - sat(lo)) / (hi - lo) if hi > lo else (1.0 if a < lo < b else 0.0)
    lam = min(max(lam, 0.0), 1.0)
    e = None
    for z in [lo, hi] + [z for z in (a, b) if lo < z < hi]:
        v = c.Interval(sat(z)) - c.Interval(lam) * c.Interval(z)
        e = v if e is None else e | v
    return lam, e


def _relax(loop: ClosedLoop, E):
    """The chord slopes (m,) and intervals [e] (see :func:`chord`) of every input over
    the raw values it takes on the box E."""
    c = loop.c
    u = loop.raw.eval(E)
    if not _bounded(u):
        return None
    lams, errs = [], []
    for j, (a, b) in enumerate(zip(loop.U.lo, loop.U.hi)):
        lam, e = chord(c, u[j].lb(), u[j].ub(), a, b)
        lams.append(lam)
        errs.append(e)
    return lams, c.IntervalVector(errs)


def _with_slopes(c, box, lam):
    """The surrogate's argument: the box of states, then the slopes (points)."""
    return c.IntervalVector([[box[i].lb(), box[i].ub()] for i in range(box.size())]
                            + [[v, v] for v in lam])


def _surrogate_jacobian(loop: ClosedLoop, box, lam):
    """d f~ / dx over ``box`` (n x n) for the slopes ``lam``."""
    J = loop.surrogate.diff(_with_slopes(loop.c, box, lam))
    n = loop.n
    return loop.c.IntervalMatrix([[J[i, j] for j in range(n)] for i in range(n)])


def _bounded(iv) -> bool:
    if iv.is_empty():
        return False
    for i in range(iv.size()):
        if not (math.isfinite(iv[i].lb()) and math.isfinite(iv[i].ub())):
            return False
    return True


def _iv(c, lo, hi):
    return c.IntervalVector([[float(a), float(b)] for a, b in zip(lo, hi)])


def _box_of(c, box: Box):
    return _iv(c, box.lo, box.hi)


class _Fail(Exception):
    pass


def integrate(loop: ClosedLoop, lo: Sequence[float], hi: Sequence[float], *, goal: Box,
              domain: Box, horizon: float, settings: ReachSettings = ReachSettings(),
              record: list | None = None, target=None) -> Flowpipe:
    """Enclose every trace from the box [lo, hi] until the enclosure is inside ``target``
    (a :class:`fpl_verify.proving.flowpipe.Target`, default the box ``goal``; status
    REACHED) or it fails (left ``domain``, too wide, past ``horizon``).

    ``record``, if given, receives one tuple per step: (t, t + h, enclosure of x(t+h)
    as (lo, hi), a priori enclosure over [t, t+h] as (lo, hi), kind) with kind
    "smooth" (a saturation region), "kink" (chord relaxation) or "lipschitz"."""
    from .proving.flowpipe import Target
    from .solvers.rounding import upward

    target = Target.box(goal) if target is None else target
    t0 = time.perf_counter()
    with upward():
        return _integrate(loop, lo, hi, target, domain, horizon, settings, t0, record)


def _apriori(c, f, X, h, Xd, n):
    """A box E with X + [0,h] f(E) within E (then every trace from X stays in E for
    [0, h]: Picard-Lindeloef), or None."""
    H = c.Interval(0.0, h)
    fX = f.eval(X)
    if not _bounded(fX):
        return None
    E0 = X + H * fX
    E0 = E0 + c.IntervalVector([[-(0.1 * E0[i].rad() + 1e-9), 0.1 * E0[i].rad() + 1e-9]
                                for i in range(n)])
    for _ in range(4):
        if not E0.is_subset(Xd):
            return None
        fE = f.eval(E0)
        if not _bounded(fE):
            return None
        E1 = X + H * fE
        if E1.is_subset(E0):
            return E1  # E1 = X + [0,h] f(E0) also encloses the traces
        E0 = E1 | E0
        E0 = E0 + c.IntervalVector([[-(0.2 * E0[i].rad()), 0.2 * E0[i].rad()] for i in range(n)])
    return None


def _inside(c, target, G, X, C=None, B=None, r=None) -> bool:
    """Whether the enclosure lies in the target: the box X (codac) inside a box target;
    for an ellipsoid, X's hull or the Lohner form C + B r (point C, B; interval r)."""
    if G is not None:
        return X.is_subset(G)
    n = X.size()
    if target.contains_box([X[i].lb() for i in range(n)], [X[i].ub() for i in range(n)]):
        return True
    if C is None:
        return False
    return target.contains_form([C[i].lb() for i in range(n)], np.array(B),
                                [r[i].lb() for i in range(n)], [r[i].ub() for i in range(n)])


def _integrate(loop, lo, hi, target, domain, horizon, settings, t0, record) -> Flowpipe:
    import scipy.linalg

    from .proving.flowpipe import BOX

    c = loop.c
    n = loop.n
    G = _iv(c, target.lo, target.hi) if target.kind == BOX else None
    Xd = _box_of(c, domain)
    limit = settings.max_width * np.asarray(domain.width, float)
    x0 = _iv(c, lo, hi)
    C = c.IntervalVector([float(v) for v in x0.mid()])
    Bi = c.IntervalMatrix(c.Matrix(np.eye(n).tolist()))
    r = x0 - C
    eye = c.IntervalMatrix(c.Matrix(np.eye(n).tolist()))
    h = settings.step
    t = 0.0
    steps = 0
    width = np.zeros(n)
    hull_lo = np.array(lo, float)
    hull_hi = np.array(hi, float)

    def done(status: str) -> Flowpipe:
        return Flowpipe(tuple(map(float, lo)), tuple(map(float, hi)), status, t, steps,
                        tuple(map(float, width)), tuple(map(float, hull_lo)),
                        tuple(map(float, hull_hi)), time.perf_counter() - t0)

    X = C + Bi * r
    if _inside(c, target, G, x0):
        return done(REACHED)
    while True:
        if steps >= settings.max_steps or t >= horizon:
            return done(HORIZON)
        h = min(h, horizon - t)
        # 1. a priori enclosure over [t, t + h] (halving h until Picard's test holds), and
        #    the saturation region it lies in (smooth Taylor there), or None (a kink).
        while True:
            if h < settings.min_step:
                return done(STALLED)
            E = _apriori(c, loop.f, X, h, Xd, n)
            if E is None:
                h /= 2
                continue
            case = loop.region(E)
            if case is None and h > settings.kink_step:
                h = settings.kink_step
                continue
            break
        hull_lo = np.minimum(hull_lo, [E[i].lb() for i in range(n)])
        hull_hi = np.maximum(hull_hi, [E[i].ub() for i in range(n)])
        hI = c.Interval(h)
        Xc = X | C
        relaxed = _relax(loop, E) if case is None and loop.surrogate is not None else None
        if relaxed is not None:
            # a kink: x' = f~(x) + H(x) e(t) with f~ smooth (inputs l o pi) and e(t) in [e]:
            # x(t+h) in x0 + h f~(x0) + (h^2/2) J~(E) f(E) + h H(E) [e]
            lam, err = relaxed
            Hm = loop.H.eval(E)
            Hm = c.IntervalMatrix([[Hm[i * loop.m + j] for j in range(loop.m)]
                                   for i in range(n)])
            R = (hI * hI * 0.5) * (_surrogate_jacobian(loop, E, lam) * loop.f.eval(E)) \
                + hI * (Hm * err)
            A = eye + hI * _surrogate_jacobian(loop, Xc, lam)
            q = C + hI * loop.surrogate.eval(_with_slopes(c, C, lam)) + R
        elif case is None:
            # order 1 on the Lipschitz closed loop: R in (h^2/2) J(E) f(E)
            R = (hI * hI * 0.5) * (loop.f.diff(E) * loop.f.eval(E))
            A = eye + hI * loop.f.diff(Xc)
            q = C + hI * loop.f.eval(C) + R
        else:
            # order k on the smooth closed loop of the region:
            # x(t+h) = sum_j h^j/j! x^(j)(x0) + h^(k+1)/(k+1)! x^(k+1)(xi), xi in E
            coefs = loop.piece(case)
            k = len(coefs) - 1
            hj = c.Interval(1.0)
            A = eye
            q = C
            for j in range(1, k + 1):
                hj = hj * hI / c.Interval(float(j))
                q = q + hj * coefs[j - 1].eval(C)
                A = A + hj * coefs[j - 1].diff(Xc)
            hj = hj * hI / c.Interval(float(k + 1))
            R = hj * coefs[k].eval(E)
            q = q + R
        if not (_bounded(q) and _bounded(R)):
            return done(LEFT)
        AB = A * Bi
        # 4. new frame (doubles; any invertible B' is sound)
        cen = [float(v) for v in q.mid()]
        M = np.array([[AB[i, j].mid() for j in range(n)] for i in range(n)])
        rad = np.array([max(r[i].rad(), 1e-300) for i in range(n)])
        Q, _, _ = scipy.linalg.qr(M * rad, pivoting=True)
        C = c.IntervalVector(cen)
        Bn = c.Matrix(Q.tolist())
        Binv = c.inverse_enclosure(Bn)
        r = (Binv * AB) * r + Binv * (q - C)
        Bi = c.IntervalMatrix(Bn)
        X = (C + Bi * r) & E  # x(t+h) lies in both
        if record is not None and _bounded(X):
            record.append((t, t + h, ([X[i].lb() for i in range(n)], [X[i].ub() for i in range(n)]),
                           ([E[i].lb() for i in range(n)], [E[i].ub() for i in range(n)]),
                           "smooth" if case is not None else
                           "kink" if relaxed is not None else "lipschitz"))
        t += h
        steps += 1
        if not _bounded(X):
            return done(BLEW_UP)
        w = np.array([X[i].diam() for i in range(n)])
        width = np.maximum(width, w)
        if np.any(w > limit):
            return done(BLEW_UP)
        if _inside(c, target, G, X, C, Q, r):
            return done(REACHED if t <= horizon else HORIZON)
        h = min(settings.step, 1.5 * h)


@dataclass(frozen=True)
class Cover:
    """A bisection tree of I: ``tree`` in preorder, one entry per node, "L" for a leaf
    or the index of the state its box is split along (at the midpoint double);
    ``leaves`` the flowpipes in the same (preorder) order."""

    tree: tuple
    leaves: tuple[Flowpipe, ...] = field(default_factory=tuple)

    @property
    def reached(self) -> bool:
        return bool(self.leaves) and all(p.reached for p in self.leaves)


def split(lo: Sequence[float], hi: Sequence[float], k: int):
    """The two halves of a box along state k: they share the midpoint double exactly."""
    lo, hi = list(map(float, lo)), list(map(float, hi))
    m = lo[k] + (hi[k] - lo[k]) / 2  # round-to-nearest or not, both halves use m
    if not lo[k] < m < hi[k]:
        raise ValueError("box too thin to split")
    a_hi, b_lo = list(hi), list(lo)
    a_hi[k] = m
    b_lo[k] = m
    return (lo, a_hi), (b_lo, hi)


def leaves_of(tree: Sequence, lo: Sequence[float], hi: Sequence[float]) -> list:
    """The leaf boxes of a preorder bisection tree (raises ValueError if malformed)."""
    out = []
    pos = 0

    def walk(lo, hi, depth):
        nonlocal pos
        if pos >= len(tree):
            raise ValueError("the cover tree ends early")
        node = tree[pos]
        pos += 1
        if node == "L":
            out.append((tuple(lo), tuple(hi)))
            return
        if not isinstance(node, int) or isinstance(node, bool) or not 0 <= node < len(lo):
            raise ValueError(f"cover tree entry {pos - 1} is not a state index or 'L'")
        if depth > 60:
            raise ValueError("the cover tree is deeper than 60")
        a, b = split(lo, hi, node)
        walk(*a, depth + 1)
        walk(*b, depth + 1)

    walk(list(lo), list(hi), 0)
    if pos != len(tree):
        raise ValueError("the cover tree has trailing entries")
    return out


def choose_split(lo, hi, scale: np.ndarray, pipe: Flowpipe) -> int:
    """The state to split: the widest relative to the scale of I."""
    w = (np.asarray(hi) - np.asarray(lo)) / scale
    return int(np.argmax(w))


def build_cover(loop: ClosedLoop, I: Box, goal: Box, domain: Box, horizon: float, *,
                settings: ReachSettings = ReachSettings(), max_leaves: int = 4096,
                max_seconds: float = 600.0, progress: Callable[[str], None] | None = None,
                target=None) -> tuple[Cover, str]:
    """Bisect I until the flowpipe of every leaf reaches the target (default the box
    ``goal``; a :class:`fpl_verify.proving.flowpipe.Target`) or a budget runs out.
    Returns the cover (failed leaves included, when it did not succeed) and a reason
    ("" on success)."""
    scale = np.maximum(np.asarray(I.width, float), 1e-12)
    t0 = time.monotonic()
    tree: list = []
    leaves: list[Flowpipe] = []
    failed: list[Flowpipe] = []
    count = [0]

    def go(lo, hi, depth):
        if time.monotonic() - t0 > max_seconds:
            raise _Fail(f"time budget {max_seconds:g} s spent")
        pipe = integrate(loop, lo, hi, goal=goal, domain=domain, horizon=horizon,
                         settings=settings, target=target)
        count[0] += 1
        if pipe.reached:
            tree.append("L")
            leaves.append(pipe)
            if progress and len(leaves) % 16 == 0:
                progress(f"reach: {len(leaves)} boxes proved, {count[0]} integrations, "
                         f"{time.monotonic() - t0:.1f} s")
            return
        if len(leaves) + 1 >= max_leaves:
            failed.append(pipe)
            raise _Fail(f"more than {max_leaves} boxes needed")
        k = choose_split(lo, hi, scale, pipe)
        try:
            a, b = split(lo, hi, k)
        except ValueError:
            failed.append(pipe)
            raise _Fail("a box became too thin to split") from None
        tree.append(k)
        go(*a, depth + 1)
        go(*b, depth + 1)

    try:
        go(list(I.lo), list(I.hi), 0)
    except _Fail as exc:
        bad = failed[-1] if failed else None
        where = (f"; last failure from [{', '.join(f'{v:.4g}' for v in bad.lo)}] .. "
                 f"[{', '.join(f'{v:.4g}' for v in bad.hi)}]: {bad.status} at t = "
                 f"{bad.time:.3g}") if bad else ""
        return Cover(tuple(tree), tuple(leaves)), str(exc) + where
    return Cover(tuple(tree), tuple(leaves)), ""


# --- the proof over a cover of I, in parallel ---------------------------------------------

REACH_FORMAT = "fpl-verify/reach-certificate/1"
VERIFIED = "VERIFIED"
NOT_VERIFIED = "NOT VERIFIED"
UNKNOWN = "UNKNOWN"


def presplit(I: Box, parts: int) -> tuple[list, list]:
    """Bisect I breadth-first (widest side relative to I first) into at least ``parts``
    boxes: (the tree prefix in preorder with None marking where each part's subtree
    goes, the part boxes in the same order)."""
    scale = np.maximum(np.asarray(I.width, float), 1e-12)

    def build(lo, hi, depth, want):
        if want <= 1:
            return [None], [(lo, hi)]
        k = int(np.argmax((np.asarray(hi) - np.asarray(lo)) / scale))
        a, b = split(lo, hi, k)
        ta, pa = build(*a, depth + 1, (want + 1) // 2)
        tb, pb = build(*b, depth + 1, want // 2)
        return [k] + ta + tb, pa + pb

    return build(list(map(float, I.lo)), list(map(float, I.hi)), 0, max(1, parts))


_LOOP: ClosedLoop | None = None


def _worker_init(policy, order) -> None:
    global _LOOP
    _LOOP = ClosedLoop.of(policy, order)


def _worker_cover(lo, hi, goal, domain, horizon, settings, max_leaves, deadline, target=None):
    I = Box(tuple(lo), tuple(hi))
    cover, why = build_cover(_LOOP, I, goal, domain, horizon, settings=settings,
                             max_leaves=max_leaves, max_seconds=max(1.0, deadline - time.time()),
                             target=target)
    return cover, why


WORKER_GRACE = 15.0  # seconds past the budget before a worker counts as stuck


def _cover_parts(ex, args, deadline, t0, progress) -> list:
    """Every part's (cover, why) from the executor ``ex`` (:mod:`fpl_verify.proving.cluster`:
    local processes or Dask workers), in the order of ``args``.

    Every wait honours the budget (``deadline``, time.time(), plus WORKER_GRACE): a
    worker that dies (multiprocessing.Pool would drop its task and wait forever) or
    does not answer in time is a SolverFailure, and the workers are killed at the end."""
    from .errors import SolverFailure
    from .solvers.workers import WorkerError, WorkerLost, WorkerTimeout

    results: dict[int, tuple] = {}
    try:
        for k, res in ex.map_unordered(_worker_cover, args, timeout=lambda: max(
                1.0, deadline - time.time()) + WORKER_GRACE):
            results[k] = res
            if progress:
                progress(f"reach: part {len(results)}/{len(args)} done, "
                         f"{time.monotonic() - t0:.1f} s")
    except WorkerTimeout:
        raise SolverFailure("a reach worker process did not answer within the budget "
                            f"(+{WORKER_GRACE:g} s); it was killed") from None
    except (WorkerLost, WorkerError) as exc:
        raise SolverFailure(f"the reach search failed: {exc}") from None
    return [results[k] for k in range(len(args))]


@dataclass(frozen=True)
class ReachResult:
    """VERIFIED when every leaf's flowpipe reached G; else why not (with the box)."""

    verdict: str
    reason: str
    cover: Cover | None
    settings: ReachSettings
    order: int
    seconds: float
    proved_fraction: float = 0.0  # of I's volume, by the leaves proved
    target: object = None  # the Target every leaf reached (None: the box G)
    engine: str = "codac"  # or "taylor<p>" (fpl_verify.proving.flowpipe)
    splits: tuple = ()  # taylor: per leaf of the cover, its split tree
    failures: tuple = ()  # taylor, not VERIFIED: (lo, hi, why, hull) of the cells not proved

    @property
    def reach_time(self) -> float:
        """The largest time at which a leaf's enclosure lies in G (each an upward-rounded
        sum of the steps, so at or above the exact time)."""
        return max((p.time for p in self.cover.leaves), default=0.0) if self.cover else 0.0


def time_text(reach_time: float, horizon: float) -> str:
    """"proves G within ... s, the horizon T is ... s" for a reach proof."""
    from fractions import Fraction

    from .certificate import horizon_text, seconds_text

    return (f"proves G within {seconds_text(Fraction(float(reach_time)), horizon)} s, "
            f"the horizon T is {horizon_text(horizon)} s")


def prove(policy, *, settings: ReachSettings = ReachSettings(), order: int = 4,
          max_leaves: int = 4096, max_seconds: float = 600.0, workers: int | None = None,
          progress: Callable[[str], None] | None = None, target=None,
          engine: str = "codac", scheduler: str | None = None) -> ReachResult:
    """Search a cover of I whose every leaf's flowpipe reaches the target (default G, a
    :class:`fpl_verify.proving.flowpipe.Target`; see the module doc). VERIFIED means
    every trace from I reaches the target within the reach time <= T without leaving X
    (the property itself only when the target lies in G).
    The integration runs in worker processes (one with ``workers=1``), or on the Dask
    scheduler at ``scheduler``: a crash in codac is a SolverFailure, not the end of the
    caller. The cover depends on ``workers`` (I is cut into 4 parts per worker; with a
    scheduler, default: its workers), not on where the parts run. ``engine``
    "taylor<p>": the compiled validated Taylor engine of order p
    (:func:`fpl_verify.proving.flowpipe.prove`, its own settings unless ``settings`` is a
    TaylorSettings; it runs on local processes)."""
    if engine != "codac":
        from .proving import flowpipe
        from .proving.cluster import current_scheduler

        if progress and (scheduler or current_scheduler()):
            progress(f"note: the {engine} engine runs on this machine's threads; the Dask "
                     "scheduler is used by the codac engine only (--reach-engine codac)")
        order = flowpipe.engine_order(engine)
        st = settings if isinstance(settings, flowpipe.TaylorSettings) \
            else flowpipe.TaylorSettings(order=order)
        return flowpipe.prove(policy, settings=st, max_leaves=max_leaves,
                              max_seconds=max_seconds, workers=workers, progress=progress,
                              target=target)
    from .proving.flowpipe import Target

    t0 = time.monotonic()
    pr = policy.problem
    target = Target.box(pr.goal_set) if target is None else target
    from .definedness import policy_expressions

    reason = (refused_reason(policy_expressions(policy)) or piecewise_reason(policy)
              or divisors_reason(policy))
    if reason is not None:
        return ReachResult(UNKNOWN, reason, None, settings, order, time.monotonic() - t0,
                           target=target)
    from .proving.cluster import Setup, cells_executor

    with cells_executor(scheduler, workers, setup=Setup(_worker_init, (policy, order)),
                        what="reach worker") as ex:
        prefix, parts = presplit(pr.initial_set, 1 if ex.size == 1 else 4 * ex.size)
        deadline = time.time() + max_seconds
        per_part = max(1, max_leaves // len(parts))
        args = [(lo, hi, pr.goal_set, pr.domain, float(pr.horizon), settings, per_part,
                 deadline, target) for lo, hi in parts]
        if progress:
            progress(f"reach: {len(args)} parts of I on {ex.where}")
        results = _cover_parts(ex, args, deadline, t0, progress)
    tree: list = []
    leaves: list[Flowpipe] = []
    it = iter(results)
    why = ""
    for node in prefix:
        if node is None:
            cover, w = next(it)
            tree.extend(cover.tree)
            leaves.extend(cover.leaves)
            why = why or w
        else:
            tree.append(node)
    vol = float(np.prod(pr.initial_set.width))
    frac = sum(float(np.prod(np.subtract(p.hi, p.lo))) for p in leaves if p.reached) / vol \
        if vol > 0 else 0.0
    seconds = time.monotonic() - t0
    if why:
        return ReachResult(UNKNOWN, f"{why} ({frac:.1%} of I's volume proved)", None,
                           settings, order, seconds, frac, target)
    late = [p for p in leaves if not p.time <= float(pr.horizon)]
    if late:  # integrate() stops at T, so this does not happen; never VERIFIED past T
        return ReachResult(NOT_VERIFIED, f"a leaf reaches G only at t = {late[0].time:.6g} s, "
                           f"after the horizon T = {pr.horizon:g} s", None, settings, order,
                           seconds, frac, target)
    return ReachResult(VERIFIED, "", Cover(tuple(tree), tuple(leaves)), settings, order,
                       seconds, 1.0, target)


def certificate_dict(result: ReachResult, policy, policy_path, cert_path) -> dict:
    """The file form of a VERIFIED reach proof, bound to its policy and problem files."""
    import os
    from pathlib import Path

    from . import __version__
    from .files import problem_to_dict, provenance, sha256_file, sha256_json
    from .proving.flowpipe import Target
    from .solvers.rounding import import_codac

    assert result.verdict == VERIFIED and result.cover is not None
    rel = os.path.relpath(Path(policy_path).resolve(), Path(cert_path).resolve().parent)
    codac = import_codac()
    version = getattr(getattr(codac, "version", None), "__version__", "") or "unknown"
    if result.engine != "codac":  # the compiled Taylor engine: its settings and split trees
        return {
            "format": REACH_FORMAT,
            "policy": {"path": rel, "sha256": sha256_file(policy_path)},
            "problem": {"sha256": sha256_json(problem_to_dict(policy.problem))},
            "states": [s.name for s in policy.problem.states],
            "engine": result.engine,
            "settings": result.settings.to_json(),
            "target": (result.target or Target.box(policy.problem.goal_set)).to_json(),
            "cover": {"tree": list(result.cover.tree), "leaves": len(result.cover.leaves)},
            "leaves": [{"time": p.time, "steps": p.steps, "splits": list(t)}
                       for p, t in zip(result.cover.leaves, result.splits)],
            "verdict": VERIFIED,
            "reach_time": result.reach_time,
            "seconds": round(result.seconds, 3),
            "solver": {"backend": "fpl-verify " + result.engine, "version": __version__},
            "provenance": provenance(tool=f"fpl-verify {__version__}"),
        }
    return {
        "format": REACH_FORMAT,
        "policy": {"path": rel, "sha256": sha256_file(policy_path)},
        "problem": {"sha256": sha256_json(problem_to_dict(policy.problem))},
        "states": [s.name for s in policy.problem.states],
        "settings": result.settings.to_json() | {"order": result.order},
        "target": (result.target or Target.box(policy.problem.goal_set)).to_json(),
        "cover": {"tree": list(result.cover.tree), "leaves": len(result.cover.leaves)},
        "leaves": [{"time": p.time, "steps": p.steps, "seconds": round(p.seconds, 4)}
                   for p in result.cover.leaves],
        "verdict": VERIFIED,
        "reach_time": result.reach_time,
        "seconds": round(result.seconds, 3),
        "solver": {"backend": "codac", "version": str(version)},
        "provenance": provenance(tool=f"fpl-verify {__version__}"),
    }


def _recheck_leaf(lo, hi, goal, domain, horizon, settings, target=None):
    return integrate(_LOOP, lo, hi, goal=goal, domain=domain, horizon=horizon,
                     settings=settings, target=target)


def recheck_cover(policy, tree: Sequence, settings: ReachSettings, order: int, *,
                  workers: int | None = None, timeout: float = 600.0,
                  scheduler: str | None = None, target=None, splits=None
                  ) -> tuple[str, str, float]:
    """Integrate every leaf of a recorded cover again into ``target`` (default the box
    G): (verdict, reason, reach time), in local processes or on the Dask scheduler at
    ``scheduler``. Raises SolverFailure when ``timeout`` seconds pass first (no verdict).
    With TaylorSettings (a file that names its engine): the compiled engine replays the
    leaves' ``splits`` trees (on local processes)."""
    from .proving import flowpipe

    if isinstance(settings, flowpipe.TaylorSettings):
        return flowpipe.recheck(policy, tree, splits or (), settings, target=target,
                                workers=workers, timeout=timeout)
    from .errors import SolverFailure

    pr = policy.problem
    from .definedness import policy_expressions

    reason = (refused_reason(policy_expressions(policy)) or piecewise_reason(policy)
              or divisors_reason(policy))
    if reason is not None:
        return UNKNOWN, reason, 0.0
    boxes = leaves_of(tree, pr.initial_set.lo, pr.initial_set.hi)
    args = [(lo, hi, pr.goal_set, pr.domain, float(pr.horizon), settings, target)
            for lo, hi in boxes]
    deadline = time.monotonic() + timeout
    late = SolverFailure(f"the reach re-check ran out of time ({timeout:g} s, "
                         f"{len(args)} leaves); give more with --timeout")
    from .proving.cluster import Setup, cells_executor
    from .solvers.workers import WorkerError, WorkerLost, WorkerTimeout

    # chunks of leaves; every wait bounded by the deadline (a dead worker is a solver
    # failure at once, not a wait for the whole timeout)
    done: dict[int, list] = {}
    try:
        with cells_executor(scheduler, workers, setup=Setup(_worker_init, (policy, order)),
                            what="reach worker") as ex:
            size = max(1, len(args) // (8 * ex.size))
            chunks = [args[i:i + size] for i in range(0, len(args), size)]
            for k, out in ex.map_unordered(_recheck_leaves, [(c,) for c in chunks],
                                           timeout=lambda: max(0.01, deadline - time.monotonic())):
                done[k] = out
    except WorkerTimeout:
        raise late from None
    except (WorkerLost, WorkerError) as exc:
        raise SolverFailure(f"the reach re-check failed: {exc}") from None
    pipes = [p for k in range(len(chunks)) for p in done[k]]
    # integrate() stops at the horizon; a leaf past it is never proved (checked again here:
    # the times the file records are never read, only these recomputed ones)
    bad = [p for p in pipes if not p.reached or not p.time <= float(pr.horizon)]
    if bad:
        p = bad[0]
        return (NOT_VERIFIED, f"{len(bad)} of {len(pipes)} leaves not proved; the first, "
                f"[{', '.join(f'{v:.6g}' for v in p.lo)}] .. [{', '.join(f'{v:.6g}' for v in p.hi)}]"
                f": {p.status} at t = {p.time:.4g}", 0.0)
    return VERIFIED, "", max(p.time for p in pipes)


def leaves_of_file(d: dict, I: Box, name: str) -> list:
    """The leaf boxes of the cover tree a reach or composite file records, BadInput if the
    tree is malformed or has more than MAX_LEAVES leaves (a re-check must end)."""
    from .errors import BadInput

    try:
        boxes = leaves_of(d["cover"]["tree"], I.lo, I.hi)
    except ValueError as exc:
        raise BadInput(f"the cover tree is malformed: {exc}", file=name,
                       path="$.cover.tree") from None
    if len(boxes) > MAX_LEAVES:
        raise BadInput(f"the cover has {len(boxes)} leaves, more than {MAX_LEAVES}",
                       file=name, path="$.cover.tree")
    return boxes


def settings_of_file(d: dict, name: str):
    """(settings, order) a reach certificate records: TaylorSettings when it names its
    engine ("taylor<p>"), else the codac engine's ReachSettings; BadInput if malformed."""
    from .errors import BadInput
    from .proving import flowpipe

    st = dict(d["settings"])
    if "engine" in d:
        try:
            order = flowpipe.engine_order(d["engine"])
            s = flowpipe.TaylorSettings.from_json(st)
        except (ValueError, TypeError) as exc:
            raise BadInput(f"the engine or its settings are invalid: {exc}", file=name,
                           path="$.settings") from None
        if s.order != order:
            raise BadInput(f"the engine {d['engine']} and settings.order {s.order} differ",
                           file=name, path="$.settings.order")
        return s, order
    order = int(st.pop("order"))
    if st["kink_step"] > st["step"] or st["min_step"] > st["kink_step"]:
        raise BadInput("the steps must satisfy min_step <= kink_step <= step", file=name,
                       path="$.settings")
    try:
        return ReachSettings(**st), order
    except TypeError as exc:
        raise BadInput(f"settings of another engine without an engine field: {exc}", file=name,
                       path="$.settings") from None


def splits_of_file(d: dict, leaves: int, name: str):
    """The split tree of every leaf (compiled engine's files; None for the codac engine's),
    BadInput if missing or malformed."""
    from .errors import BadInput
    from .proving import flowpipe

    if "engine" not in d:
        return None
    recs = d.get("leaves")
    if not isinstance(recs, list) or len(recs) != leaves:
        raise BadInput(f"the file records {len(recs) if isinstance(recs, list) else 'no'} "
                       f"leaves, the cover has {leaves}", file=name, path="$.leaves")
    out, total = [], 0
    for i, r in enumerate(recs):
        try:
            out.append(flowpipe.parse_splits(r.get("splits"), f"split tree of leaf {i}"))
        except (ValueError, TypeError, AttributeError) as exc:
            raise BadInput(f"{exc}", file=name, path=f"$.leaves[{i}].splits") from None
        total += len(out[-1])
        if total > flowpipe.MAX_NODES:
            raise BadInput(f"the split trees have more than {flowpipe.MAX_NODES} nodes",
                           file=name, path="$.leaves")
    return out


def _recheck_leaves(chunk):
    return [_recheck_leaf(*a) for a in chunk]
