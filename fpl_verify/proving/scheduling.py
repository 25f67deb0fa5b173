"""Obligations through a backend: the rounding-mode guard, the definedness obligations
first, the level-shell form for interval backends, splitting decrease queries, worker
processes with bounded waits; and a checked certificate in words."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from ..basis import Policy
from ..certificate import (
    DEFINED,
    EXACT,
    Certificate,
    Obligation,
    ObligationResult,
    policy_obligations,
)
from ..errors import SolverFailure
from ..solvers.query import CANDIDATE, UNKNOWN, UNSAT, Answer, Query

DEFAULT_BACKEND = "auto"  # ivk where it accepts the query, codac otherwise
DEFAULT_DELTA = 1e-3
DEFAULT_TIMEOUT = 300.0


# --- the FPU rounding mode ---------------------------------------------------------------------
#
# Importing codac (GAOL) switches the process to upward rounding, which its interval
# arithmetic needs, and which perturbs everything else (float('4251e-6') parses one ulp
# high). The codac backend imports codac and solves inside ``solvers.rounding.upward()``;
# the verifier additionally restores the caller's mode around every backend call, so
# that no backend can leave the rest of the toolkit rounding upward.


def rounding_mode() -> int | None:
    from ..solvers.rounding import get_mode

    return get_mode()


def get_backend_guarded(name: str):
    """``solvers.get_backend(name)``, the caller's rounding mode kept."""
    from ..solvers import get_backend
    from ..solvers.rounding import get_mode, set_mode

    before = get_mode()
    try:
        return get_backend(name)
    finally:
        set_mode(before)


def solve_guarded(be, query: Query, *, delta: float, timeout: float) -> Answer:
    """``be.solve``, the caller's rounding mode restored afterwards."""
    from ..solvers.rounding import get_mode, set_mode

    before = get_mode()
    try:
        return be.solve(query, delta=delta, timeout=timeout)
    finally:
        set_mode(before)


# --- running obligations through a backend ---------------------------------------------------


def _solve_one(backend_name: str, query: Query, delta: float, timeout: float) -> Answer:
    """One query in a worker process (codac on one process: the pool is the split)."""
    if backend_name == "codac":
        from ..solvers import get_backend
        from ..solvers.rounding import get_mode, set_mode

        before = get_mode()
        try:  # the worker process is the isolation: no child of its own
            be = get_backend("codac", processes=1, isolate=False)
        finally:
            set_mode(before)
    else:
        be = get_backend_guarded(backend_name)
    return solve_guarded(be, query, delta=delta, timeout=timeout)


def split_query(query: Query, parts: int) -> list[Query]:
    """Bisect the widest variables until there are ``parts`` boxes (a power of two)."""
    boxes = [(list(query.lower), list(query.upper))]
    while len(boxes) < parts:
        new = []
        for lo, hi in boxes:
            w = np.array(hi) - np.array(lo)
            i = int(np.argmax(w))
            mid = 0.5 * (lo[i] + hi[i])
            a_hi, b_lo = list(hi), list(lo)
            a_hi[i] = mid
            b_lo[i] = mid
            new += [(lo, a_hi), (b_lo, hi)]
        boxes = new
    return [replace(query, lower=tuple(lo), upper=tuple(hi), name=f"{query.name}#{k}")
            for k, (lo, hi) in enumerate(boxes)]


def _result(ob: Obligation, query: Query, answer: Answer) -> ObligationResult:
    point = values = real = None
    if answer.status == CANDIDATE and answer.point is not None:
        point = tuple(float(v) for v in answer.point)
        try:
            values = tuple(query.evaluate(point))
            real = bool(query.satisfied_at(point))
            if not real and answer.box is not None:
                # the midpoint is spurious: look for a real violation in the candidate box
                better = _real_point_in_box(query, answer.box)
                if better is not None:
                    point, values, real = better, tuple(query.evaluate(better)), True
        except (TypeError, ValueError, ZeroDivisionError, OverflowError):
            values, real = None, False
    stats = {k: v for k, v in dict(answer.stats).items() if k != "seconds"}
    return ObligationResult(ob.kind, ob.name, answer.status, answer.backend, answer.seconds,
                            answer.reason, point, values, real, stats)


