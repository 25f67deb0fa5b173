"""The composite proof: a region of attraction Omega and validated flowpipes into it.

DESIGN.md section 3b. The claim "every trace from I reaches G within T and never leaves
X" follows from two parts, each proven on its own:

1. Omega = {V <= c} (:mod:`fpl_verify.proving.roa`): every region-of-attraction
   obligation unsat, V's matrix P positive definite and its center inside Omega's box B
   (checked exactly here: then the ellipsoid, convex and meeting no face of B, lies in
   B, inside X); every trace from Omega stays in it and enters G within Omega's reach
   time ``t_Omega`` (exact rational bound);
2. a bisection cover of I (the tree) whose every leaf's validated flowpipe
   (:func:`fpl_verify.reach.integrate`) stays inside X and has its enclosure, tested on
   its own Lohner form, inside the ellipsoid Omega at a time ``t_J``.

VERIFIED only when both hold and ``max_J t_J + t_Omega <= T``, compared in exact
rationals. A composite file (format ``fpl-verify/composite/1``) records Omega's
certificate, the integrator settings, the tree and the per-leaf times; a re-check
re-proves Omega's obligations, recomputes the ellipsoid from Omega's own numbers (a
recorded target must equal it), rebuilds the cover and integrates every leaf again,
and recomputes every time (the file's times are never read).

The cover search (:func:`cover_into`) runs the cells of I in worker processes, splits a
cell whose flowpipe fails, reports the proven fraction of I's volume as it goes, and on
a budget returns the fraction and the cells not proven (the verifier's abstract
counterexamples).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from .. import reach
from ..basis import Policy
from ..certificate import (
    NOT_VERIFIED,
    UNKNOWN_VERDICT,
    VERIFIED,
    Certificate,
    certificate_from_dict,
    horizon_text,
    seconds_text,
    upward_float,
)
from ..errors import BadInput, SolverFailure
from .flowpipe import Target
from .roa import ROA_BACKEND, check_roa, omega_reach_time, roa_obligations, roa_verdict

COMPOSITE_FORMAT = "fpl-verify/composite/1"
DEFAULT_SETTINGS = reach.ReachSettings()


# --- Omega's part -----------------------------------------------------------------------------


def _positive_definite(P: np.ndarray) -> bool:
    """P (the doubles, exactly) is positive definite: Gaussian elimination in rationals,
    every pivot positive (Sylvester's criterion)."""
    n = len(P)
    M = [[Fraction(float(P[i, j])) for j in range(n)] for i in range(n)]
    for k in range(n):
        if M[k][k] <= 0:
            return False
        for i in range(k + 1, n):
            f = M[i][k] / M[k][k]
            for j in range(k, n):
                M[i][j] -= f * M[k][j]
    return True


def omega_shape_reason(cert: Certificate) -> str | None:
    """Why Omega's numbers do not make {V <= c_out} an ellipsoid inside B (None if they
    do): V must be the quadratic form of a positive definite P about a center strictly
    inside B. With the wall obligation (no face point of B with V <= c_out) the convex set
    {V <= c_out}, which holds the center, then lies inside B."""
    if cert.P is None or cert.center is None:
        return "Omega's V is not a quadratic form with its P and center"
    if not _positive_definite(np.asarray(cert.P, float)):
        return "Omega's P is not positive definite (its sublevel set is not bounded)"
    B = cert.box
    for i, c in enumerate(cert.center):
        if not B.lo[i] < c < B.hi[i]:
            return f"Omega's center is not strictly inside its box B (state {i})"
    return None


def omega_target(cert: Certificate) -> Target:
    """The ellipsoid {(x - center)' P (x - center) <= c_out} of Omega's own numbers."""
    return Target.ellipsoid(cert.center, np.asarray(cert.P, float), cert.c_out)


# --- the cover of I into Omega ---------------------------------------------------------------


@dataclass(frozen=True)
class CoverSearch:
    """The cover search's outcome: ``tree`` (preorder, complete only when ``done``), the
    proven leaves' flowpipes (preorder), the unproven cells (lo, hi) with why, the
    proven fraction of I's volume."""

    done: bool
    tree: tuple
    leaves: tuple
    unproven: tuple = ()
    fraction: float = 0.0
    reason: str = ""
    seconds: float = 0.0
    integrations: int = 0
    splits: tuple = ()  # the compiled engine: per leaf of the tree, its split tree

    @property
    def flow_time(self) -> float:
        return max((p.time for p in self.leaves), default=0.0)


def _cell(lo, hi, goal, domain, horizon, settings, target):
    """One cell's flowpipe in a worker (the closed loop from reach's worker initialiser)."""
    return reach._recheck_leaf(lo, hi, goal, domain, horizon, settings, target)


def _preorder(nodes: dict, root: int = 0) -> list:
    out, stack = [], [root]
    while stack:
        k = stack.pop()
        node = nodes[k]
        if node[0] == "L":
            out.append("L")
        else:
            out.append(node[1])
            stack += [node[3], node[2]]  # left child first
    return out


def cover_into(policy: Policy, target: Target, *, horizon: float,
               settings: reach.ReachSettings = DEFAULT_SETTINGS, order: int = 4,
               max_seconds: float = 600.0, max_leaves: int = 4096,
               workers: int | None = None, presplit: int | None = None,
               progress: Callable[[str], None] | None = None) -> CoverSearch:
    """Bisect I until every cell's flowpipe enters ``target`` by ``horizon`` without
    leaving X (a failed cell is split along its widest side relative to I, and its
    halves integrated from I's cell again), within ``max_seconds`` and ``max_leaves``."""
    import multiprocessing

    t0 = time.monotonic()
    pr = policy.problem
    I = pr.initial_set
    scale = np.maximum(np.asarray(I.width, float), 1e-12)
    vol = float(np.prod(I.width)) or 1.0
    workers = workers or min(4, os.cpu_count() or 1)
    nodes: dict[int, tuple] = {}
    queue: list[tuple[int, tuple, tuple]] = []
    # the first cells: I bisected breadth-first (widest first), recorded in the tree
    parts = presplit if presplit is not None else (1 if workers == 1 else 4 * workers)
    front = [(0, tuple(map(float, I.lo)), tuple(map(float, I.hi)))]
    nid = 1
    while len(front) < parts:
        k, lo, hi = front.pop(0)
        axis = int(np.argmax((np.asarray(hi) - np.asarray(lo)) / scale))
        try:
            a, b = reach.split(lo, hi, axis)
        except ValueError:
            front.append((k, lo, hi))
            break
        nodes[k] = ("S", axis, nid, nid + 1)
        front += [(nid, tuple(a[0]), tuple(a[1])), (nid + 1, tuple(b[0]), tuple(b[1]))]
        nid += 2
    queue = front
    proved: dict[int, reach.Flowpipe] = {}
    unproven: list[tuple[tuple, tuple, str]] = []
    area = [0.0]
    count = [0]
    last = [0.0]
    why = ""

    def args(lo, hi):
        return (list(lo), list(hi), pr.goal_set, pr.domain, float(horizon), settings, target)

    def result(k, lo, hi, pipe) -> str:
        nonlocal nid
        count[0] += 1
        if pipe.reached and pipe.time <= horizon:
            nodes[k] = ("L",)
            proved[k] = pipe
            area[0] += float(np.prod(np.subtract(hi, lo)))
        elif len(proved) + len(queue) + 2 > max_leaves:
            unproven.append((lo, hi, f"{pipe.status} at t = {pipe.time:.3g}"))
            return f"more than {max_leaves} cells needed"
        else:
            axis = reach.choose_split(lo, hi, scale, pipe)
            try:
                a, b = reach.split(lo, hi, axis)
            except ValueError:
                unproven.append((lo, hi, f"{pipe.status} at t = {pipe.time:.3g}; too thin "
                                 "to split"))
                return "a cell became too thin to split"
            nodes[k] = ("S", axis, nid, nid + 1)
            queue.extend([(nid, tuple(a[0]), tuple(a[1])), (nid + 1, tuple(b[0]), tuple(b[1]))])
            nid += 2
        now = time.monotonic()
        if progress and now - last[0] >= 2.0:
            last[0] = now
            progress(f"composite: {area[0] / vol:.2%} of I's volume proven ({len(proved)} "
                     f"cells, {len(queue)} queued, {count[0]} flowpipes, {now - t0:.0f} s)")
        return ""

    deadline = t0 + max_seconds
    if multiprocessing.current_process().daemon or workers == 1:
        reach._worker_init(policy, order)
        while queue and not why:
            if time.monotonic() > deadline:
                why = f"time budget {max_seconds:g} s spent"
                break
            k, lo, hi = queue.pop()  # depth first: proven cells early
            why = result(k, lo, hi, _cell(*args(lo, hi)))
    else:
        from ..solvers.workers import WorkerError, WorkerLost, Workers, WorkerTimeout

        flying: dict[int, tuple] = {}
        try:
            with Workers(min(workers, 64), reach._worker_init, (policy, order),
                         what="composite worker") as pool:
                while (queue or flying) and not why:
                    while pool.idle and queue and time.monotonic() < deadline:
                        k, lo, hi = queue.pop()  # depth first
                        flying[k] = (lo, hi)
                        pool.submit(_cell, args(lo, hi), tag=k)
                    if not flying:
                        why = f"time budget {max_seconds:g} s spent"
                        break
                    left = deadline - time.monotonic()
                    try:
                        k, pipe = pool.wait(max(0.05, left) + reach.WORKER_GRACE)
                    except WorkerTimeout:
                        why = f"time budget {max_seconds:g} s spent"
                        break
                    lo, hi = flying.pop(k)
                    why = result(k, lo, hi, pipe)
        except (WorkerLost, WorkerError) as exc:
            raise SolverFailure(f"the composite cover search failed: {exc}") from None
        queue = [(k, lo, hi) for k, (lo, hi) in flying.items()] + queue
    seconds = time.monotonic() - t0
    frac = area[0] / vol
    if why or queue:
        cells = tuple(unproven) + tuple((lo, hi, "not integrated (budget)")
                                        for _, lo, hi in queue)
        return CoverSearch(False, (), tuple(proved.values()), cells, frac,
                           why or f"time budget {max_seconds:g} s spent", seconds, count[0])
    tree = _preorder(nodes)
    leaf_ids = _leaf_order(nodes)
    return CoverSearch(True, tuple(tree), tuple(proved[k] for k in leaf_ids), (), 1.0, "",
                       seconds, count[0])


def cover_taylor(policy: Policy, target: Target, *, horizon: float, settings,
                 max_seconds: float = 600.0, max_leaves: int = 200_000,
                 workers: int | None = None, parts: int = 256,
                 progress: Callable[[str], None] | None = None) -> CoverSearch:
    """The cover on the compiled Taylor engine (:func:`fpl_verify.proving.flowpipe.prove`:
    I bisected into ``parts`` cells, each followed by sets that split where they grow),
    every flowpipe into ``target`` by ``horizon``."""
    from . import flowpipe

    short = dataclasses.replace(policy, problem=dataclasses.replace(policy.problem,
                                                                    horizon=float(horizon)))
    r = flowpipe.prove(short, settings=settings, max_leaves=max_leaves,
                       max_seconds=max_seconds, workers=workers, progress=progress,
                       target=target, parts=parts)
    if r.verdict != reach.VERIFIED:
        cells = tuple((lo, hi, why) for lo, hi, why, _ in r.failures)
        return CoverSearch(False, (), (), cells, r.proved_fraction, r.reason, r.seconds)
    return CoverSearch(True, r.cover.tree, r.cover.leaves, (), 1.0, "", r.seconds,
                       len(r.cover.leaves), tuple(r.splits))


def _leaf_order(nodes: dict, root: int = 0) -> list[int]:
    out, stack = [], [root]
    while stack:
        k = stack.pop()
        node = nodes[k]
        if node[0] == "L":
            out.append(k)
        else:
            stack += [node[3], node[2]]
    return out


# --- the composite proof ------------------------------------------------------------------


def total_time(flow_time: float, cert: Certificate) -> Fraction:
    """The proof's time bound, exactly: the largest leaf time (a double, exactly) plus
    Omega's reach-time bound (rational)."""
    return Fraction(float(flow_time)) + omega_reach_time(cert)


def within_horizon(flow_time: float, cert: Certificate, horizon: float) -> bool:
    return total_time(flow_time, cert) <= Fraction(float(horizon))


def time_text(flow_time: float, cert: Certificate, horizon: float) -> str:
    total = total_time(flow_time, cert)
    return (f"proves G within {seconds_text(total, horizon)} s (flowpipes into Omega "
            f"{seconds_text(Fraction(float(flow_time)))} s + Omega "
            f"{seconds_text(omega_reach_time(cert))} s), the horizon T is "
            f"{horizon_text(horizon)} s")


@dataclass(frozen=True, eq=False)
class CompositeResult:
    verdict: str
    reason: str
    omega: object = None  # roa.RegionOfAttraction
    cover: CoverSearch | None = None
    settings: reach.ReachSettings = DEFAULT_SETTINGS
    order: int = 4
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def fraction(self) -> float:
        return self.cover.fraction if self.cover is not None else 0.0

    def to_json(self) -> dict:
        d = {"verdict": self.verdict, "reason": self.reason, "seconds": round(self.seconds, 3),
             "proved_fraction": self.fraction}
        if self.omega is not None:
            d["omega"] = {"verdict": self.omega.verdict, "reason": self.omega.reason,
                          "trials": [list(t) for t in self.omega.trials]}
            if self.omega.verified:
                c = self.omega.certificate
                d["omega"] |= {"level": c.c_out, "c_in": c.c_in, "origin": c.origin,
                               "reach_time": self.omega.reach_time}
        if self.cover is not None:
            d["cells"] = len(self.cover.leaves)
            d["flowpipes"] = self.cover.integrations
            d["unproven"] = [{"lo": list(lo), "hi": list(hi), "why": w}
                             for lo, hi, w in self.cover.unproven[:1024]]
        return d

    def summary(self) -> str:
        if self.verdict == VERIFIED:
            return (f"VERIFIED: every trace from I reaches G within T without leaving X "
                    f"({self.reason}; Omega = {{V <= {self.omega.certificate.c_out:.4g}}} "
                    f"and validated flowpipes from {len(self.cover.leaves)} cells covering "
                    f"I, {self.seconds:.1f} s)")
        return f"composite {self.verdict}: {self.reason}"

    def unproven_states(self, limit: int = 20) -> np.ndarray:
        """The centres of the unproven cells (abstract counterexamples), (k, n)."""
        if self.cover is None or not self.cover.unproven:
            return np.zeros((0, 0))
        return np.array([0.5 * (np.asarray(lo) + np.asarray(hi))
                         for lo, hi, _ in self.cover.unproven[:limit]], float)


def prove(policy: Policy, *, backend: str = ROA_BACKEND, delta: float = 1e-3,
          timeout: float = 120.0, seed: int = 0, max_seconds: float = 600.0,
          max_leaves: int = 4096, settings: reach.ReachSettings = DEFAULT_SETTINGS,
          order: int = 4, workers: int | None = None, omega_share: float | None = None,
          omega=None, roa_options: dict | None = None, engine: str = "codac",
          parts: int = 256, progress: Callable[[str], None] | None = None
          ) -> CompositeResult:
    """Omega first (:func:`fpl_verify.proving.roa.find_roa`, or ``omega``: a
    RegionOfAttraction already found for this policy, whose obligations are proved again
    here; ``roa_options``: more arguments of find_roa), then the cover of I into it within
    T minus Omega's reach time. VERIFIED only as the module docstring says."""
    from . import roa as roa_mod

    say = progress or (lambda s: None)
    t0 = time.monotonic()
    pr = policy.problem
    reason = (reach.refused_reason(_policy_exprs(policy)) or reach.piecewise_reason(policy)
              or reach.divisors_reason(policy))
    if reason is not None:
        return CompositeResult(UNKNOWN_VERDICT, reason, seconds=time.monotonic() - t0)
    T = float(pr.horizon)
    share = roa_mod.TIME_SHARE if omega_share is None else omega_share
    if omega is None:
        omega = roa_mod.find_roa(policy, backend=backend, delta=delta, timeout=timeout,
                                 seed=seed, max_time=share * T, log=say,
                                 **(roa_options or {}))
    elif omega.verified:  # given: proved again for this policy, never trusted
        again = check_roa(omega.certificate, policy, backend=backend, delta=delta,
                          timeout=timeout, workers=workers)
        if roa_verdict(again, policy) != VERIFIED:
            omega = roa_mod.RegionOfAttraction(roa_verdict(again, policy), None,
                                               "the given Omega does not hold for this policy")
        else:
            omega = dataclasses.replace(omega, certificate=again)
    if not omega.verified:
        return CompositeResult(omega.verdict if omega.verdict != VERIFIED else UNKNOWN_VERDICT,
                               f"no region of attraction proven: {omega.reason}", omega,
                               seconds=time.monotonic() - t0)
    cert = omega.certificate
    shape = omega_shape_reason(cert)
    if shape:
        return CompositeResult(UNKNOWN_VERDICT, shape, omega, seconds=time.monotonic() - t0)
    say(f"composite: {omega.summary()}")
    t_omega = upward_float(omega_reach_time(cert))
    horizon = T - t_omega  # the flowpipes' own limit (the sum is compared exactly below)
    spent = time.monotonic() - t0
    if engine == "codac":
        cover = cover_into(policy, omega_target(cert), horizon=horizon, settings=settings,
                           order=order, max_seconds=max(1.0, max_seconds - spent),
                           max_leaves=max_leaves, workers=workers, progress=say)
    else:  # the compiled Taylor engine, its own settings
        from . import flowpipe

        order = flowpipe.engine_order(engine)
        # (min_step 1e-4: a set whose steps collapse fails early and is split, measured on
        # the car: benchmarks/results/composite_car_chord.md)
        settings = settings if isinstance(settings, flowpipe.TaylorSettings) else \
            flowpipe.TaylorSettings(order=order, min_step=1e-4)
        cover = cover_taylor(policy, omega_target(cert), horizon=horizon, settings=settings,
                             max_seconds=max(1.0, max_seconds - spent),
                             max_leaves=max(max_leaves, 2), workers=workers, parts=parts,
                             progress=say)
    seconds = time.monotonic() - t0
    if not cover.done:
        cells = cover.unproven[:3]
        shown = "; ".join(f"[{_fmt(lo)}] .. [{_fmt(hi)}]: {w}" for lo, hi, w in cells)
        return CompositeResult(UNKNOWN_VERDICT, f"{cover.reason}: {cover.fraction:.2%} of I's "
                               f"volume proven, {len(cover.unproven)} cells not (first: "
                               f"{shown})", omega, cover, settings, order, seconds)
    if not within_horizon(cover.flow_time, cert, T):
        return CompositeResult(NOT_VERIFIED, "the time bound exceeds T: " +
                               time_text(cover.flow_time, cert, T), omega, cover, settings,
                               order, seconds)
    return CompositeResult(VERIFIED, time_text(cover.flow_time, cert, T), omega, cover,
                           settings, order, seconds)


def _policy_exprs(policy):
    from ..definedness import policy_expressions

    return policy_expressions(policy)


def _fmt(x) -> str:
    return ", ".join(f"{v:.4g}" for v in x)


# --- the file ----------------------------------------------------------------------------------


def composite_dict(result: CompositeResult, policy: Policy, policy_path, cert_path) -> dict:
    """The file form of a VERIFIED composite proof, bound to its policy and problem."""
    from .. import __version__
    from ..files import problem_to_dict, provenance, sha256_file, sha256_json

    assert result.verdict == VERIFIED and result.cover is not None
    rel = os.path.relpath(Path(policy_path).resolve(), Path(cert_path).resolve().parent)
    cert = result.omega.certificate.bound_to(rel, sha256_file(policy_path),
                                             sha256_json(problem_to_dict(policy.problem)))
    pr = policy.problem
    return {
        "format": COMPOSITE_FORMAT,
        "policy": {"path": cert.policy_path, "sha256": cert.policy_sha256},
        "problem": {"sha256": cert.problem_sha256},
        "states": [s.name for s in pr.states],
        "omega": cert.to_dict(),
        "target": omega_target(cert).to_json(),
        "settings": result.settings.to_json() | {"order": result.order},
        "cover": {"tree": list(result.cover.tree), "leaves": len(result.cover.leaves)},
        "leaves": [{"time": p.time, "steps": p.steps} | (
            {"splits": list(t)} if result.cover.splits else {"seconds": round(p.seconds, 4)})
            for p, t in zip(result.cover.leaves, result.cover.splits or
                            [()] * len(result.cover.leaves))],
        "omega_reach_time": upward_float(omega_reach_time(cert)),
        "flow_time": result.cover.flow_time,
        "reach_time": upward_float(total_time(result.cover.flow_time, cert)),
        "verdict": VERIFIED,
        "reason": result.reason,
        "seconds": round(result.seconds, 3),
        "provenance": provenance(tool=f"fpl-verify {__version__}"),
    } | ({"engine": result.settings.engine} if result.cover.splits else {})


@dataclass(frozen=True)
class CompositeFile:
    data: dict
    policy: Policy
    omega: Certificate
    settings: reach.ReachSettings
    order: int
    tree: tuple
    splits: list | None = None  # the compiled engine's split trees, one per leaf


def load_composite(path: str | os.PathLike) -> CompositeFile:
    """Schema, bound policy and problem (hashes), states, Omega's certificate (its shape
    checked exactly), settings, a well-formed tree, and a recorded target equal to the one
    Omega's numbers give; BadInput naming what is wrong."""
    from ..files import read_json, validate_schema
    from ..verifier import bound_policy

    name = str(path)
    d = read_json(path)
    validate_schema(d, "composite", name)
    policy = bound_policy(path, d["policy"].get("path"), d["policy"].get("sha256"),
                          d["problem"].get("sha256"), method="composite")
    names = [s.name for s in policy.problem.states]
    if d["states"] != names:
        raise BadInput(f"the certificate's states {d['states']} are not the problem's {names}",
                       file=name, path="$.states")
    try:
        omega = certificate_from_dict(d["omega"], name)
    except BadInput as exc:
        raise exc.located(file=name, path_prefix="$.omega") from None
    if [s.name for s in omega.states] != names:
        raise BadInput("Omega's states are not the problem's", file=name, path="$.omega.states")
    if omega.policy_sha256 not in (None, d["policy"].get("sha256")) or \
            omega.problem_sha256 not in (None, d["problem"].get("sha256")):
        raise BadInput("Omega's certificate is bound to other files than the composite",
                       file=name, path="$.omega.policy")
    shape = omega_shape_reason(omega)
    if shape:
        raise BadInput(shape, file=name, path="$.omega.V")
    if "target" in d and d["target"] != omega_target(omega).to_json():
        raise BadInput("the recorded target is not the ellipsoid of Omega's P, center and "
                       "c_out", file=name, path="$.target")
    settings, order = reach.settings_of_file(d, name)
    boxes = reach.leaves_of_file(d, policy.problem.initial_set, name)
    splits = reach.splits_of_file(d, len(boxes), name)
    return CompositeFile(d, policy, omega, settings, order, tuple(d["cover"]["tree"]), splits)


def recheck_composite(path: str | os.PathLike, *, backend: str | None = None,
                      delta: float | None = None, timeout: float | None = None,
                      workers: int | None = None):
    """Re-prove a composite file from the files alone: Omega's obligations (the ones its
    numbers give, compared with the file's), every leaf's flowpipe into Omega, and the
    time bound. ``timeout``: seconds per Omega query and for all the flowpipes (default
    the certificate's and 600)."""
    from ..verifier import RecheckResult

    t0 = time.perf_counter()
    name = str(path)

    def out(verdict, reason=""):
        return RecheckResult(name, verdict, time.perf_counter() - t0, reason)

    try:
        f = load_composite(path)
        omega, policy = f.omega, f.policy
        obls = roa_obligations(omega, policy)
        recorded = [r.name for r in omega.results]
        if recorded != [o.name for o in obls]:
            return out("REFUSED", "Omega's obligations are not the ones its V, B and levels "
                       "give: the proof must be regenerated")
        checked = check_roa(omega, policy, backend=backend or omega.backend or ROA_BACKEND,
                            delta=delta or omega.delta or 1e-3,
                            timeout=timeout or omega.timeout or 120.0, workers=workers)
        verdict = roa_verdict(checked, policy)
        if verdict != VERIFIED:
            bad = [r for r in checked.results if r.status != "unsat"]
            return out(verdict, "Omega: " + (bad[0].describe() if bad else verdict))
        T = float(policy.problem.horizon)
        v, reason, flow = reach.recheck_cover(policy, f.tree, f.settings, f.order,
                                              workers=workers, timeout=timeout or 600.0,
                                              target=omega_target(omega), splits=f.splits)
        if v != VERIFIED:
            return out(v, "flowpipes into Omega: " + reason)
        if not within_horizon(flow, omega, T):
            return out(NOT_VERIFIED, "the time bound exceeds T: " + time_text(flow, omega, T))
        return out(VERIFIED, time_text(flow, omega, T))
    except BadInput as exc:
        return out("REFUSED", str(exc))
    except SolverFailure as exc:
        return out("SOLVER FAILURE", str(exc))


# --- in the learning loop -----------------------------------------------------------------------


class CompositeLoopVerifier:
    """The composite proof as the loop's verifier (``fpl-verify learn --verifier
    composite``): accepts a candidate only when it is VERIFIED; otherwise the centres of the
    unproven cells of I (the verifier's abstract counterexamples, at most ``cells``) are
    the states the loop looks for witnesses in, with the falsifier's real traces when it
    finds any.

    Where no Omega is proven (e.g. a policy that saturates right next to its equilibrium),
    the rest of the budget goes to flowpipes from a cover of I straight into G (the reach
    method on ``engine``): a cover that reaches G is a proof of the property itself, and
    otherwise its unproven cells are the abstract counterexamples (I's centre and corners
    only when that search names none)."""

    name = "composite"

    def __init__(self, *, falsifier=None, max_seconds: float = 300.0, cells: int = 20,
                 workers: int | None = None, roa_options: dict | None = None,
                 engine: str = "taylor3", parts: int = 64):
        self.falsifier, self.max_seconds = falsifier, max_seconds
        self.cells, self.workers, self.roa_options = cells, workers, roa_options
        self.engine, self.parts = engine, parts

    def __call__(self, policy: Policy, *, seed: int):
        from ..loop import VerifierVerdict
        from .adapter import abstract_verdict

        t0 = time.perf_counter()
        r = prove(policy, seed=seed % (2**32), max_seconds=self.max_seconds,
                  workers=self.workers, roa_options=self.roa_options, engine=self.engine,
                  parts=self.parts)
        if r.verdict == VERIFIED:
            return VerifierVerdict(True, r.summary(), seconds=time.perf_counter() - t0,
                                   detail={"verdict": r.verdict})
        states = r.unproven_states(self.cells)
        summary, fraction, into = r.summary(), r.fraction, "omega"
        if not len(states) and r.omega is not None and not r.omega.verified:
            g = self._into_goal(policy, self.max_seconds - (time.perf_counter() - t0))
            if g is not None and g.verdict == reach.VERIFIED:
                return VerifierVerdict(True, f"{summary}; flowpipes from {len(g.cover.leaves)} "
                                       "boxes covering I reach G within T: VERIFIED",
                                       seconds=time.perf_counter() - t0,
                                       detail={"verdict": VERIFIED, "into": "goal"})
            if g is not None:
                summary += f"; flowpipes into G: {g.reason}"
                fraction, into = g.proved_fraction, "goal"
                states = np.array([0.5 * (np.asarray(lo, float) + np.asarray(hi, float))
                                   for lo, hi, *_ in g.failures[: self.cells]], float)
            if not len(states):  # nothing named: I's centre and corners
                I = policy.problem.initial_set
                states = np.vstack([I.center[None], I.corners()[: self.cells - 1]])
        return abstract_verdict(policy, states, summary, self.falsifier, seed, t0,
                                {"verdict": r.verdict, "proved_fraction": fraction,
                                 "abstract_points": len(states), "into": into})

    def _into_goal(self, policy: Policy, seconds: float):
        """The reach method into G with ``seconds`` left, or None when nothing is left or the
        engine is the codac one (whose cover search has no per-cell failures to hand on)."""
        if seconds < 1.0 or self.engine == "codac":
            return None
        from . import flowpipe

        st = flowpipe.TaylorSettings(order=flowpipe.engine_order(self.engine), min_step=1e-4)
        return flowpipe.prove(policy, settings=st, max_seconds=seconds, workers=self.workers,
                              parts=self.parts)
