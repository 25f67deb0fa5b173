"""Interval branch-and-contract with codac (the default backend; needs no system library).

The algorithm (the delta-complete family dReal belongs to, DESIGN.md section 4):

1. Each constraint ``g(x) rel 0`` becomes a codac ``AnalyticFunction`` g and
   the allowed interval Y of its value ([-oo, 0] for ``<=`` and ``<``,
   [0, oo] for ``>=`` and ``>``, [0, 0] for ``==``; strict relations are relaxed
   to non-strict, which is sound for unsat). Its contractor is
   ``CtcInverse(g, Y)`` (centred form) and ``CtcInverse(g, Y, False)``
   (natural form), both applied: each alone leaves boxes the other removes.
2. Depth-first over boxes: contract a box with every constraint; a box
   contracted to empty holds no solution and is discarded; a box wider than
   ``delta`` is bisected along its largest side; a box no wider than
   ``delta`` is contracted once more (codac's contractors are not
   idempotent) and, if still non-empty, is a *candidate* (delta-sat).
3. ``unsat`` only when every box was discarded. The arithmetic is outward
   rounded, and every constant is enclosed: a non-dyadic rational such as
   1/10 becomes the two doubles around it (``Interval(0.1)`` would be the
   double nearest 0.1, not 1/10), pi is codac's ``Interval.pi()``.

Points where an expression is undefined (log or sqrt of a negative number,
division by zero) are not solutions: the interval evaluation removes them. That is
right for a query's own constraints only: what a proof rests on (a certificate's V, the
dynamics, the policy) is proven defined on the whole box first, by obligations of its
own (:mod:`fpl_verify.definedness`). An evaluation that overflows (``exp`` of a large
argument) is an enclosure such as ``[1.8e308, oo]``: not empty, so no box is dropped.

Rounding: codac's intervals are outward-rounded only while the FPU rounds upward,
which ``import codac`` switches on for the whole process. This module imports
codac with the caller's mode restored and runs each computation inside
``rounding.upward()`` (see :mod:`.rounding`).

Work split: after ``parallel_after`` seconds of sequential search, the open
boxes are farmed to a pool of processes (codac's own ``set_nb_threads`` did
not speed anything up, DESIGN.md); each task runs for ``slice_seconds`` and
returns its open boxes, which are dealt out again (load balancing).
"""

from __future__ import annotations

import multiprocessing
import os
import time
from functools import reduce

import sympy as sp

from fpl_verify.errors import SolverFailure
from fpl_verify.expr import fold

from .base import (
    Backend,
    constants_in_range,
    enclose,
    exact_exponent,
    finite_box,
    powers_ok,
    sqrt_depth,
)
from .query import CANDIDATE, UNKNOWN, UNSAT, Answer, Query
from .rounding import import_codac, upward
from .workers import Workers, WorkerTimeout, call_isolated

# A box crossing process boundaries: ((lo, hi) per variable, depth).
WireBox = tuple[tuple[tuple[float, float], ...], int]


def _codac():
    return import_codac()  # without leaving the process in round-upward mode


class Compiled:
    """A query in codac's terms: functions, allowed intervals, contractors, initial box.

    Built once per process (codac objects do not cross process boundaries). Codac's
    arithmetic is only outward-rounded in round-upward mode (:mod:`.rounding`): the
    constructor and :meth:`certified` set it themselves; call :meth:`contract` inside
    ``rounding.upward()`` (as :func:`search` does)."""

    def __init__(self, query: Query, forms: str = "both"):
        with upward():
            self._build(query, forms)

    def _build(self, query: Query, forms: str) -> None:
        c = _codac()
        self.c = c
        n = len(query.variables)
        X = c.VectorVar(n)
        index = {s: i for i, s in enumerate(query.variables)}
        interval = c.Interval
        ops = codac_ops(c)
        number = ops["number"]
        self.functions = []  # (constraint index, AnalyticFunction, allowed Interval)
        self.contractors = []
        self.refuted: int | None = None  # index of a constant constraint that is false
        for k, con in enumerate(query.constraints):
            e = fold(con.expr, lambda s: X[index[s]], number, ops)
            allowed = _allowed(c, con.relation)
            if isinstance(e, interval):  # a constant constraint, enclosed
                if (e & allowed).is_empty():
                    self.refuted = k
                continue  # otherwise it cannot remove any box
            g = c.AnalyticFunction([X], e)
            self.functions.append((k, g, allowed))
            # codac 2.1.2's natural-form contractor segfaults on every expression with a
            # log (even where its argument is positive): such a constraint gets the
            # centred form only (dropping a contractor is sound: it only prunes less)
            natural = forms in ("both", "natural") and natural_form_safe(con.expr)
            if natural:
                self.contractors.append(c.CtcInverse(g, allowed, False))
            if forms in ("both", "centred") or not natural:
                self.contractors.append(c.CtcInverse(g, allowed, True))
        bounds = []
        for a, b in zip(query.lower, query.upper):
            lo, _ = enclose(a)
            _, hi = enclose(b)
            bounds.append([lo, hi])
        self.initial = c.IntervalVector(bounds)
        self.relations = [con.relation for con in query.constraints]

    def contract(self, box) -> int:
        """Contract ``box`` in place with every constraint; the number of contractions.
        Only sound in round-upward mode (``with rounding.upward():``)."""
        k = 0
        for ctc in self.contractors:
            ctc.contract(box)
            k += 1
            if box.is_empty():
                break
        return k

    def certified(self, point) -> bool:
        """True if interval evaluation proves every constraint at ``point`` (a real solution)."""
        if self.refuted is not None:
            return False
        c = self.c
        with upward():
            p = c.IntervalVector([[v, v] for v in point])
            for k, g, _ in self.functions:
                y = g.eval(p)
                if y.is_empty() or not _strictly_holds(y, self.relations[k]):
                    return False
        return True


