"""Compiled interval branch-and-bound (``ivk``): the query as a tape for one numba kernel.

The algorithm (:mod:`fpl_verify.interval_kernel`, :mod:`fpl_verify.interval_runtime`):

1. The constraints ``g_j(x) rel 0`` and their partial derivatives (sympy) become one tape
   (a straight-line program over placeholders; constants enclosed exactly by
   :func:`~.base.enclose`). The kernel is compiled once per machine (on-disk cache), not
   per query.
2. Depth-first over stacks of boxes (one per thread, rebalanced), in batches:
   each g_j is enclosed by its natural interval extension intersected with the
   mean-value form g_j(m) + sum_i G_ji(X) (X_i - m_i) (m the midpoint, G the interval
   gradient); a box is discarded when some constraint is false on its enclosure
   (``<=``: lower bound > 0; ``<``: >= 0; ``==``: 0 outside it), split (along the
   direction of largest |gradient| x width, or the widest) while wider than delta, and
   otherwise a *candidate* (delta-sat; its midpoint is returned, and whether interval
   evaluation at the midpoint proves every constraint).
3. ``unsat`` only when the stack empties with no candidate. Budgets of boxes per compiled
   call; the wall clock and the stack size are checked between calls (unknown on
   either).

Rounding: every + - * / sqrt rounded to nearest then widened one ulp outward
(``nextafter``); sin, cos, tan, exp, log, tanh widened 4 ulp (glibc's documented
maximum errors are 1-2 ulp); sin/cos extrema found with pi enclosed by its two
bracketing doubles; trigonometric arguments beyond 1e6 give [-1, 1] (tan: the whole
line); division by an interval holding 0 gives the whole line; a NaN bound the
infinite one. Undefined points (sqrt, log of negatives) are not solutions, as in the
codac backend.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .base import Backend, enclose, finite_box, powers_ok
from .query import CANDIDATE, UNKNOWN, UNSAT, Answer, Query

MAX_STACK = 1 << 23  # boxes; beyond this the search answers unknown


class IntervalKernelBackend(Backend):
    """Compiled interval branch-and-bound (sound: its unsat is a proof; candidates are
    delta-sat).

    Options: ``threads`` (searches run in parallel, each on its own stack, idle ones
    given half of the fullest stack between calls; None = one per core), ``chunk``
    (boxes evaluated together), ``split`` ('smear': largest |gradient| x
    width, or 'widest'), ``centred`` (use the mean-value form), ``refine`` (candidates
    are boxes no wider than delta / refine: a finer search before giving up a box),
    ``max_candidates``, ``patience`` (as the codac backend: further leaves examined for
    a candidate whose midpoint is a proved solution), ``budget`` (boxes per compiled
    call)."""

    name = "ivk"
    sound = True

    def __init__(self, *, threads: int | None = None, chunk: int = 64, split: str = "smear",
                 centred: bool = True, refine: float = 1.0, max_candidates: int = 1,
                 patience: int = 16, budget: int = 20_000, processes: int | None = None):
        if split not in ("smear", "widest"):
            raise ValueError("split must be 'smear' or 'widest'")
        if max_candidates < 1:
            raise ValueError("max_candidates must be at least 1")
        if not refine >= 1:
            raise ValueError("refine must be at least 1")
        self.threads = threads if threads is not None else processes
        self.chunk = int(chunk)
        self.split = split
        self.centred = bool(centred)
        self.refine = float(refine)
        self.max_candidates = int(max_candidates)
        self.patience = int(patience)
        self.budget = int(budget)
        self._tapes: dict = {}

    @classmethod
    def available(cls) -> tuple[bool, str]:
        # numba is not imported here: a process that loads the ahead-of-time build of the
        # kernel (fpl_verify.interval_kernel) never imports it
        import importlib.metadata

        try:
            version = importlib.metadata.version("numba")
        except importlib.metadata.PackageNotFoundError:
            return False, "numba is not installed"
        return True, f"ivk 1 (numba {version})"

    def _tape(self, query: Query):
        from fpl_verify.interval_kernel import build_tape

        key = (query, self.centred)
        hit = self._tapes.get(key)
        if hit is None:
            hit = build_tape(query.variables, [c.expr for c in query.constraints],
                             gradients=self.centred)
            if len(self._tapes) > 64:
                self._tapes.clear()
            self._tapes[key] = hit
        return hit

    def accepts(self, query: Query) -> str | None:
        from fpl_verify.interval_kernel import NotInGrammar

        if not query.variables:
            return "the query has no variables"
        why = powers_ok(query) or finite_box(query)
        if why:
            return why
        for v in (*query.lower, *query.upper):
            lo, hi = enclose(v)
            if not (math.isfinite(lo) and math.isfinite(hi)):
                return f"the bound {v} lies beyond the double range"
        try:
            self._tape(query)
        except NotInGrammar as exc:
            return str(exc)
        return None

    def _solve(self, query: Query, delta: float, timeout: float) -> Answer:
        from fpl_verify.interval_kernel import to_nearest

        with to_nearest() as rt:
            return self._search(rt, query, delta, timeout)

    def _search(self, rt, query: Query, delta: float, timeout: float) -> Answer:
        from fpl_verify.interval_kernel import RELATION_CODES

        start = time.monotonic()
        deadline = start + timeout
        tape, gout = self._tape(query)
        n, k = tape.n, len(query.constraints)
        vout = np.array(tape.outputs, np.int64)
        rel = np.array([RELATION_CODES[c.relation] for c in query.constraints], np.int64)
        ncand = max(1, self.max_candidates + self.patience)
        workers = [_Worker(n, k, tape.size, self.chunk, ncand) for _ in range(self._threads())]
        for i, (a, b) in enumerate(zip(query.lower, query.upper)):
            workers[0].slo[0, i] = enclose(a)[0]
            workers[0].shi[0, i] = enclose(b)[1]
        workers[0].sp = 1
        common = (tape.code, tape.const_lo, tape.const_hi, tape.value_end, vout, gout, rel)
        eff_delta = delta / self.refine
        smear = self.split == "smear"
        stats = {"boxes": 0, "threads": len(workers), "tape": tape.size, "calls": 0,
                 "batches": 0}
        candidates: list[tuple[tuple, tuple, bool]] = []
        wanted, patience = self.max_candidates, self.patience
        reason = ""

        # boxes per compiled call: at most ``budget``, and about 0.1 s of work (a few ns
        # per instruction and box) so that the clock is read often on long tapes
        budget = max(self.chunk, min(self.budget, int(3e7 / (tape.size + tape.value_end))))

        def run(w: _Worker) -> None:
            # the rounding mode is per thread (a pool thread inherits the mode set by
            # to_nearest when it is created): checked in the thread that searches
            if not (rt.probe(1.0, 3.0) == 0.3333333333333333 and rt.probe(1.0, 10.0) == 0.1):
                raise RuntimeError("a search thread does not round to nearest")
            w.code, w.sp, w.done, w.found, w.batches = rt.search(
                *common, w.slo, w.shi, w.sp, budget, eff_delta, smear, self.chunk,
                w.blo, w.bhi, w.rlo, w.rhi, w.plo, w.phi, w.flags, w.pflags, w.fate, w.enc,
                w.clo, w.chi, w.ccert)

        pool = None  # started when a second stack has boxes
        try:
            while True:
                busy = [w for w in workers if w.sp > 0]
                if not busy:
                    break
                if len(busy) == 1:
                    run(busy[0])
                else:
                    if pool is None:
                        pool = ThreadPoolExecutor(len(workers))
                    list(pool.map(run, busy))
                for w in busy:
                    stats["boxes"] += int(w.done)
                    stats["calls"] += 1
                    stats["batches"] += int(w.batches)
                    for f in range(w.found):
                        box = tuple((float(a), float(b)) for a, b in zip(w.clo[f], w.chi[f]))
                        point = tuple(min(max(0.5 * a + 0.5 * b, a), b) for a, b in box)
                        candidates.append((point, box, bool(w.ccert[f])))
                    if w.code == rt.FULL and not w.grow():
                        reason = (f"the stack of open boxes reached {w.slo.shape[0]} "
                                  f"({stats['boxes']} boxes explored)")
                if reason:
                    break
                certified = sum(1 for c in candidates if c[2])
                if candidates and (certified >= wanted
                                   or len(candidates) >= wanted + patience):
                    break
                if time.monotonic() >= deadline:
                    open_ = sum(w.sp for w in workers)
                    reason = (f"timeout after {timeout:g} s ({stats['boxes']} boxes explored, "
                              f"{open_} open)")
                    break
                _balance(workers)
        finally:
            if pool is not None:
                pool.shutdown()
        stats["seconds"] = time.monotonic() - start
        stats["open_boxes"] = int(sum(w.sp for w in workers))
        if candidates:
            candidates.sort(key=lambda c: not c[2])
            (point, box, certified), rest = candidates[0], candidates[1:wanted]
            stats["certified_point"] = certified
            return Answer(CANDIDATE, self.name, point=point, box=box,
                          reason=f"delta-sat box of width <= {delta:g}", stats=stats,
                          candidates=tuple((p, b) for p, b, _ in rest))
        if reason:
            return Answer(UNKNOWN, self.name, reason=reason, stats=stats)
        return Answer(UNSAT, self.name, reason="every box was refuted", stats=stats)

    def _threads(self) -> int:
        return max(1, int(self.threads or os.cpu_count() or 1))


class _Worker:
    """One thread's stack of open boxes and the kernel's scratch arrays."""

    def __init__(self, n: int, k: int, L: int, chunk: int, ncand: int):
        self.slo = np.empty((min(1 << 12, MAX_STACK), n))
        self.shi = np.empty_like(self.slo)
        self.sp = 0
        self.blo = np.empty((chunk, n))
        self.bhi = np.empty_like(self.blo)
        self.rlo = np.empty((max(L, 1), chunk))
        self.rhi = np.empty_like(self.rlo)
        self.plo = np.empty_like(self.rlo)
        self.phi = np.empty_like(self.rlo)
        self.flags = np.empty(chunk, np.int64)
        self.pflags = np.empty_like(self.flags)
        self.fate = np.empty(chunk, np.int64)
        self.enc = np.empty((chunk, max(k, 1), 2))
        self.clo = np.empty((ncand, n))
        self.chi = np.empty_like(self.clo)
        self.ccert = np.empty(ncand, np.bool_)
        self.code = self.done = self.found = self.batches = 0

    def grow(self) -> bool:
        """Double the stack (False at MAX_STACK boxes)."""
        if self.slo.shape[0] >= MAX_STACK:
            return False
        self.slo = np.concatenate([self.slo, np.empty_like(self.slo)])
        self.shi = np.concatenate([self.shi, np.empty_like(self.shi)])
        return True

    def take(self, other: _Worker, count: int) -> None:
        """Move the ``count`` boxes at the bottom of ``other``'s stack (the largest, near
        the root) onto this (empty) stack."""
        while self.slo.shape[0] < count and self.grow():
            pass
        self.slo[:count] = other.slo[:count]
        self.shi[:count] = other.shi[:count]
        other.slo[:other.sp - count] = other.slo[count:other.sp].copy()
        other.shi[:other.sp - count] = other.shi[count:other.sp].copy()
        other.sp -= count
        self.sp = count


def _balance(workers: list[_Worker]) -> None:
    """Give each idle worker half of the fullest stack."""
    for w in workers:
        if w.sp == 0:
            donor = max(workers, key=lambda v: v.sp)
            if donor.sp >= 2:
                w.take(donor, donor.sp // 2)


__all__ = ["IntervalKernelBackend"]
