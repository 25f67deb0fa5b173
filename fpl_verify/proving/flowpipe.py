"""Flowpipes: where a validated enclosure must end (:class:`Target`), and the compiled
validated Taylor integrator over a batch of boxes.

A target is the set a flowpipe must enter for its box to be done: the goal box G (the
default, the reach method's original meaning) or an ellipsoid
``Omega = {x : (x - m)' P (x - m) <= level}`` (a region of attraction proven elsewhere,
branch ``roa``). The ellipsoid test is done on the enclosure's own Lohner form
``c + B r`` (r in an interval vector), not on its box hull: with ``d = c - m``,
``(d + B r)' P (d + B r) = d'Pd + 2 d'PB r + r'(B'PB) r`` is bounded above in
outward-rounded interval arithmetic (compiled, :mod:`fpl_verify.proving.flowpipe_runtime`)
and compared with ``level``. P, m and level are the doubles given, taken exactly.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BOX = "box"
ELLIPSOID = "ellipsoid"

_RUNTIME = Path(__file__).with_name("flowpipe_runtime.py")
_LOCK = threading.Lock()
_MODULE = None


def runtime():
    """The compiled flowpipe runtime: interval_runtime's text with this package's
    flowpipe_runtime appended (one module, so the primitives are interval_runtime's own),
    loaded once per process through the on-disk kernel cache (in memory without one)."""
    global _MODULE
    with _LOCK:
        if _MODULE is None:
            from ..interval_kernel import _RUNTIME as BASE
            from ..simulate import _cached_module

            src = BASE.read_text() + "\n\n# ---- flowpipe_runtime.py ----\n" + _RUNTIME.read_text()
            module = _cached_module(src)
            if module is None:
                namespace: dict = {"__name__": "fpl_verify_flowpipe_runtime_mem"}
                text = src.replace("\nCACHE = True\n", "\nCACHE = False\n")
                exec(compile(text, str(_RUNTIME), "exec"), namespace)  # noqa: S102 (our files)
                module = type("FlowpipeRuntime", (), namespace)
            _MODULE = module
        return _MODULE


def _floats(values, what: str) -> tuple[float, ...]:
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{what}: {v!r} is not a number")
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"{what}: {v!r} is not finite")
        out.append(f)
    return tuple(out)


@dataclass(frozen=True)
class Target:
    """Where a flowpipe is done: ``kind`` BOX (``lo``/``hi``) or ELLIPSOID
    (``center`` m, ``P`` row-major n x n, ``level``): {x : (x - m)' P (x - m) <= level}.
    Every number is a double taken as its exact value."""

    kind: str
    lo: tuple[float, ...] = ()
    hi: tuple[float, ...] = ()
    center: tuple[float, ...] = ()
    P: tuple[tuple[float, ...], ...] = ()
    level: float = 0.0

    def __post_init__(self):
        if self.kind == BOX:
            lo, hi = _floats(self.lo, "target lo"), _floats(self.hi, "target hi")
            if not lo or len(lo) != len(hi) or any(a > b for a, b in zip(lo, hi)):
                raise ValueError("a box target needs lo <= hi of one length")
            object.__setattr__(self, "lo", lo)
            object.__setattr__(self, "hi", hi)
        elif self.kind == ELLIPSOID:
            m = _floats(self.center, "target center")
            rows = tuple(_floats(row, "target P") for row in self.P)
            if not m or len(rows) != len(m) or any(len(r) != len(m) for r in rows):
                raise ValueError("an ellipsoid target needs an n-vector center and an n x n P")
            (level,) = _floats([self.level], "target level")
            object.__setattr__(self, "center", m)
            object.__setattr__(self, "P", rows)
            object.__setattr__(self, "level", level)
        else:
            raise ValueError(f"unknown target kind {self.kind!r} (box or ellipsoid)")

    @classmethod
    def box(cls, box) -> Target:
        """The box target of a :class:`fpl_verify.problem.Box` (or any lo/hi pair)."""
        return cls(BOX, lo=tuple(box.lo), hi=tuple(box.hi))

    @classmethod
    def ellipsoid(cls, center: Sequence[float], P, level: float) -> Target:
        return cls(ELLIPSOID, center=tuple(center), P=tuple(tuple(r) for r in np.asarray(P)),
                   level=level)

    @property
    def dim(self) -> int:
        return len(self.lo) if self.kind == BOX else len(self.center)

    @property
    def matrix(self) -> np.ndarray:
        return np.array(self.P, float).reshape(self.dim, self.dim)

    def contains_box(self, lo: Sequence[float], hi: Sequence[float]) -> bool:
        """True only if the box [lo, hi] lies inside the target (sound)."""
        lo = np.asarray(lo, float)
        hi = np.asarray(hi, float)
        if self.kind == BOX:
            return bool(np.all(lo >= np.asarray(self.lo)) and np.all(hi <= np.asarray(self.hi)))
        n = self.dim
        return self._quad(lo, hi, np.eye(n), np.zeros(n), np.zeros(n)) <= self.level

    def contains_form(self, c: Sequence[float], B, rlo: Sequence[float],
                      rhi: Sequence[float]) -> bool:
        """True only if every x = c + B r, r in [rlo, rhi], lies inside the target (sound;
        c and B doubles). A box target tests the form's outward-rounded box hull."""
        c = np.asarray(c, float)
        B = np.ascontiguousarray(B, float).reshape(c.size, -1)
        rlo = np.asarray(rlo, float)
        rhi = np.asarray(rhi, float)
        if self.kind == ELLIPSOID:
            return self._quad(c, c, B, rlo, rhi) <= self.level
        lo, hi = form_hull(c, B, rlo, rhi)
        return self.contains_box(lo, hi)

    def _quad(self, clo, chi, B, rlo, rhi) -> float:
        from ..interval_kernel import to_nearest

        rt = runtime()
        arr = [np.ascontiguousarray(a, np.float64) for a in (clo, chi, B, rlo, rhi)]
        if not all(np.all(np.isfinite(a)) for a in arr):
            return math.inf
        with to_nearest():
            return float(rt.quad_upper(*arr, np.asarray(self.center, np.float64),
                                       np.ascontiguousarray(self.matrix)))

    def to_json(self) -> dict:
        if self.kind == BOX:
            return {"kind": BOX, "lo": list(self.lo), "hi": list(self.hi)}
        return {"kind": ELLIPSOID, "center": list(self.center),
                "P": [list(r) for r in self.P], "level": self.level}

    @classmethod
    def from_json(cls, d: dict) -> Target:
        """The target a file records (ValueError naming what is wrong)."""
        if not isinstance(d, dict):
            raise ValueError("the target is not an object")
        kind = d.get("kind")
        if kind == BOX:
            return cls(BOX, lo=tuple(d.get("lo", ())), hi=tuple(d.get("hi", ())))
        if kind == ELLIPSOID:
            P = d.get("P", ())
            if not isinstance(P, list) or not all(isinstance(r, list) for r in P):
                raise ValueError("the ellipsoid's P is not a list of rows")
            return cls(ELLIPSOID, center=tuple(d.get("center", ())),
                       P=tuple(tuple(r) for r in P), level=d.get("level"))
        raise ValueError(f"unknown target kind {kind!r} (box or ellipsoid)")

    def describe(self) -> str:
        if self.kind == BOX:
            return "the box [" + ", ".join(f"[{a:g}, {b:g}]" for a, b in zip(self.lo, self.hi)) + "]"
        return f"the ellipsoid (x - m)' P (x - m) <= {self.level:g} around m = {list(self.center)}"

    def inside_box(self, box) -> bool:
        """True only if the whole target lies in ``box`` (exact for a box target; an
        ellipsoid is never claimed here: that is the region-of-attraction proof's part)."""
        if self.kind != BOX:
            return False
        return all(a >= b for a, b in zip(self.lo, box.lo)) and \
            all(a <= b for a, b in zip(self.hi, box.hi))


def form_hull(c, B, rlo, rhi) -> tuple[np.ndarray, np.ndarray]:
    """An outward-rounded box hull of {c + B r : r in [rlo, rhi]} (c, B doubles)."""
    c = np.asarray(c, float)
    B = np.asarray(B, float)
    lo = B.clip(max=0) @ np.asarray(rhi, float) + B.clip(min=0) @ np.asarray(rlo, float)
    hi = B.clip(min=0) @ np.asarray(rhi, float) + B.clip(max=0) @ np.asarray(rlo, float)
    # every product and sum of the two matrix-vector products rounded once per operation:
    # a relative error of at most (n + 1) u per term; widen by that much of the magnitudes
    n = max(1, B.shape[1])
    mag = np.abs(B) @ np.maximum(np.abs(rlo), np.abs(rhi))
    slack = (n + 2) * 2.0**-52 * (mag + np.abs(c)) + 2.0**-1000
    return np.nextafter(c + lo - slack, -np.inf), np.nextafter(c + hi + slack, np.inf)


def target_of_file(d: dict, problem, name: str) -> Target | None:
    """The target a reach certificate records (None when it records none: the box G),
    checked against the problem's dimension; BadInput naming what is wrong."""
    from ..errors import BadInput

    if "target" not in d:
        return None
    try:
        target = Target.from_json(d["target"])
    except (ValueError, TypeError) as exc:
        raise BadInput(f"the target is malformed: {exc}", file=name, path="$.target") from None
    if target.dim != problem.n:
        raise BadInput(f"the target has {target.dim} dimensions, the problem {problem.n}",
                       file=name, path="$.target")
    return target


# --- the compiled validated Taylor integrator ------------------------------------------------
#
# One step of length h from the Lohner set S = {c + B r : r in [r]} (X its box hull):
#  1. a priori enclosure E (Picard-Lindeloef on the saturated, Lipschitz closed loop f):
#     X + [0, h] f(E0) within E0, E = X + [0, h] f(E0); E must lie in the domain X_dom
#     (the domain check at every step: every trace stays in E on [t, t + h]);
#  2. the saturation mode on E: where every input's raw value lies on one side of each of
#     its bounds over E, the closed loop is the smooth f_q of that mode along every trace;
#     then x(t+h) = T(x0) + R, T(x0) = x0 + sum_{j<p} h^j/j! f_q^[j](x0) (Lie derivatives
#     by sympy, compiled as tapes), R in h^p/p! f_q^[p](E) (Lagrange);
#     where an input straddles a bound on E (settings.straddle FIRST_ORDER, the step of
#     files written before CHORD_TAYLOR; and of any loop that is not input-affine): the
#     first-order step on the Lipschitz loop, T(x0) = x0 + h f(x0), R in (h^2/2) J(E) f(E)
#     with sat' enclosed in [0, 1] (a superset of Clarke's generalised Jacobian, so the
#     mean-value inclusion holds), at a step of at most kink_step (for input-affine loops
#     the chord surrogate of that step, below); its interval Jacobian forgets the
#     feedback's correlation at every step (measured on the car: the wall);
#     (CHORD_TAYLOR, input-affine F = f0(x) + G(x) u) the chord-Taylor step, next;
#  2b. the chord-Taylor step. The raw values along every trace from the set S over
#     [t, t + h] lie in P_j = pi_j(E) meet [pi_j(c) + (grad pi_j(hull(X, c)) B) [r]
#     + [0, h] grad pi_j(E) . f(E)] (mean value over S; pi(x(s)) - pi(x(0)) is the
#     integral of grad pi . f along x, which stays in E); the same P decides the mode of
#     a smooth step above. Over P_j, sat_j(z) = l_j z + mu_j + w_j(z) with |w_j| <= d_j:
#     l_j the chord slope of the clip over P_j (any l in [0, 1] is sound; the chord is the
#     least-area relaxation of a clipped linear unit), [e_lo, e_hi] the exact range of
#     sat(z) - l z over P_j (piecewise linear: ends and kinks), mu its midpoint, d its
#     half-width (outward; a pure mode has l in {0, 1}, d = 0). So every trace solves
#     x' = f_l(x) + G(x) w(t), f_l(x) = F(x, l o pi(x) + mu) smooth, |w_j(t)| <= d_j.
#     Let y solve y' = f_l(y), y(t) = x(t). Its order-p Taylor step is the smooth one
#     above on f_l's own tapes (Lie derivatives over x, l and mu fixed), its a priori
#     box E_l computed for f_l (Picard-Lindeloef again), remainder h^p/p! f_l^[p](E_l).
#     The gap e = x - y: e' = Jbar(s) e + G(x) w, Jbar(s) the mean of D f_l on the
#     segment [y, x], which lies in the box W = hull(E, E_l), so componentwise
#     D+|e_i| <= M_ii |e_i| + sum_{k != i} M_ik |e_k| + D_i with M_ii = max(0, sup J_ii),
#     M_ik = sup |J_ik| over W (J = D f_l) and D_i = sum_j |G_ij(E)| d_j. M is Metzler,
#     so by the comparison theorem for quasimonotone systems (Mueller / Kamke; W. Walter,
#     Differential and Integral Inequalities, 1970, section 12; the same bound as
#     Kapela & Zgliczynski, "A Lohner-type algorithm for control systems and ordinary
#     differential inclusions", DCDS-B 11 (2009), for x' in f(x) + [delta])
#     |e(h)| <= int_0^h e^{M s} D ds = h D + h^2/2 M D + sum_{k>=2} h^{k+1}/(k+1)! M^k D
#     <= h D + h^2/2 M D + (h^3 a / 6) e^{h a} ||M D||_inf 1, a = ||M||_inf (M >= 0
#     entrywise, so M^k v <= a^{k-1} ||M v|| 1, and sum_{j>=1} x^j/(j+2)! <= x e^x / 6).
#     The step's enclosure is y's Lohner step plus the box [-z, z] of that bound (z
#     outward, e^x by libm widened as everywhere); the step size is controlled by the
#     remainder and by z (about h^2 while d comes from E's reach), never below kink_step;
#     x(t + h) also lies in E. A search splits a set whose own raw range (P with h = 0)
#     straddles with d_j above straddle_split of input j's range, along the frame
#     direction contributing most to pi_j (recorded in the split tree like any split);
#  3. mean-value form: T(S) in T(c) + J_T(hull(X, c)) B [r] (J_T the interval Jacobian of the
#     Taylor map, from the tapes' own derivatives);
#  4. new frame: c' = mid(q), q = T(c) + R; B' the Q of a QR factorisation of mid(A B) with
#     its columns scaled by rad(r) (largest first); inv(B') enclosed rigorously as
#     B'^T + [-e, e], e = ||B'^T|| delta / (1 - delta), delta >= ||I - B'^T B'||
#     (outward); r' = inv(B') (q - c') + (inv(B') A B) [r].
# Every interval operation is interval_runtime's (round to nearest, one ulp outward); c',
# B' are plain doubles (any invertible B' is sound).
# Where a set grows wider than split_width (relative to the domain), the CURRENT set is
# split in two along its widest frame direction (r_k at its midpoint double: the halves'
# union is the set) and both continue from where it is. A cell's record is this split
# tree: "L" (a leaf: reached the target) or [steps, k] (after `steps` steps split along
# r_k), in preorder; a re-check replays it (the decisions come from the file, every
# enclosure is recomputed).

ENGINE_PREFIX = "taylor"
(RUNNING, REACHED, SPLIT, LEFT, STALLED, HORIZON, BLEWUP, PAUSED, UNDEFINED) = range(9)
STATUS_TEXT = {REACHED: "reached", SPLIT: "split", LEFT: "left the domain",
               STALLED: "step size underflow", HORIZON: "horizon", BLEWUP: "enclosure too wide",
               PAUSED: "paused", UNDEFINED: "closed loop not defined on the enclosure"}
FIRST_ORDER, CHORD_TAYLOR = 0, 1  # the step where an input straddles a bound (settings.straddle)
MAX_NODES = 400_000  # nodes of all the split trees of one proof (a re-check must end)


@dataclass(frozen=True)
class TaylorSettings:
    """order p (remainder h^p/p! f^[p]); step: the largest step; kink_step: the largest
    first-order step (an input straddling a bound); min_step: below it a step fails;
    split_width / max_width: relative to the domain's width, a set wider than split_width
    and than split_growth times its width since its last split splits (in a search), a
    set wider than max_width fails; tolerance: the step-size control's target width of
    the remainder (relative); growth: the largest step-size increase; max_splits: splits
    along one path; straddle: the step where an input straddles a bound (FIRST_ORDER, or
    CHORD_TAYLOR for input-affine loops; a file without it means FIRST_ORDER);
    straddle_split: in a search, a set whose own raw range straddles with a chord
    disturbance above this fraction of the input's range splits (0: never);
    straddle_normal: such a split is made in the switching surface's normal coordinate
    (1) or along the frame direction contributing most to the raw value (0; a file
    without it). Only the search reads the last two: a re-check takes the splits from
    the file's split trees."""

    order: int = 3  # measured: benchmarks/results/reach.md (fewest leaves, fastest on duffing)
    step: float = 0.1
    kink_step: float = 0.002
    min_step: float = 1e-6
    split_width: float = 0.01
    max_width: float = 0.1
    split_growth: float = 1.3
    tolerance: float = 1e-5
    growth: float = 1.5
    max_steps: int = 100000
    max_splits: int = 40
    straddle: int = CHORD_TAYLOR
    straddle_split: float = 0.03
    straddle_normal: int = 0  # 1 measured worse on the car (composite_car_cover.md)

    @property
    def engine(self) -> str:
        return f"{ENGINE_PREFIX}{self.order}"

    def to_json(self) -> dict:
        return {"order": self.order, "step": self.step, "kink_step": self.kink_step,
                "min_step": self.min_step, "split_width": self.split_width,
                "max_width": self.max_width, "split_growth": self.split_growth,
                "tolerance": self.tolerance,
                "growth": self.growth, "max_steps": self.max_steps,
                "max_splits": self.max_splits, "straddle": self.straddle,
                "straddle_split": self.straddle_split, "straddle_normal": self.straddle_normal}

    @classmethod
    def from_json(cls, d: dict) -> TaylorSettings:
        """ValueError naming what is wrong (types and ranges; the schema checked keys).
        A file without ``straddle`` was written before the chord-Taylor step: its
        straddling steps are the first-order ones (FIRST_ORDER)."""
        s = cls(**({"straddle": FIRST_ORDER, "straddle_split": 0.0, "straddle_normal": 0}
                   | dict(d)))
        ints = ("order", "max_steps", "max_splits", "straddle", "straddle_normal")
        for k, v in s.to_json().items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or \
                    (k in ints and not isinstance(v, int)) or not math.isfinite(v):
                raise ValueError(f"setting {k} = {v!r} is not a {'whole ' if k in ints else ''}number")
        if s.straddle_normal not in (0, 1):
            raise ValueError(f"straddle_normal {s.straddle_normal} is neither 0 nor 1")
        if s.straddle not in (FIRST_ORDER, CHORD_TAYLOR):
            raise ValueError(f"straddle {s.straddle} is neither {FIRST_ORDER} (first order) "
                             f"nor {CHORD_TAYLOR} (chord-Taylor)")
        if not 2 <= s.order <= 8:
            raise ValueError(f"order {s.order} is outside 2 .. 8")
        if not (0 < s.min_step <= s.kink_step <= s.step <= 10):
            raise ValueError("the steps must satisfy 0 < min_step <= kink_step <= step <= 10")
        if not (0 < s.split_width <= s.max_width <= 10 and 0 < s.tolerance <= 1
                and 1 <= s.growth <= 4 and 1 <= s.max_steps <= 10**7
                and 1 < s.split_growth <= 100
                and 0 <= s.max_splits <= 60 and 0 <= s.straddle_split <= 1):
            raise ValueError("a setting is out of range (0 < split_width <= max_width <= 10, "
                             "0 < tolerance <= 1, 1 <= growth <= 4, max_splits <= 60)")
        return s


def engine_order(engine: str) -> int:
    """The order of an engine name "taylor<p>" (ValueError for any other name)."""
    if isinstance(engine, str) and engine.startswith(ENGINE_PREFIX) and \
            engine[len(ENGINE_PREFIX):].isdigit():
        return int(engine[len(ENGINE_PREFIX):])
    raise ValueError(f"unknown engine {engine!r} (taylor<p>)")


def _modes(m: int):
    import itertools

    # mode q = sum_j code_j 3^j: code 0 lower bound, 1 free, 2 upper bound
    return [tuple(reversed(t)) for t in itertools.product(range(3), repeat=m)]


class TaylorLoop:
    """The closed loop's tapes for the compiled integrator (see the module's notes):
    the saturated loop f, the raw policy, and per saturation mode the Lie derivatives
    f^[1..p] of the mode's smooth closed loop."""

    def __init__(self, states, inputs, dynamics, raw, U, order: int):
        import sympy as sp

        from ..expr import exact_value, private_symbols
        from ..interval_kernel import NotInGrammar, build_tape

        if order < 2:
            raise ValueError("the Taylor engine needs order >= 2")
        self.n, self.m, self.order = len(states), len(inputs), int(order)
        self.Ulo = np.array([float(a) for a in U.lo])
        self.Uhi = np.array([float(b) for b in U.hi])
        bounds = [(exact_value(a), exact_value(b)) for a, b in zip(U.lo, U.hi)]
        sat = [sp.Min(sp.Max(e, lo), hi) for e, (lo, hi) in zip(raw, bounds)]
        f = [e.xreplace(dict(zip(inputs, sat))) for e in dynamics]
        tapes = []
        # input-affine dynamics (dF/du free of u): the chord surrogate of a kink step
        self.affine = all(not sp.diff(e, u).has(*inputs) for e in dynamics for u in inputs)
        try:
            tapes.append(build_tape(states, f, gradients=True))
            tapes.append(build_tape(states, list(raw), gradients=True))
            if self.affine:
                lam = private_symbols("lambda", self.m, real=True)
                sub = {u: lj * e for u, lj, e in zip(inputs, lam, raw)}
                tapes.append(build_tape(tuple(states) + tuple(lam),
                                        [e.xreplace(sub) for e in dynamics], gradients=True))
                zero = dict.fromkeys(inputs, 0)
                tapes.append(build_tape(states, [sp.diff(e, u).xreplace(zero) for e in dynamics
                                                 for u in inputs], gradients=False))
            else:  # placeholders (never evaluated)
                tapes += [tapes[0], tapes[1]]
            chord_tapes = self._chord_tapes(states, inputs, dynamics, raw, build_tape,
                                            private_symbols)
            for mode in _modes(self.m):
                us = [bounds[j][0] if k == 0 else bounds[j][1] if k == 2 else raw[j]
                      for j, k in enumerate(mode)]
                fq = [e.xreplace(dict(zip(inputs, us))) for e in dynamics]
                lie = [fq]
                for _ in range(self.order - 1):
                    lie.append([sp.Add(*[sp.diff(g, x) * fx for x, fx in zip(states, fq)])
                                for g in lie[-1]])
                tapes.append(build_tape(states, [e for row in lie[:-1] for e in row],
                                        gradients=True))
                tapes.append(build_tape(states, lie[-1], gradients=False))
            tapes += chord_tapes
        except NotInGrammar as exc:
            raise ValueError(f"the Taylor engine cannot take the closed loop: {exc}") from None
        self.chord_base = 4 + 2 * 3**self.m  # the chord-Taylor step's three tapes
        # the raw policy's gradients are defined (its mean-value range is then usable)
        self.raw_smooth = bool(np.all(tapes[1][1] >= 0))
        for _tape, gout in tapes[:1] + tapes[2:3] + tapes[4:self.chord_base:2] + \
                tapes[self.chord_base:self.chord_base + 2] * self.affine:
            if np.any(gout < 0):
                raise ValueError("the Taylor engine needs the closed loop's derivatives, "
                                 "and one is not defined (Heaviside or sign)")
        K = len(tapes)
        L = max(t.size for t, _ in tapes)
        Cn = max(max(1, t.const_lo.size) for t, _ in tapes)
        no = max(len(t.outputs) for t, _ in tapes)
        self.codes = np.zeros((K, L, 3), np.int64)
        self.cls = np.zeros((K, Cn))
        self.chs = np.zeros((K, Cn))
        self.lens = np.zeros(K, np.int64)
        self.vends = np.zeros(K, np.int64)
        self.outs = np.zeros((K, no), np.int64)
        self.gouts = np.zeros((K, no, max(1, self.n + 2 * self.m)), np.int64)
        for k, (t, g) in enumerate(tapes):
            self.codes[k, :t.size] = t.code
            self.cls[k, :t.const_lo.size] = t.const_lo
            self.chs[k, :t.const_hi.size] = t.const_hi
            self.lens[k] = t.size
            self.vends[k] = t.value_end
            self.outs[k, :len(t.outputs)] = t.outputs
            self.gouts[k, :g.shape[0], :g.shape[1]] = np.maximum(g, 0)

    def _chord_tapes(self, states, inputs, dynamics, raw, build_tape, private_symbols):
        """The chord-Taylor step's tapes over (x, l, mu) (input-affine dynamics; else
        placeholders, never evaluated): f_l(x) = F(x, l o pi(x) + mu) with its gradients,
        its Lie derivatives f_l^[1..p-1] (gradients), and f_l^[p] (l, mu constants of the
        flow: d/dt of them is 0)."""
        import sympy as sp

        if not self.affine:
            t = build_tape(states, [sp.Integer(0)] * self.n, gradients=False)
            return [t, t, t]
        lam = private_symbols("lambda", self.m, real=True)
        mu = private_symbols("mu", self.m, real=True)
        sub = {u: lj * e + mj for u, lj, mj, e in zip(inputs, lam, mu, raw)}
        fl = [e.xreplace(sub) for e in dynamics]
        lie = [fl]
        for _ in range(self.order - 1):
            lie.append([sp.Add(*[sp.diff(g, x) * fx for x, fx in zip(states, fl)])
                        for g in lie[-1]])
        over = tuple(states) + tuple(lam) + tuple(mu)
        return [build_tape(over, fl, gradients=True),
                build_tape(over, [e for row in lie[:-1] for e in row], gradients=True),
                build_tape(over, lie[-1], gradients=False)]

    @classmethod
    def of(cls, policy, order: int) -> TaylorLoop:
        pr = policy.problem
        return cls(pr.states, pr.inputs, pr.f, policy.raw_expressions(), pr.input_box, order)

    def tape_args(self) -> tuple:
        return (self.codes, self.cls, self.chs, self.lens, self.vends, self.outs, self.gouts,
                self.order, self.Ulo, self.Uhi, self.affine, self.chord_base, self.raw_smooth)


def _target_args(target: Target, n: int) -> tuple:
    if target.kind == BOX:
        return (0, np.array(target.lo), np.array(target.hi), np.zeros(n), np.zeros((n, n)), 0.0)
    return (1, np.zeros(n), np.zeros(n), np.array(target.center), np.ascontiguousarray(target.matrix),
            float(target.level))


class Sets:
    """A batch of Lohner sets {C[s] + B[s] r : r in [Rlo[s], Rhi[s]]} at times T[s]."""

    def __init__(self, C, B, Rlo, Rhi, T, H, nsteps):
        self.C, self.B, self.Rlo, self.Rhi = C, B, Rlo, Rhi
        self.T, self.H, self.nsteps = T, H, nsteps

    @classmethod
    def of_boxes(cls, boxes, step: float) -> Sets:
        """Each box [lo, hi] as c = its midpoint double, B = I, r = [lo - c, hi - c]
        rounded outward (so that c + B r holds the box)."""
        lo = np.array([b[0] for b in boxes], float).reshape(len(boxes), -1)
        hi = np.array([b[1] for b in boxes], float).reshape(lo.shape)
        S, n = lo.shape
        c = np.minimum(np.maximum(0.5 * lo + 0.5 * hi, lo), hi)
        rlo = np.minimum(np.nextafter(lo - c, -np.inf), 0.0)
        rhi = np.maximum(np.nextafter(hi - c, np.inf), 0.0)
        B = np.repeat(np.eye(n)[None], S, axis=0)
        return cls(c, B, rlo, rhi, np.zeros(S), np.full(S, float(step)), np.zeros(S, np.int64))

    def __len__(self) -> int:
        return self.C.shape[0]

    def take(self, idx) -> Sets:
        idx = np.asarray(idx, np.int64)
        return Sets(self.C[idx].copy(), self.B[idx].copy(), self.Rlo[idx].copy(),
                    self.Rhi[idx].copy(), self.T[idx].copy(), self.H[idx].copy(),
                    self.nsteps[idx].copy())

    @staticmethod
    def concat(parts) -> Sets:
        parts = [p for p in parts if len(p)]
        if not parts:
            raise ValueError("no sets")
        return Sets(*(np.concatenate([getattr(p, a) for p in parts])
                      for a in ("C", "B", "Rlo", "Rhi", "T", "H", "nsteps")))

    def split(self, s: int, k: int) -> tuple[Sets, Sets]:
        """The two halves of set s along r_k (sharing the midpoint double: their union is
        the set), both continuing from the set's time and step."""
        a, b = self.take([s]), self.take([s])
        lo, hi = self.Rlo[s, k], self.Rhi[s, k]
        m = lo + (hi - lo) / 2
        if not lo < m < hi:
            raise ValueError("a set too thin to split")
        a.Rhi[0, k] = m
        b.Rlo[0, k] = m
        return a, b


INFLATE = 1.5  # a normal split re-frames a set only if that grows its volume at most so


def split_set(loop: TaylorLoop, sets: Sets, s: int, k: int) -> tuple[Sets, Sets]:
    """The two halves of set s for split code k (a split tree's axis): k < n, along the
    frame direction r_k (Sets.split); n <= k < n + m, in input k - n's switching-surface
    normal coordinate: the set re-framed by the runtime's normal_frame (an enclosure of
    the same set, any frame is sound), then halved along that coordinate. ValueError if
    k names neither or the set cannot be split so."""
    n = sets.C.shape[1]
    if 0 <= k < n:
        return sets.split(s, k)
    j = k - n
    if not 0 <= j < loop.m or not loop.raw_smooth:
        raise ValueError(f"split axis {k} is neither a state index nor n + an input index")
    from ..interval_kernel import to_nearest

    rt = runtime()
    one = sets.take([s])
    Bn = np.empty((n, n))
    slo = np.empty(n)
    shi = np.empty(n)
    with to_nearest():
        axis = int(rt.normal_frame(loop.codes, loop.cls, loop.chs, loop.lens, loop.vends,
                                   loop.outs, loop.gouts, j, one.C[0], one.B[0], one.Rlo[0],
                                   one.Rhi[0], INFLATE, Bn, slo, shi))
    if axis < 0:
        raise ValueError("the set cannot be re-framed along the switching surface")
    if axis >= n:  # re-framing would inflate the set: the frame direction instead
        return one.split(0, axis - n)
    one.B[0], one.Rlo[0], one.Rhi[0] = Bn, slo, shi
    return one.split(0, axis)


def split_axis(sets: Sets, s: int, scale: np.ndarray) -> int:
    """The frame direction to split: the longest edge of the parallelepiped in the
    domain's scale."""
    w = (sets.Rhi[s] - sets.Rlo[s]) * np.linalg.norm(sets.B[s] / scale[:, None], axis=0)
    return int(np.argmax(w))


def flow(loop: TaylorLoop, sets: Sets, settings: TaylorSettings, target: Target, domain,
         horizon: float, budget=None, may_split=None, record: int = 0, threads=None,
         axis=None):
    """Advance every set in compiled code (numba threads) until it reaches the target,
    takes ``budget[s]`` steps (-1: no limit), must split, or fails. Updates ``sets`` in
    place; returns (status (S,), kinds (S, 3): smooth / first-order / chord-Taylor steps,
    rec: (S, record,
    3 + 4n) time, hull lo, hi, a priori lo, hi, the step and its mode (-1: a kink) after
    each step, NaN where none). ``axis`` (S,), if given, receives the frame direction a
    set that must split prefers (-1: none; a chord-Taylor straddle split names one)."""
    import numba

    from ..interval_kernel import to_nearest

    rt = runtime()
    S, n = sets.C.shape
    budget = np.full(S, -1, np.int64) if budget is None else np.asarray(budget, np.int64)
    may_split = np.ones(S, np.bool_) if may_split is None else np.asarray(may_split, np.bool_)
    status = np.zeros(S, np.int64)
    kinds = np.zeros((S, 3), np.int64)
    axis = np.full(S, -1, np.int64) if axis is None else axis
    axis[:] = -1
    rec = np.full((S, record, 3 + 4 * n), np.nan)
    dlo, dhi = np.array(domain.lo, float), np.array(domain.hi, float)
    scale = np.maximum(dhi - dlo, 1e-300)
    st = settings
    if threads:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        ctx = to_nearest()
        ctx.__enter__()
    except RuntimeError as exc:  # the FPU does not round to nearest: no claim
        from ..errors import SolverFailure

        raise SolverFailure(f"reach: {exc}") from None
    try:
        rt.flow_batch(*loop.tape_args(), int(st.straddle), float(st.straddle_split),
                      bool(st.straddle_normal), dlo,
                      dhi, scale,
                      *_target_args(target, n),
                      float(horizon), st.step, st.kink_step, st.min_step, st.split_width,
                      st.max_width, st.split_growth, st.tolerance, st.growth, st.max_steps,
                      sets.C, sets.B, sets.Rlo, sets.Rhi, sets.T, sets.H, budget, may_split, status,
                      sets.nsteps, kinds, rec, axis)
    finally:
        ctx.__exit__(None, None, None)
    return status, kinds, rec


@dataclass
class CellResult:
    """One cell of the cover of I: its split tree (preorder, "L" / [steps, k]), whether
    every leaf reached the target, the fraction of its volume proved, the largest time
    to the target, the steps taken, and why not (the first failure)."""

    lo: tuple
    hi: tuple
    tree: list
    reached: bool
    fraction: float
    time: float
    steps: int
    why: str = ""
    failed_at: tuple | None = None  # a hull (lo, hi) of the first set that failed
    kinds: tuple = (0, 0, 0)  # the steps taken: smooth, first-order, chord-Taylor


class _Node:
    __slots__ = ("cell", "depth", "steps", "axis", "kids", "status", "time", "share")

    def __init__(self, cell, depth, share):
        self.cell, self.depth, self.share = cell, depth, share
        self.steps = self.axis = None
        self.kids = None
        self.status = RUNNING
        self.time = 0.0


def _preorder(node) -> list:
    if node.kids is None:
        return ["L"]
    return [[int(node.steps), int(node.axis)]] + _preorder(node.kids[0]) + _preorder(node.kids[1])


CHUNK = 1024  # sets per compiled call
BATCH = 2048 * CHUNK  # sets per round of a search (its memory: about BATCH x the trees' depth)


def search(loop: TaylorLoop, cells, settings: TaylorSettings, target: Target, domain,
           horizon: float, *, max_nodes: int = MAX_NODES, deadline: float | None = None,
           threads=None, progress=None, batch: int = BATCH,
           deep: bool = True) -> list[CellResult]:
    """From every cell (lo, hi) of a cover of I: flowpipes into the target, splitting a set
    where it grows too wide (and, while it is wide, where a step fails) and continuing from
    where it is. The live sets are a stack: each round is one compiled run over at most
    ``batch`` sets from its top (the halves of the latest splits: depth first, so the sets
    in flight stay about ``batch`` times the tree's depth), or (``deep`` False) from its
    bottom (breadth first: the largest shares of I first). A cell whose set fails (or the
    budget: ``deadline`` in time.monotonic(), ``max_nodes``) is not proved."""
    import time

    dlo, dhi = np.array(domain.lo, float), np.array(domain.hi, float)
    scale = np.maximum(dhi - dlo, 1e-300)
    n = len(dlo)
    roots = [_Node(i, 0, 1.0) for i in range(len(cells))]
    # the stack: blocks of (nodes, their sets at the nodes' start), the top block last
    stack = [(list(roots), Sets.of_boxes(cells, settings.step))] if cells else []
    vol = np.array([float(np.prod(np.subtract(c[1], c[0]))) for c in cells])
    total = float(vol.sum()) or 1.0
    proven = 0.0  # the volume of the leaves that reached the target
    why = [""] * len(cells)
    where: list = [None] * len(cells)
    dead = np.zeros(len(cells), bool)
    steps = np.zeros((len(cells), 3), np.int64)  # per cell: smooth, first-order, chord-Taylor
    nodes = len(roots)
    rounds = 0
    said = -math.inf  # when the last progress line was given
    began = time.monotonic()
    while stack:
        if deadline is not None and time.monotonic() > deadline:
            for live, _ in stack:
                for nd in live:
                    if not dead[nd.cell]:
                        dead[nd.cell] = True
                        why[nd.cell] = "time budget spent"
            break
        live, sets = stack.pop() if deep else stack.pop(0)
        keep = [s for s, nd in enumerate(live) if not dead[nd.cell]]
        if len(keep) < len(live):
            live, sets = [live[s] for s in keep], sets.take(keep)
        if not live:
            continue
        if len(live) > batch and deep:  # the rest stays below, as it is
            cut = len(live) - batch
            stack.append((live[:cut], sets.take(range(cut))))
            live, sets = live[cut:], sets.take(range(cut, len(live)))
        elif len(live) > batch:  # the rest stays first in line
            stack.insert(0, (live[batch:], sets.take(range(batch, len(live)))))
            live, sets = live[:batch], sets.take(range(batch))
        may = np.array([nd.depth < settings.max_splits for nd in live])
        start = sets.take(range(len(live)))  # every live node's set at its start
        status = np.full(len(live), -1, np.int64)  # -1: not run (the budget ran out)
        axes = np.full(len(live), -1, np.int64)
        kinds = np.zeros((len(live), 3), np.int64)
        for a in range(0, len(live), CHUNK):  # the budget is checked between chunks
            if deadline is not None and time.monotonic() > deadline:
                break
            part = sets.take(range(a, min(a + CHUNK, len(live))))
            status[a:a + len(part)], kinds[a:a + len(part)] = flow(
                loop, part, settings, target, domain, horizon, may_split=may[a:a + len(part)],
                threads=threads, axis=axes[a:a + len(part)])[:2]
            _put(sets, part, a)
        rounds += 1
        np.add.at(steps, [nd.cell for nd in live], kinds)
        parts, nxt = [], []
        for s, nd in enumerate(live):
            code = int(status[s])
            if dead[nd.cell]:
                continue
            if code < 0:  # not run: back on the stack from its start
                parts.append(start.take([s]))
                nxt.append(nd)
                continue
            if code == REACHED and sets.T[s] <= horizon:
                nd.status, nd.time = REACHED, float(sets.T[s])
                proven += nd.share * vol[nd.cell]
                continue
            # a set that grew too wide splits where it is; one whose step failed is split
            # at its node's start (it may have been wide there already)
            at = sets if code == SPLIT else start
            splittable = nd.depth < settings.max_splits and nodes + 2 <= max_nodes and (
                code == SPLIT or (code in (LEFT, STALLED, BLEWUP, HORIZON)
                                  and _width(start, s, scale) > settings.split_width / 8))
            if splittable:
                k = int(axes[s]) if code == SPLIT and axes[s] >= 0 else split_axis(at, s, scale)
                try:
                    a, b = split_set(loop, at, s, k)
                except ValueError:
                    try:  # a normal split that cannot be made: the longest edge instead
                        if k < n:
                            raise
                        k = split_axis(at, s, scale)
                        a, b = at.split(s, k)
                    except ValueError:
                        splittable = False
            if not splittable:
                dead[nd.cell] = True
                text = STATUS_TEXT.get(code, "failed") if code != REACHED else "horizon"
                if code == SPLIT:
                    text = ("more split trees' nodes needed than the budget "
                            f"{max_nodes}" if nodes + 2 > max_nodes else
                            f"more than {settings.max_splits} splits along one path")
                why[nd.cell] = f"{text} at t = {sets.T[s]:.4g}"
                lo, hi = form_hull(sets.C[s], sets.B[s], sets.Rlo[s], sets.Rhi[s])
                where[nd.cell] = (tuple(lo), tuple(hi))
                continue
            nd.steps = int(at.nsteps[s])  # steps since the cell's start (made relative below)
            nd.axis = k
            nd.kids = (_Node(nd.cell, nd.depth + 1, nd.share / 2),
                       _Node(nd.cell, nd.depth + 1, nd.share / 2))
            nodes += 2
            parts += [a, b]
            nxt += list(nd.kids)
        keep = [s for s, nd in enumerate(nxt) if not dead[nd.cell]]
        if keep:
            stack.append(([nxt[s] for s in keep], Sets.concat([parts[s] for s in keep])))
        if progress and (time.monotonic() - said >= 5.0 or not stack):
            said = time.monotonic()
            flying = sum(len(b[0]) for b in stack)
            progress(f"reach: round {rounds}, {proven / total:.2%} of I's volume proven, "
                     f"{flying} sets in flight, {nodes} nodes, {said - began:.0f} s")
    out = []
    for i, root in enumerate(roots):
        _relative_steps(root, 0)
        leaves = list(_leaves(root))
        frac = sum(nd.share for nd in leaves if nd.status == REACHED)
        ok = not dead[i] and all(nd.status == REACHED for nd in leaves)
        out.append(CellResult(tuple(cells[i][0]), tuple(cells[i][1]), _preorder(root), ok,
                              1.0 if ok else frac,
                              max((nd.time for nd in leaves if nd.status == REACHED), default=0.0),
                              int(steps[i].sum()), why[i], where[i], tuple(map(int, steps[i]))))
    return out


SLICE = 2000  # steps per set and compiled call in a re-check (the timeout is checked between)


def _put(sets: Sets, part: Sets, a: int) -> None:
    for name in ("C", "B", "Rlo", "Rhi", "T", "H", "nsteps"):
        getattr(sets, name)[a:a + len(part)] = getattr(part, name)


def _width(sets: Sets, s: int, scale) -> float:
    lo, hi = form_hull(sets.C[s], sets.B[s], sets.Rlo[s], sets.Rhi[s])
    return float(np.max((hi - lo) / scale))


def _relative_steps(node, base: int) -> None:
    if node.kids is None:
        return
    total = node.steps
    node.steps = total - base
    for k in node.kids:
        _relative_steps(k, total)


def _leaves(node):
    if node.kids is None:
        yield node
    else:
        for k in node.kids:
            yield from _leaves(k)


def parse_splits(tree, what: str = "split tree") -> list:
    """Check a recorded split tree (preorder "L" / [steps, k]); ValueError if malformed."""
    pos = 0

    def walk(depth):
        nonlocal pos
        if pos >= len(tree):
            raise ValueError(f"the {what} ends early")
        node = tree[pos]
        pos += 1
        if node == "L":
            return
        if not (isinstance(node, list) and len(node) == 2 and
                all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in node)):
            raise ValueError(f"{what} entry {pos - 1} is neither 'L' nor [steps, axis]")
        if depth >= 60:
            raise ValueError(f"the {what} is deeper than 60")
        walk(depth + 1)
        walk(depth + 1)

    walk(0)
    if pos != len(tree):
        raise ValueError(f"the {what} has trailing entries")
    return list(tree)


def replay(loop: TaylorLoop, cells, trees, settings: TaylorSettings, target: Target, domain,
           horizon: float, *, deadline: float | None = None, threads=None):
    """Re-prove recorded split trees: from every cell, run each node's set for exactly its
    recorded steps, split it as recorded, and require every leaf to reach the target
    (a node that reaches it early is done: its subtree is not needed). The decisions
    come from the file, every enclosure is recomputed. Returns, per cell, (ok, time, why)."""
    import time

    n = len(cells)
    for t in trees:
        parse_splits(t)
    sets = Sets.of_boxes(cells, settings.step)
    live = [(i, trees[i], 0) for i in range(n)]  # (cell, tree, position of the node)
    done = [0] * n  # steps each live set has taken in its node (runs in slices of SLICE)
    ok = [True] * n
    times = [0.0] * n
    why = [""] * n
    while live:
        if deadline is not None and time.monotonic() > deadline:
            raise TimeoutError
        budget, may = [], []
        for (_, tree, pos), d in zip(live, done):
            node = tree[pos]
            budget.append(SLICE if node == "L" else min(SLICE, node[0] - d))
            may.append(False)
        budget, may = np.array(budget, np.int64), np.array(may)
        status = np.empty(len(live), np.int64)
        for a in range(0, len(live), CHUNK):
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError
            part = sets.take(range(a, min(a + CHUNK, len(live))))
            status[a:a + len(part)] = flow(loop, part, settings, target, domain, horizon,
                                           budget=budget[a:a + len(part)],
                                           may_split=may[a:a + len(part)], threads=threads)[0]
            _put(sets, part, a)
        parts, nxt, nxt_done = [], [], []
        for s, (cell, tree, pos) in enumerate(live):
            code = int(status[s])
            if not ok[cell]:
                continue
            if code == REACHED and sets.T[s] <= horizon:
                times[cell] = max(times[cell], float(sets.T[s]))
                continue
            node = tree[pos]
            if code == PAUSED and (node == "L" or done[s] + budget[s] < node[0]):
                parts.append(sets.take([s]))  # a slice ended: the same node continues
                nxt.append((cell, tree, pos))
                nxt_done.append(done[s] + int(budget[s]))
                continue
            if code == PAUSED and node != "L":
                k = node[1]
                if k >= sets.C.shape[1] + loop.m:
                    ok[cell], why[cell] = False, (f"split axis {k} is neither a state index "
                                                  "nor n + an input index")
                    continue
                try:
                    a, b = split_set(loop, sets, s, k)
                except ValueError as exc:
                    ok[cell], why[cell] = False, f"a recorded split failed: {exc}"
                    continue
                second = _subtree_end(tree, pos + 1)
                parts += [a, b]
                nxt += [(cell, tree, pos + 1), (cell, tree, second)]
                nxt_done += [0, 0]
                continue
            ok[cell] = False
            text = STATUS_TEXT.get(code, "failed") if code != REACHED else "horizon"
            why[cell] = f"{text} at t = {sets.T[s]:.4g}"
        keep = [j for j, x in enumerate(nxt) if ok[x[0]]]
        live = [nxt[j] for j in keep]
        done = [nxt_done[j] for j in keep]
        parts = [parts[j] for j in keep]
        if not live:
            break
        sets = Sets.concat(parts)
    return [(ok[i], times[i], why[i]) for i in range(n)]


def _subtree_end(tree, pos: int) -> int:
    """The position just past the subtree starting at ``pos``."""
    need = 1
    while need:
        need += -1 if tree[pos] == "L" else 1
        pos += 1
    return pos


# --- the reach proof on this engine (the entry points reach.py dispatches to) ---------------

_LOOPS: dict = {}


def loop_of(policy, order: int) -> TaylorLoop:
    """The policy's tapes, built once per process (sympy's Lie derivatives take seconds)."""
    from ..files import problem_to_dict, sha256_json

    key = (sha256_json(problem_to_dict(policy.problem)), policy.theta.tobytes(),
           str(policy.basis.monomials), order)
    hit = _LOOPS.get(key)
    if hit is None:
        hit = _LOOPS[key] = TaylorLoop.of(policy, order)
        if len(_LOOPS) > 8:
            _LOOPS.pop(next(iter(_LOOPS)))
    return hit


def prove(policy, *, settings: TaylorSettings = TaylorSettings(), max_leaves: int = 4096,
          max_seconds: float = 600.0, workers: int | None = None, progress=None,
          target: Target | None = None, parts: int = 1):
    """A cover of I (``parts`` cells of a bisection of I, then split trees) whose every
    leaf's flowpipe reaches the target (default G) within the horizon, on the compiled
    engine: a :class:`fpl_verify.reach.ReachResult` (VERIFIED, or UNKNOWN with the
    fraction of I's volume proved and the cells that failed)."""
    import os
    import time

    from .. import reach
    from ..definedness import policy_expressions

    t0 = time.monotonic()
    pr = policy.problem
    target = Target.box(pr.goal_set) if target is None else target
    order = settings.order

    def result(verdict, reason, cover=None, frac=0.0, splits=(), failures=()):
        return reach.ReachResult(verdict, reason, cover, settings, order, time.monotonic() - t0,
                                 frac, target, engine=settings.engine, splits=tuple(splits),
                                 failures=tuple(failures))

    reason = (reach.refused_reason(policy_expressions(policy)) or reach.piecewise_reason(policy)
              or reach.divisors_reason(policy))
    if reason is not None:
        return result(reach.UNKNOWN, reason)
    try:
        loop = loop_of(policy, order)
    except ValueError as exc:
        return result(reach.UNKNOWN, str(exc))
    prefix, cells = reach.presplit(pr.initial_set, max(1, parts))
    threads = workers or min(4, os.cpu_count() or 1)
    deadline = t0 + max_seconds
    res = search(loop, cells, settings, target, pr.domain, float(pr.horizon),
                 max_nodes=max(3, 2 * max_leaves - 1), deadline=deadline, threads=threads,
                 progress=progress)
    vol = [float(np.prod(np.subtract(c.hi, c.lo))) for c in res]
    frac = sum(v * c.fraction for v, c in zip(vol, res)) / sum(vol) if sum(vol) > 0 else 0.0
    bad = [c for c in res if not c.reached]
    if bad:
        first = bad[0]
        box = "" if first.failed_at is None else (
            "; the first failing set's hull [" + ", ".join(f"{v:.4g}" for v in first.failed_at[0])
            + "] .. [" + ", ".join(f"{v:.4g}" for v in first.failed_at[1]) + "]")
        return result(reach.UNKNOWN, f"{len(bad)} of {len(res)} cells not proved: {first.why}"
                      f"{box} ({frac:.1%} of I's volume proved)", frac=frac,
                      failures=[(c.lo, c.hi, f"{c.why} ({c.fraction:.1%} of the cell proven)",
                                 c.failed_at) for c in bad])
    tree: list = []
    it = iter(res)
    leaves = []
    for node in prefix:
        if node is None:
            c = next(it)
            tree.append("L")
            leaves.append(reach.Flowpipe(c.lo, c.hi, reach.REACHED, c.time, c.steps, (), (), ()))
        else:
            tree.append(node)
    return result(reach.VERIFIED, "", reach.Cover(tuple(tree), tuple(leaves)), 1.0,
                  splits=[c.tree for c in res])


def recheck(policy, tree, splits, settings: TaylorSettings, *, target: Target | None = None,
            workers: int | None = None, timeout: float = 600.0) -> tuple[str, str, float]:
    """Replay a recorded cover (I's bisection ``tree``, one split tree per leaf) on the
    compiled engine: (verdict, reason, the recomputed reach time). SolverFailure when
    ``timeout`` seconds pass first."""
    import os
    import time

    from .. import reach
    from ..definedness import policy_expressions
    from ..errors import SolverFailure

    t0 = time.monotonic()
    pr = policy.problem
    target = Target.box(pr.goal_set) if target is None else target
    reason = (reach.refused_reason(policy_expressions(policy)) or reach.piecewise_reason(policy)
              or reach.divisors_reason(policy))
    if reason is not None:
        return reach.UNKNOWN, reason, 0.0
    try:
        loop = loop_of(policy, settings.order)
    except ValueError as exc:
        return reach.UNKNOWN, str(exc), 0.0
    cells = reach.leaves_of(tree, pr.initial_set.lo, pr.initial_set.hi)
    if len(splits) != len(cells):
        return reach.NOT_VERIFIED, (f"{len(cells)} cells but {len(splits)} split trees"), 0.0
    try:
        out = replay(loop, cells, list(splits), settings, target, pr.domain, float(pr.horizon),
                     deadline=t0 + timeout, threads=workers or min(4, os.cpu_count() or 1))
    except TimeoutError:
        raise SolverFailure(f"the reach re-check ran out of time ({timeout:g} s, "
                            f"{len(cells)} cells); give more with --timeout") from None
    bad = [(c, o) for c, o in zip(cells, out) if not o[0] or not o[1] <= float(pr.horizon)]
    if bad:
        (lo, hi), (_, t, why) = bad[0]
        return (reach.NOT_VERIFIED, f"{len(bad)} of {len(cells)} cells not proved; the first, "
                f"[{', '.join(f'{v:.6g}' for v in lo)}] .. [{', '.join(f'{v:.6g}' for v in hi)}]"
                f": {why or f'reaches the target at t = {t:.4g}, past the horizon'}", 0.0)
    return reach.VERIFIED, "", max(o[1] for o in out)