def natural_form_safe(expr) -> bool:
    """False where codac's natural-form contractor crashes: any expression with a log."""
    return not expr.has(sp.log)


def codac_ops(c) -> dict:
    """The operations :func:`fpl_verify.expr.fold` needs to build codac expressions from a
    sympy tree; ``ops["number"]`` encloses a constant (the two doubles around 1/10)."""
    interval = c.Interval

    def number(v):
        lo, hi = enclose(v)
        return interval(lo, hi)

    def power(base, exponent):
        r = exact_exponent(exponent)
        k = sqrt_depth(r)
        if k is None:  # accepts() refuses these
            raise ValueError(f"power {r} is not p/2^k")
        for _ in range(k):  # x^(p/2^k) = (sqrt^k x)^p: defined for x >= 0, as in sympy
            base = c.sqrt(base)
        p = int(r * 2**k)
        if p == 0:
            return interval(1.0)
        b = base if p in (1, -1) else c.pow(base, abs(p))
        return b if p > 0 else interval(1.0) / b

    return {
        "add": lambda *a: reduce(lambda p, q: p + q, a),
        "mul": lambda *a: reduce(lambda p, q: p * q, a),
        "pow": power,
        "sin": c.sin,
        "cos": c.cos,
        "tan": c.tan,
        "exp": c.exp,
        "log": c.log,
        "sqrt": c.sqrt,
        "abs": c.abs,
        "tanh": c.tanh,
        "min": c.min,
        "max": c.max,
        "pi": interval.pi,
        "number": number,
    }


def _allowed(c, relation: str):
    if relation in ("<=", "<"):
        return c.Interval(-c.oo, 0.0)
    if relation in (">=", ">"):
        return c.Interval(0.0, c.oo)
    return c.Interval(0.0, 0.0)


def _strictly_holds(y, relation: str) -> bool:
    lb, ub = y.lb(), y.ub()
    if relation == "<=":
        return ub <= 0
    if relation == "<":
        return ub < 0
    if relation == ">=":
        return lb >= 0
    if relation == ">":
        return lb > 0
    return lb == 0 and ub == 0


def _to_wire(box, depth: int) -> WireBox:
    return tuple((box[i].lb(), box[i].ub()) for i in range(box.size())), depth


def search(
    compiled: Compiled,
    boxes: list[WireBox],
    delta: float,
    stop_at: float,
    wanted: int,
    patience: int = 0,
    leaf_passes: int = 3,
) -> dict:
    """Depth-first branch-and-contract over ``boxes`` until ``stop_at`` (time.monotonic).

    Stops early once ``wanted`` candidates are certified real solutions (interval
    evaluation at the midpoint), or ``wanted + patience`` candidates were found.
    Returns a dict: candidates [(point, box, certified)], open (WireBox list not yet
    explored), boxes, contractions, max_depth, leaves (boxes that reached width delta)."""
    with upward():
        return _search(compiled, boxes, delta, stop_at, wanted, patience, leaf_passes)


