"""Compiled interval branch-and-bound (``ivk``): the query as a tape for one numba kernel.

The algorithm (:mod:`fpl_verify.interval_kernel`, :mod:`fpl_verify.interval_runtime`):

1. The constraints ``g_j(x) rel 0`` and their partial derivatives (sympy) become one tape
   (a straight-line program over placeholders; constants enclosed exactly by
   :func:`~.base.enclose`). The kernel is compiled once per machine (on-disk cache), not
   per query.
2. Depth-first over a stack of boxes, in batches evaluated in parallel (numba prange):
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
import time

import numpy as np

from .base import Backend, enclose, finite_box, powers_ok
from .query import CANDIDATE, UNKNOWN, UNSAT, Answer, Query

MAX_STACK = 1 << 23  # boxes; beyond this the search answers unknown


class IntervalKernelBackend(Backend):
    """Compiled interval branch-and-bound (sound: its unsat is a proof; candidates are
    delta-sat).

    Options: ``threads`` (numba threads; None = numba's default, all cores),
    ``chunk`` (boxes per thread per batch), ``split`` ('smear': largest |gradient| x
    width, or 'widest'), ``centred`` (use the mean-value form), ``refine`` (candidates
    are boxes no wider than delta / refine: a finer search before giving up a box),
    ``max_candidates``, ``patience`` (as the codac backend: further leaves examined for
    a candidate whose midpoint is a proved solution), ``budget`` (boxes per compiled
    call)."""

    name = "ivk"
    sound = True

    def __init__(self, *, threads: int | None = None, chunk: int = 128, split: str = "smear",
                 centred: bool = True, refine: float = 1.0, max_candidates: int = 1,
                 patience: int = 16, budget: int = 50_000, processes: int | None = None):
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
        try:
            import numba
        except Exception as exc:
            return False, f"numba does not import: {exc}"
        return True, f"ivk 1 (numba {numba.__version__})"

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
        from fpl_verify.interval_kernel import RELATION_CODES, runtime

        start = time.monotonic()
        deadline = start + timeout
        tape, gout = self._tape(query)
        rt = runtime()
        n, k, L = tape.n, len(query.constraints), tape.size
        threads = self._threads()
        chunk = self.chunk
        nbatch = threads * chunk
        vout = np.array(tape.outputs, np.int64)
        rel = np.array([RELATION_CODES[c.relation] for c in query.constraints], np.int64)
        cap = 1 << 14
        slo = np.empty((cap, n))
        shi = np.empty((cap, n))
        for i, (a, b) in enumerate(zip(query.lower, query.upper)):
            slo[0, i] = enclose(a)[0]
            shi[0, i] = enclose(b)[1]
        sp_ = 1
        blo = np.empty((nbatch, n))
        bhi = np.empty((nbatch, n))
        rlo = np.empty((threads, max(L, 1), chunk))
        rhi = np.empty_like(rlo)
        plo = np.empty_like(rlo)
        phi = np.empty_like(rlo)
        flags = np.empty((threads, chunk), np.int64)
        pflags = np.empty_like(flags)
        fate = np.empty(nbatch, np.int64)
        enc = np.empty((nbatch, max(k, 1), 2))
        ncand = max(1, self.max_candidates + self.patience)
        clo = np.empty((ncand, n))
        chi = np.empty((ncand, n))
        ccert = np.empty(ncand, np.bool_)
        eff_delta = delta / self.refine
        smear = self.split == "smear"
        stats = {"boxes": 0, "threads": threads, "tape": L, "calls": 0}
        candidates: list[tuple[tuple, tuple, bool]] = []
        wanted, patience = self.max_candidates, self.patience
        reason = ""
        import numba

        before = numba.get_num_threads()
        numba.set_num_threads(threads)
        try:
            while True:
                code, sp_, done, found = rt.search(
                    tape.code, tape.const_lo, tape.const_hi, tape.value_end, vout, gout, rel,
                    slo, shi, sp_, self.budget, eff_delta, smear, threads, chunk, blo, bhi,
                    rlo, rhi, plo, phi, flags, pflags, fate, enc, clo, chi, ccert)
                stats["boxes"] += int(done)
                stats["calls"] += 1
                for f in range(found):
                    box = tuple((float(a), float(b)) for a, b in zip(clo[f], chi[f]))
                    point = tuple(min(max(0.5 * a + 0.5 * b, a), b) for a, b in box)
                    candidates.append((point, box, bool(ccert[f])))
                if code == rt.DONE:
                    break
                if code == rt.FULL:
                    if cap >= MAX_STACK:
                        reason = (f"the stack of open boxes reached {cap} "
                                  f"({stats['boxes']} boxes explored)")
                        break
                    cap *= 2
                    slo = np.concatenate([slo, np.empty_like(slo)])
                    shi = np.concatenate([shi, np.empty_like(shi)])
                    continue
                certified = sum(1 for c in candidates if c[2])
                if candidates and (certified >= wanted
                                   or len(candidates) >= wanted + patience):
                    break
                if time.monotonic() >= deadline:
                    reason = (f"timeout after {timeout:g} s ({stats['boxes']} boxes explored, "
                              f"{sp_} open)")
                    break
        finally:
            numba.set_num_threads(before)
        stats["seconds"] = time.monotonic() - start
        stats["open_boxes"] = int(sp_)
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
        import numba

        limit = numba.config.NUMBA_NUM_THREADS
        return max(1, min(int(self.threads or limit), limit))


__all__ = ["IntervalKernelBackend"]