def _real_point_in_box(query: Query, box, tries: int = 64) -> tuple[float, ...] | None:
    """A point of ``box`` (the corners, then random points) where the query holds in
    floating point, or None."""
    lo = np.array([b[0] for b in box], float)
    hi = np.array([b[1] for b in box], float)
    rng = np.random.default_rng(0)
    n = len(lo)
    pts = [lo + (hi - lo) * np.array([(k >> i) & 1 for i in range(n)]) for k in
           range(min(2**n, tries // 2))]
    pts += list(rng.uniform(lo, hi, size=(tries - len(pts), n)))
    for p in pts:
        p = tuple(float(v) for v in p)
        if query.satisfied_at(p):
            return p
    return None


def _crashed(answer: Answer, backend_name: str) -> bool:
    """The backend's own procedure raised (base.Backend turns that into unknown)."""
    return answer.status == UNKNOWN and answer.reason.startswith(f"{backend_name} failed:")


def _work_split(backend: str, obls: Sequence[Obligation], workers: int | None,
                split: int | None) -> tuple[int, int]:
    """Defaults: codac queries of 3 or more states run on every core, each decrease query
    cut into 4 boxes per core (measured on the car, 4 states, 2 cores: one process 230 s,
    codac's own 2 processes 141 s, 8 boxes over 2 worker processes 120 s)."""
    n = max((len(o.query.variables) for o in obls if o.query is not None), default=0)
    if workers is None:
        workers = (os.cpu_count() or 1) if backend == "codac" and n >= 3 else 1
    if split is None:
        split = 4 * workers if workers > 1 else 1
    return max(1, int(workers)), max(1, int(split))


WORKER_GRACE = 15.0  # seconds past a query's timeout before its worker counts as stuck

INTERVAL_BACKENDS = ("codac", "dreal", "ivk", "auto")  # they take a decrease query over the level shell


def _from_shell(answer: Answer, center: Sequence[float],
                L: Sequence[Sequence[float]] | None = None) -> Answer:
    """A shell query's answer in state coordinates: (u, s) -> x = center + s L u (L the
    whitening, the identity when None; a box by its interval hull, used to look for a
    point violating the original query)."""
    n = len(center)
    M = np.eye(n) if L is None else np.array(L, float)

    def state(p):
        return tuple(float(c + p[n] * z) for c, z in zip(center, M @ np.asarray(p[:n], float)))

    point = state(answer.point) if answer.point is not None else None
    box = None
    if answer.box is not None:
        sl, sh = answer.box[n]
        ul = np.array([b[0] for b in answer.box[:n]], float)
        uh = np.array([b[1] for b in answer.box[:n]], float)
        # z = M u over the box: the hull per row (positive entries at uh, negative at ul)
        zl = np.where(M > 0, M * ul, M * uh).sum(1)
        zh = np.where(M > 0, M * uh, M * ul).sum(1)
        box = []
        for c, a, b in zip(center, zl, zh):
            ends = [sl * a, sl * b, sh * a, sh * b]
            box.append((float(c + min(ends)), float(c + max(ends))))
        box = tuple(box)
    return replace(answer, point=point, box=box, candidates=())


SHELL_SLABS = 4  # a whitened level-shell query is asked as this many slabs in s


def shell_slabs(query: Query, parts: int) -> list[Query]:
    """A level-shell query cut along its last variable s into ``parts`` geometric slabs
    (adjacent slabs share their edge, so together they cover the range exactly): terms
    such as sin(s u)/s enclose tightly only over a narrow range of s (the cart-pole's free
    piece, 4 states: unknown after 120 s whole, 33 s in 4 slabs)."""
    lo, hi = float(query.lower[-1]), float(query.upper[-1])
    if parts <= 1 or not 0 < lo < hi:
        return [query]
    edges = [lo] + [float(e) for e in np.geomspace(lo, hi, parts + 1)[1:-1]] + [hi]
    edges = sorted(set(edges))
    return [replace(query, lower=query.lower[:-1] + (a,), upper=query.upper[:-1] + (b,),
                    name=f"{query.name}~{k}")
            for k, (a, b) in enumerate(zip(edges[:-1], edges[1:]))]


def solve_obligations(obls: Sequence[Obligation], backend: str = DEFAULT_BACKEND, *,
                      delta: float = DEFAULT_DELTA, timeout: float = DEFAULT_TIMEOUT,
                      workers: int | None = None, split: int | None = None,
                      progress: Callable[[str], None] | None = None,
                      shell: bool = True) -> list[ObligationResult]:
    """Answer every obligation, the definedness ones first.

    The definedness obligations (kind "defined", :mod:`fpl_verify.definedness`) are asked
    one by one in their order (inner partial subterms before outer ones); at the first one
    that is not unsat, no other obligation is asked (each is UNKNOWN "not asked"): the
    other queries mean nothing where their expressions are undefined, and a backend must
    not meet those points. Those marked ``for_shell`` are only needed where the level-shell
    queries are asked (interval backends, ``shell``); elsewhere they hold vacuously."""
    uses_shell = shell and backend in INTERVAL_BACKENDS
    results: dict[int, ObligationResult] = {}
    blocked: ObligationResult | None = None
    for k, ob in enumerate(obls):
        if ob.kind != DEFINED:
            continue
        if blocked is not None and ob.query is not None:
            results[k] = _not_asked(ob, blocked, backend)
        elif ob.for_shell and not uses_shell:
            results[k] = ObligationResult(ob.kind, ob.name, UNSAT, EXACT, 0.0,
                                          "not needed: no level-shell query is asked")
        else:
            results[k] = _solve_batch([ob], backend, delta=delta, timeout=timeout, workers=1,
                                      split=1, progress=progress, shell=shell)[0]
            if results[k].status != UNSAT:
                blocked = results[k]
    rest = [k for k in range(len(obls)) if k not in results]
    if blocked is not None:  # only the exact ones (no backend meets a point)
        rest, queries = [k for k in rest if obls[k].query is None], rest
        results.update((k, _not_asked(obls[k], blocked, backend)) for k in queries
                       if obls[k].query is not None)
    if rest:
        answered = _solve_batch([obls[k] for k in rest], backend, delta=delta,
                                timeout=timeout, workers=workers, split=split,
                                progress=progress, shell=shell)
        results.update(zip(rest, answered))
    return [results[k] for k in range(len(obls))]


def _not_asked(ob: Obligation, blocked: ObligationResult, backend: str) -> ObligationResult:
    return ObligationResult(ob.kind, ob.name, UNKNOWN, backend, 0.0,
                            f"not asked: the definedness obligation {blocked.name!r} is "
                            f"{blocked.status}")


def _solve_batch(obls: Sequence[Obligation], backend: str = DEFAULT_BACKEND, *,
                 delta: float = DEFAULT_DELTA, timeout: float = DEFAULT_TIMEOUT,
                 workers: int | None = None, split: int | None = None,
                 progress: Callable[[str], None] | None = None,
                 shell: bool = True) -> list[ObligationResult]:
    """Answer every obligation: exact ones directly, queries through ``backend``.

    ``workers`` > 1 runs queries in that many processes; ``split`` > 1 cuts each
    decrease query's box into that many pieces (all must be unsat). Interval backends
    take a quadratic certificate's decrease queries over the level shell
    (:func:`fpl_verify.certificate.shell_decrease_query`; ``shell=False``: the plain
    form). A backend crash raises :class:`SolverFailure`; a refusal or timeout is an
    unknown answer."""
    be = get_backend_guarded(backend)
    workers, split = _work_split(backend, obls, workers, split)
    results: dict[int, ObligationResult] = {}
    jobs: list[tuple[int, Query]] = []
    used: dict[int, Query] = {}  # the query each obligation was asked as
    for k, ob in enumerate(obls):
        if ob.query is None:
            values = None
            results[k] = ObligationResult(ob.kind, ob.name, ob.decided or UNKNOWN, EXACT, 0.0,
                                          ob.note, ob.witness, values,
                                          True if ob.witness is not None else None)
            continue
        q0 = ob.shell_query if (shell and ob.shell_query is not None
                                and backend in INTERVAL_BACKENDS) else ob.query
        refused = be.accepts(q0)
        if refused and q0 is not ob.query and not be.accepts(ob.query):
            q0, refused = ob.query, None  # e.g. the shell's expansion passed the double range
        used[k] = q0
        if refused:
            results[k] = ObligationResult(ob.kind, ob.name, UNKNOWN, backend, 0.0,
                                          f"refused by {backend}: {refused}")
            continue
        parts = shell_slabs(q0, SHELL_SLABS) if ob.shell_map is not None and q0 is ob.shell_query \
            else [q0]
        if ob.kind == "decrease" and split > 1:
            parts = [p for q in parts for p in split_query(q, split)]
        jobs += [(k, q) for q in parts]

    answers: dict[int, list[tuple[Query, Answer]]] = {}

    def report(k: int, a: Answer) -> None:
        if _crashed(a, backend):
            raise SolverFailure(f"{obls[k].name}: {a.reason}")
        if progress:
            progress(f"{obls[k].name}: {a.status} ({a.seconds:.2f}s)")

    def record(k: int, q: Query, a: Answer) -> None:
        report(k, a)
        answers.setdefault(k, []).append((q, a))

    if workers > 1 and len(jobs) > 1:
        from ..solvers.workers import WorkerLost, Workers, WorkerTimeout

        # longest first: decrease queries before the cheap ones
        order = sorted(range(len(jobs)), key=lambda j: obls[jobs[j][0]].kind != "decrease")
        got: dict[int, Answer] = {}
        # Every wait is bounded (a worker that dies or stops is a solver failure, never a
        # hang), and the workers are killed with their own children at the end. Not
        # daemonic: a cvc5 or dReal worker runs its solver in a killable child.
        try:
            with Workers(min(workers, len(jobs)), daemon=False, own_group=True,
                         what=f"{backend} worker") as pool:
                while len(got) < len(order):
                    while pool.idle and len(got) + pool.busy < len(order):
                        j = order[len(got) + pool.busy]
                        pool.submit(_solve_one, (backend, jobs[j][1], delta, timeout), tag=j)
                    j, a = pool.wait(timeout + WORKER_GRACE)
                    got[j] = a
                    report(jobs[j][0], a)  # progress (or a crash) as they come
        except WorkerTimeout:
            raise SolverFailure(f"a {backend} worker process did not answer within "
                                f"{timeout:g} s + {WORKER_GRACE:g} s; it was killed") from None
        except (WorkerLost, RuntimeError) as exc:  # a worker died: not a verdict
            raise SolverFailure(f"a {backend} worker process failed: {exc}") from None
        for j in order:  # in a fixed order, whatever the order of arrival
            k, q = jobs[j]
            answers.setdefault(k, []).append((q, got[j]))
    else:
        for k, q in jobs:
            record(k, q, solve_guarded(be, q, delta=delta, timeout=timeout))

    for k, pairs in answers.items():
        ob = obls[k]
        if used[k] is not ob.query:  # asked over the level shell: answers in states
            pairs = [(q, _from_shell(a, ob.shell_center, ob.shell_map)) for q, a in pairs]
        if len(pairs) == 1 and pairs[0][0] is used[k]:
            results[k] = _result(ob, ob.query, pairs[0][1])
            continue
        # a split decrease query: unsat iff every piece is; else the first candidate
        seconds = sum(a.seconds for _, a in pairs)
        stats: dict = {"pieces": len(pairs)}
        for _, a in pairs:
            for key, v in dict(a.stats).items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and key != "seconds":
                    stats[key] = stats.get(key, 0) + v
        cands = [(q, a) for q, a in pairs if a.status == CANDIDATE]
        unknowns = [(q, a) for q, a in pairs if a.status == UNKNOWN]
        if cands:
            q, a = cands[0]
            r = _result(ob, ob.query, a)
            results[k] = replace(r, seconds=seconds, stats=stats | dict(r.stats))
        elif unknowns:
            results[k] = ObligationResult(ob.kind, ob.name, UNKNOWN, backend, seconds,
                                          unknowns[0][1].reason, stats=stats)
        else:
            results[k] = ObligationResult(ob.kind, ob.name, UNSAT, "+".join(sorted(
                {a.backend for _, a in pairs})), seconds, stats=stats)
    return [results[k] for k in range(len(obls))]


def check_certificate(cert: Certificate, policy: Policy, *, backend: str = DEFAULT_BACKEND,
                      delta: float = DEFAULT_DELTA, timeout: float = DEFAULT_TIMEOUT,
                      workers: int | None = None, split: int | None = None,
                      progress: Callable[[str], None] | None = None,
                      shell: bool = True,
                      obligations: Sequence[Obligation] | None = None) -> Certificate:
    """Prove (or refute) every obligation of ``cert`` for ``policy``'s closed loop
    (``obligations``: those of :func:`policy_obligations`, when already built), the
    definedness ones first. Returns the certificate with the answers, the backend, its
    version and delta."""
    be = get_backend_guarded(backend)
    obls = policy_obligations(cert, policy) if obligations is None else obligations
    results = solve_obligations(obls, backend, delta=delta, timeout=timeout, workers=workers,
                                split=split, progress=progress, shell=shell)
    if not be.sound:
        results = [r if r.status != UNSAT or r.backend == EXACT else
                   replace(r, status=UNKNOWN, reason=f"{backend} is not a sound backend: its "
                           "unsat is not a proof") for r in results]
    return cert.with_results(results, backend=backend, backend_version=be.version(),
                             delta=delta, timeout=timeout)


# --- a checked certificate, in words ---------------------------------------------------


def _failure_reason(cert: Certificate) -> str:
    bad = cert.failures()
    cands = [r for r in bad if r.status == CANDIDATE]
    shown = (cands or list(bad))[:3]
    text = "; ".join(r.describe() for r in shown)
    more = len(bad) - len(shown)
    return text + (f" (and {more} more)" if more > 0 else "")


def time_note(cert: Certificate) -> str:
    """The time obligation's note of a checked certificate ("proves G within ... s, the
    horizon T is ... s"), or ""."""
    return next((r.reason for r in cert.results if r.kind == "time"), "")