def _search(compiled, boxes, delta, stop_at, wanted, patience, leaf_passes) -> dict:
    c = compiled.c
    stack = [(c.IntervalVector([list(iv) for iv in b]), d) for b, d in reversed(boxes)]
    out = {"candidates": [], "boxes": 0, "contractions": 0, "max_depth": 0, "leaves": 0}
    while stack:
        if time.monotonic() > stop_at:
            break
        box, depth = stack.pop()
        out["boxes"] += 1
        out["max_depth"] = max(out["max_depth"], depth)
        out["contractions"] += compiled.contract(box)
        if box.is_empty():
            continue
        if box.max_diam() > delta and box[box.max_diam_index()].is_bisectable():
            left, right = box.bisect_largest()
            stack.append((right, depth + 1))
            stack.append((left, depth + 1))
            continue
        # a leaf: contractors are not idempotent, so contract again before calling it a
        # candidate (at most leaf_passes times, stopping at a fixed point)
        out["leaves"] += 1
        for _ in range(leaf_passes):
            before = c.IntervalVector(box)
            out["contractions"] += compiled.contract(box)
            if box.is_empty() or box == before:
                break
        if box.is_empty():
            continue
        point = tuple(float(v) for v in box.mid())
        wire, _ = _to_wire(box, depth)
        certified = compiled.certified(point)
        out["candidates"].append((point, wire, certified))
        out["certified"] = out.get("certified", 0) + certified
        if out["certified"] >= wanted or len(out["candidates"]) >= wanted + patience:
            break
    out["open"] = [_to_wire(b, d) for b, d in reversed(stack)]
    return out


# --- worker processes ------------------------------------------------------------------

_WORKER: Compiled | None = None


def _worker_init(query: Query, forms: str) -> None:
    global _WORKER
    _WORKER = Compiled(query, forms)


def _worker_run(boxes, delta, stop_at, wanted, patience):
    return search(_WORKER, boxes, delta, stop_at, wanted, patience)


def _solve_isolated(options: dict, query: Query, delta: float, timeout: float) -> Answer:
    """The search, in the isolated child process (see :meth:`CodacBackend._solve`)."""
    return CodacBackend(**options, isolate=False)._solve(query, delta, timeout)


ISOLATION_GRACE = 10.0  # seconds past the timeout before the isolated child is killed
WORKER_GRACE = 5.0  # seconds past the deadline before a pool worker counts as stuck


