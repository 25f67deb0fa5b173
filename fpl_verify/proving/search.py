"""The formal verifier's search: find a Lyapunov-style certificate and prove it.

For a policy ``pi`` the closed loop is ``f(x) = F(x, sat_U(pi(x)))``. The verifier
looks for a certificate (V, B, c_in < c_out, eps) of :mod:`fpl_verify.certificate`
and asks a backend of :mod:`fpl_verify.solvers` to refute each obligation query.

Synthesis, in order (DESIGN.md section 3):

1. a quadratic ``V = (x - x_c)' P (x - x_c)`` about the closed-loop equilibrium
   x_c, P from the Lyapunov equation ``A_cl' P + P A_cl = -Q`` of the closed-loop
   linearisation, for a few Q (identity, the MPC's state weights, its terminal
   weights, the shape of I); each is screened by sampling before any solver runs;
2. if none survives, or the backend returns counterexamples, a quadratic found
   by a counterexample-guided SDP: every condition at a sample point x_j is
   linear in P (``2 (x_j - x_c)' P f(x_j) <= -t |x_j - x_c|^2``), the local
   condition is the LMI ``A_cl' P + P A_cl <= -t W``, I's corners give
   ``V <= 1`` and the sublevel set ``{V <= 1}`` inside X is an LMI per axis
   (Schur complement of ``(P^-1)_ii <= r_i^2``). Sampled violations and the
   backend's candidate points are the counterexamples that grow the sample set;
3. when every candidate's time bound misses the horizon T, a quadratic from the
   fastest-decrease SDP (the largest lam with ``V' <= -lam V`` on the sample points and
   for the linearisation, by bisection; the slowest annulus samples are its
   counterexamples), since the bound is about ``ln(c_out / c_in) / lam``;
4. or a V the user gives (text in the file grammar).

Before any of this, traces from I are simulated (RK4, the corners of I first): a
certificate's S must contain all of them inside X, so a trace that leaves X ends
the search with that reason, and the traces' states seed the SDP.

Levels, box and margins of a quadratic V: :mod:`fpl_verify.proving.levels`.

Every candidate is screened by sampling first; only survivors reach a backend.
The verdict is VERIFIED only when every obligation query is unsat from a sound
backend; a candidate answer is an abstract counterexample (reported with the
obligation evaluated there in floating point); unknown answers give UNKNOWN.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import sympy as sp

from ..basis import Policy
from ..certificate import (
    DEFINED,
    NOT_VERIFIED,
    UNKNOWN_VERDICT,
    VERIFIED,
    Certificate,
    ObligationResult,
)
from ..solvers.auto_backend import answered_by
from ..solvers.query import CANDIDATE
from .analysis import (
    closed_loop_equilibrium,
    closed_loop_jacobian,
    is_equilibrium,
    settles_outside_goal,
    simulate_tube,
)
from .candidates import (
    _slowest,
    lyapunov_candidates,
    sdp_fast_quadratic,
    sdp_quadratic,
    user_certificate,
)
from .levels import _fmt, screen_quadratic
from .scheduling import (
    DEFAULT_BACKEND,
    DEFAULT_DELTA,
    DEFAULT_TIMEOUT,
    _failure_reason,
    check_certificate,
    get_backend_guarded,
    time_note,
)

FAST_ROUNDS = 4  # counterexample rounds of the fastest-decrease SDP


# --- the verifier -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Attempt:
    """One candidate V: screened out by sampling (no certificate) or checked by a backend."""

    origin: str
    certificate: Certificate | None
    reason: str = ""

    @property
    def verdict(self) -> str:
        return self.certificate.verdict if self.certificate is not None and \
            self.certificate.results else "SCREENED OUT"


@dataclass(frozen=True, eq=False)
class VerificationResult:
    verdict: str  # VERIFIED, NOT VERIFIED (counterexamples), UNKNOWN
    certificate: Certificate | None  # the proof, or the last checked candidate
    reason: str
    attempts: tuple[Attempt, ...] = ()
    seconds: float = 0.0
    backend: str = DEFAULT_BACKEND
    # (k, n) states where synthesis failed without a solver candidate (V increasing at a
    # sampled point, the unstable direction at the equilibrium, a trace's start state)
    hints: np.ndarray | None = None

    @property
    def verified(self) -> bool:
        return self.verdict == VERIFIED

    def counterexamples(self) -> tuple[ObligationResult, ...]:
        """The abstract counterexamples (candidate points) of the last checked V."""
        if self.certificate is None:
            return ()
        return tuple(r for r in self.certificate.results
                     if r.status == CANDIDATE and r.point is not None)

    def abstract_states(self) -> np.ndarray:
        """The counterexample points, then the hints, as states (k, n) for the learning
        loop (abstract: no trace needs to pass there)."""
        # not the definedness ones: a point where the closed loop or V is undefined is no
        # state to demonstrate from (the policy's features may be undefined there)
        pts = [np.asarray(r.point, float) for r in self.counterexamples()
               if r.kind != DEFINED]
        if self.hints is not None:
            pts += list(np.asarray(self.hints, float))
        return np.array(pts, float) if pts else np.zeros((0, 0))

    def summary(self) -> str:
        if self.verified:
            c = self.certificate
            by = answered_by(r.backend for r in c.results) if c.backend == "auto" else ""
            return (f"VERIFIED by {c.backend}{by} (delta {c.delta:g}): {c.kind} V ({c.origin}), "
                    f"c_in {c.c_in:.4g} < c_out {c.c_out:.4g}, eps {c.eps:.3g}, rate "
                    f"{c.rate:.3g}: every trace from I reaches G within T and never "
                    f"leaves X ({time_note(c)}); "
                    f"{len(c.results)} obligations in {c.seconds:.1f}s")
        return f"{self.verdict}: {self.reason}"

    def to_json(self) -> dict:
        d = {"verdict": self.verdict, "reason": self.reason, "seconds": round(self.seconds, 3),
             "backend": self.backend,
             "attempts": [{"origin": a.origin, "verdict": a.verdict, "reason": a.reason}
                          for a in self.attempts]}
        if self.certificate is not None:
            d["certificate"] = self.certificate.to_dict()
            d["counterexamples"] = [r.to_json() for r in self.counterexamples()]
        return d


def verify(policy: Policy, *, backend: str = DEFAULT_BACKEND, delta: float = DEFAULT_DELTA,
           timeout: float = DEFAULT_TIMEOUT, V: sp.Expr | str | None = None,
           rounds: int = 4, samples: int = 20000, seed: int = 0, workers: int | None = None,
           split: int | None = None, log: Callable[[str], None] | None = None
           ) -> VerificationResult:
    """Find and prove a certificate for ``policy`` (see the module docstring).

    ``rounds`` bounds the candidates sent to the backend; ``samples`` the annulus
    samples per screening. Never returns VERIFIED unless every obligation query is
    unsat from a sound backend."""
    get_backend_guarded(backend)  # an unknown or unavailable backend fails here
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    say = log or (lambda s: None)
    attempts: list[Attempt] = []
    last: Certificate | None = None
    sent = 0  # candidates checked by the backend

    def check(origin: str, cert: Certificate) -> Certificate:
        """``cert`` checked by the backend, recorded as an attempt."""
        nonlocal sent
        say(f"checking {cert.kind} V ({cert.origin}) with {backend}")
        checked = check_certificate(cert, policy, backend=backend, delta=delta,
                                    timeout=timeout, workers=workers, split=split, progress=say)
        sent += 1
        attempts.append(Attempt(origin, checked, "" if checked.verdict == VERIFIED else
                                _failure_reason(checked)))
        return checked

    def dropped(origin: str, reason: str, how: str = "") -> None:
        """A candidate that never reached the backend (or the SDP that found none)."""
        say(f"{origin}: {how}{reason}")
        attempts.append(Attempt(origin, None, reason))

    hints: list[np.ndarray] = []

    def finish(verdict: str, cert: Certificate | None, reason: str) -> VerificationResult:
        h = np.array(hints[-20:], float).reshape(-1, policy.problem.n) if hints else None
        return VerificationResult(verdict, cert, reason, tuple(attempts),
                                  time.perf_counter() - t0, backend, h)

    if V is not None:
        cert = user_certificate(policy, V, rng=rng, samples=samples)
        if isinstance(cert, str):
            attempts.append(Attempt("user", None, cert))
            return finish(UNKNOWN_VERDICT, None, f"the given V: {cert}")
        cert = check("user", cert)
        return finish(cert.verdict, cert, attempts[-1].reason)

    # The proportional decrease gives a short reach-time bound but costs exact solvers
    # dearly, and codac too past 3 states (measured on the car: 745k boxes against 540k).
    proportional = backend in ("ivk", "auto") or (backend in ("codac", "dreal")
                                                   and policy.problem.n <= 3)
    center = closed_loop_equilibrium(policy)
    if not is_equilibrium(policy, center):
        say(f"no closed-loop equilibrium found (|f| > 1e-9 at {_fmt(center)}); candidates "
            "are centred there")
    elif settles_outside_goal(policy, center) is not None:
        # Traces from I settle at x_e outside G: x_e lies in the closed invariant set
        # S = {V <= c_out}, outside {V <= c_in} (inside G), where V' <= -eps < 0 but
        # f(x_e) = 0: no certificate of this form exists.
        hints.append(center)
        return finish(NOT_VERIFIED, None,
                      f"the closed loop's equilibrium {_fmt(center)} lies outside G: traces "
                      "that settle there can enter G only in passing, and no certificate "
                      "(V falling until an inner level set inside G) holds around it; "
                      "change the policy (or try --method reach)")
    A_cl = closed_loop_jacobian(policy, center)
    if not np.all(np.isfinite(A_cl)):  # e.g. exp(800) in the model: overflow in doubles
        return finish(UNKNOWN_VERDICT, None,
                      f"the closed loop's Jacobian at its equilibrium {_fmt(center)} is not "
                      "finite in floating point (an overflow): no quadratic candidate comes "
                      "from the linearisation (give one with --lyapunov, or try --method reach)")
    eig = np.linalg.eigvals(A_cl)
    if np.max(eig.real) >= 0:
        k = int(np.argmax(eig.real))
        w = np.linalg.eig(A_cl)[1][:, k].real
        w = w / max(np.max(np.abs(w) / (0.5 * policy.problem.goal_set.width)), 1e-300)
        hints += [center + w, center - w]
        return finish(NOT_VERIFIED, None,
                      f"the closed loop's linearisation at its equilibrium {_fmt(center)} has "
                      f"the eigenvalue {eig[k]:.4g} with non-negative real part: the "
                      "equilibrium is not asymptotically stable, and no quadratic candidate "
                      "comes from the linearisation (give one with --lyapunov, or try "
                      "--method reach)")
    tube = simulate_tube(policy, rng)
    if tube.left is not None:
        x0, t, x = tube.left
        hints.append(np.asarray(x0, float))
        return finish(UNKNOWN_VERDICT, None,
                      f"the simulated trace from x0 = {_fmt(x0)} leaves the domain X at "
                      f"t = {t:.3g} s (x = {_fmt(x)}): a certificate's S must contain every "
                      "trace from I inside X, so none exists for this policy and X (widen X "
                      "where the model is valid, or change the policy)")
    say(f"tube: {tube.traces} traces from I, {len(tube.points)} points, states within "
        f"{_fmt(tube.lo)} .. {_fmt(tube.hi)}")
    # counterexample points for the SDP: a subsample of the tube to start with
    pool = tube.points[rng.choice(len(tube.points), min(300, len(tube.points)),
                                  replace=False)] if len(tube.points) else \
        np.zeros((0, policy.problem.n))
    for origin, P in lyapunov_candidates(policy, center, A_cl):
        scr = screen_quadratic(policy, P, center, origin, rng, samples,
                               proportional=proportional)
        if scr.certificate is None:
            dropped(origin, scr.reason, "screened out: ")
            if len(scr.violations):
                pool = np.vstack([pool, scr.violations[:20]])
                hints.extend(scr.violations[:3])
            continue
        last = check(origin, scr.certificate)
        if last.verdict == VERIFIED:
            return finish(VERIFIED, last, "")
        pool = _grow(pool, last)
        break  # the SDP uses what the backend found
    # counterexample-guided SDP rounds
    for it in range(50):
        if sent >= rounds:
            break
        sol = sdp_quadratic(policy, center, A_cl, pool)
        if isinstance(sol, str):
            dropped(f"sdp[{it}]", sol)
            break
        P, rate = sol
        origin = f"sdp(rate {rate:.3g}, {len(pool)} points)"
        scr = screen_quadratic(policy, P, center, origin, rng, samples,
                               proportional=proportional)
        if scr.certificate is None:
            dropped(origin, scr.reason, "screened out: ")
            if not len(scr.violations):
                break
            hints.extend(scr.violations[:3])
            pool = np.vstack([pool, scr.violations[:30]])
            continue
        last = check(origin, scr.certificate)
        if last.verdict == VERIFIED:
            return finish(VERIFIED, last, "")
        grown = _grow(pool, last)
        if len(grown) == len(pool):
            break  # nothing new to learn from (unknown answers)
        pool = grown
    # every candidate so far missed the horizon: look for the fastest-decreasing V instead
    if proportional and any("beyond the horizon" in a.reason for a in attempts):
        for it in range(FAST_ROUNDS):
            if sent >= rounds + 2:
                break
            sol = sdp_fast_quadratic(policy, center, A_cl, pool)
            if isinstance(sol, str):
                dropped(f"fast-sdp[{it}]", sol)
                break
            origin = f"fast-sdp(V' <= -{sol[1]:.3g} V on {len(pool)} points)"
            scr = screen_quadratic(policy, sol[0], center, origin, rng, samples)
            if scr.certificate is None:
                dropped(origin, scr.reason, "screened out: ")
                worst = _slowest(policy, sol[0], center, rng, samples)
                if not len(worst):
                    break
                pool = np.vstack([pool, worst])
                continue
            last = check(origin, scr.certificate)
            if last.verdict == VERIFIED:
                return finish(VERIFIED, last, "")
            pool = np.vstack([_grow(pool, last), _slowest(policy, sol[0], center, rng, samples)])
    if proportional and any("beyond the horizon" in a.reason for a in attempts):
        from .bound_search import bound_search_attempt  # the bound itself minimised

        checked = bound_search_attempt(policy, center, A_cl, pool, rng, samples, check,
                                       dropped)
        last = checked or last
        if checked is not None and checked.verdict == VERIFIED:
            return finish(VERIFIED, last, "")
    if last is None:
        reasons = "; ".join(f"{a.origin}: {a.reason}" for a in attempts[-3:])
        return finish(UNKNOWN_VERDICT, None, f"no quadratic certificate candidate survived "
                      f"sampling ({reasons})")
    return finish(last.verdict, last, _failure_reason(last))


def synthesize_candidate(policy: Policy, *, V: sp.Expr | str | None = None,
                         samples: int = 20000, seed: int = 0, sdp_rounds: int = 10
                         ) -> Certificate | str:
    """A certificate candidate that survives sampling, without any solver (for export and
    inspection), or the reason there is none."""
    rng = np.random.default_rng(seed)
    if V is not None:
        return user_certificate(policy, V, rng=rng, samples=samples)
    center = closed_loop_equilibrium(policy)
    A_cl = closed_loop_jacobian(policy, center)
    if np.max(np.linalg.eigvals(A_cl).real) >= 0:
        return "the closed loop's linearisation at its equilibrium is not stable"
    pool = np.zeros((0, policy.problem.n))
    reason = "no candidate"
    for origin, P in lyapunov_candidates(policy, center, A_cl):
        scr = screen_quadratic(policy, P, center, origin, rng, samples)
        if scr.certificate is not None:
            return scr.certificate
        reason = scr.reason
        if len(scr.violations):
            pool = np.vstack([pool, scr.violations[:20]])
    for _ in range(sdp_rounds):
        sol = sdp_quadratic(policy, center, A_cl, pool)
        if isinstance(sol, str):
            return sol
        scr = screen_quadratic(policy, sol[0], center, f"sdp(rate {sol[1]:.3g})", rng, samples)
        if scr.certificate is not None:
            return scr.certificate
        reason = scr.reason
        if not len(scr.violations):
            break
        pool = np.vstack([pool, scr.violations[:30]])
    return reason


def _grow(pool: np.ndarray, cert: Certificate) -> np.ndarray:
    """Add a checked certificate's decrease counterexamples to the SDP's point set."""
    pts = [r.point for r in cert.results if r.status == CANDIDATE and r.point is not None
           and r.kind == "decrease"]
    if not pts:
        return pool
    return np.vstack([pool, np.array(pts, float)])
