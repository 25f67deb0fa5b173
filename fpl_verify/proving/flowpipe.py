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