class CodacBackend(Backend):
    """Interval branch-and-contract (sound: its unsat is a proof; candidates are delta-sat).

    Options: ``processes`` (None = all cores, 1 = no pool), ``max_candidates`` (how many
    candidate boxes to return), ``patience`` (how many further leaves to examine for
    candidates whose midpoint is a certified real solution, which are returned first),
    ``forms`` ('both', 'natural' or 'centred' contractors),
    ``parallel_after`` (seconds of sequential search before the pool starts),
    ``slice_seconds`` (length of one pool task), ``isolate`` (run the search in a
    persistent child process, :func:`.workers.call_isolated`: codac crashes in native
    code on some queries -- its natural-form contractor on any log segfaulted, codac
    2.1.2 -- and a crash must be a solver failure, not the end of the toolkit)."""

    name = "codac"
    sound = True

    def __init__(
        self,
        *,
        processes: int | None = None,
        max_candidates: int = 1,
        patience: int = 16,
        forms: str = "both",
        parallel_after: float = 0.5,
        slice_seconds: float = 0.5,
        isolate: bool = True,
    ):
        if forms not in ("both", "natural", "centred"):
            raise ValueError("forms must be 'both', 'natural' or 'centred'")
        if max_candidates < 1:
            raise ValueError("max_candidates must be at least 1")
        self.processes = processes if processes else (os.cpu_count() or 1)
        self.max_candidates = int(max_candidates)
        self.patience = int(patience)
        self.forms = forms
        self.parallel_after = float(parallel_after)
        self.slice_seconds = float(slice_seconds)
        self.isolate = bool(isolate)

    def _options(self) -> dict:
        return {"processes": self.processes, "max_candidates": self.max_candidates,
                "patience": self.patience, "forms": self.forms,
                "parallel_after": self.parallel_after, "slice_seconds": self.slice_seconds}

    @classmethod
    def available(cls) -> tuple[bool, str]:
        try:
            c = _codac()
        except Exception as exc:  # ImportError or a broken binary
            return False, f"codac does not import: {exc}"
        try:
            with upward():  # codac's intervals are only sound while rounding upward
                pass
        except SolverFailure as exc:
            return False, str(exc)
        version = getattr(getattr(c, "version", None), "__version__", None)
        return True, f"codac {version or getattr(c, '__version__', '?')}"

    def accepts(self, query: Query) -> str | None:
        if not query.variables:
            return "the query has no variables"
        return powers_ok(query) or finite_box(query) or constants_in_range(query)

    def _solve(self, query: Query, delta: float, timeout: float) -> Answer:
        if self.isolate and not multiprocessing.current_process().daemon:
            try:
                return call_isolated(_solve_isolated, (self._options(), query, delta, timeout),
                                     timeout + ISOLATION_GRACE, what="codac")
            except WorkerTimeout:
                return Answer(UNKNOWN, self.name, reason=f"timeout after {timeout:g} s (the "
                              "codac process did not answer; it was killed)")
        return self._search(query, delta, timeout)

    def _search(self, query: Query, delta: float, timeout: float) -> Answer:
        """The search in this process."""
        start = time.monotonic()
        deadline = start + timeout
        compiled = Compiled(query, self.forms)
        stats = {"boxes": 0, "contractions": 0, "max_depth": 0, "leaves": 0, "processes": 1}
        if compiled.refuted is not None:
            k = compiled.refuted
            stats["seconds"] = time.monotonic() - start
            return Answer(UNSAT, self.name, reason=f"constraint {k} is a false constant",
                          stats=stats)
        if compiled.initial.is_empty():
            return Answer(UNSAT, self.name, reason="empty box", stats=stats)

        work = [_to_wire(compiled.initial, 0)]
        candidates = []
        incomplete = False
        sequential_until = deadline
        if self.processes > 1 and not multiprocessing.current_process().daemon:
            sequential_until = min(deadline, start + self.parallel_after)
        wanted, patience = self.max_candidates, self.patience
        result = search(compiled, work, delta, sequential_until, wanted, patience)
        _merge(stats, result)
        candidates += result["candidates"]
        work = result["open"]
        if work and not _enough(candidates, wanted, patience) and time.monotonic() < deadline:
            work, found, incomplete = self._parallel(query, compiled, work, delta, deadline,
                                                     stats, candidates)
            candidates += found
        # certified real solutions first, then in the order found
        candidates = sorted(candidates, key=lambda c: not c[2])[:wanted]
        stats["seconds"] = time.monotonic() - start
        stats["open_boxes"] = len(work)
        if candidates:
            (point, box, certified), rest = candidates[0], candidates[1:]
            stats["certified_point"] = certified
            return Answer(CANDIDATE, self.name, point=point, box=box,
                          reason=f"delta-sat box of width <= {delta:g}", stats=stats,
                          candidates=tuple((p, b) for p, b, _ in rest))
        if work or incomplete:
            stuck = ("; a worker process did not answer and was killed"
                     if stats.get("stuck_workers") else "")
            return Answer(UNKNOWN, self.name, reason=f"timeout after {timeout:g} s "
                          f"({stats['boxes']} boxes explored, {len(work)} open{stuck})",
                          stats=stats)
        return Answer(UNSAT, self.name, reason="every box was contracted away", stats=stats)

    def _parallel(self, query, compiled, work, delta, deadline, stats, have):
        """Deal open boxes to a pool in time slices until done, timed out or enough
        candidates (``have``: those found so far). Returns (open boxes left, new
        candidates, whether tasks were abandoned)."""
        wanted, patience = self.max_candidates, self.patience
        if self.processes <= 1 or multiprocessing.current_process().daemon:
            result = search(compiled, work, delta, deadline, wanted, patience)
            _merge(stats, result)
            return result["open"], result["candidates"], False
        procs = self.processes
        stats["processes"] = procs
        found = []
        # Every wait is bounded: a worker that dies is a WorkerLost (a solver failure),
        # one that does not answer by the deadline (stopped, stuck in native code) ends
        # the search as a timeout; close() SIGKILLs them all, a stopped one included.
        with Workers(procs, _worker_init, (query, self.forms), what="codac worker") as pool:
            while True:
                while work and pool.idle:
                    # every procs-th box (DFS stacks hold small boxes first, big ones
                    # last: interleave them); the rest waits for the next free worker.
                    # A task returns what it did not finish within its slice.
                    chunk = work[::procs]
                    work = [b for i, b in enumerate(work) if i % procs]
                    stop = min(deadline, time.monotonic() + self.slice_seconds)
                    got = have + found
                    need = max(1, wanted - sum(c[2] for c in got))
                    pool.submit(_worker_run, (chunk, delta, stop, need,
                                              max(0, wanted + patience - len(got) - need)))
                if pool.busy == 0:
                    break
                try:
                    _, res = pool.wait(max(1.0, deadline - time.monotonic() + WORKER_GRACE))
                except WorkerTimeout:
                    stats["stuck_workers"] = pool.busy
                    return work, found, True
                _merge(stats, res)
                found += res["candidates"]
                work = res["open"] + work
                if _enough(have + found, wanted, patience) or time.monotonic() >= deadline:
                    break
            abandoned = pool.busy > 0
        return work, found, abandoned


def _enough(candidates, wanted: int, patience: int) -> bool:
    certified = sum(1 for c in candidates if c[2])
    return certified >= wanted or len(candidates) >= wanted + patience


def _merge(stats: dict, result: dict) -> None:
    for key in ("boxes", "contractions", "leaves"):
        stats[key] += result[key]
    stats["max_depth"] = max(stats["max_depth"], result["max_depth"])


__all__ = ["CodacBackend", "Compiled", "search"]
