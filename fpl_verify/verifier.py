"""The formal verifier: find a Lyapunov-style certificate, prove it, re-check certificate files.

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

Levels for a quadratic V are closed forms: ``c_in = min_i g_i^2 / (P^-1)_ii``
(the largest ellipsoid in G, shrunk), ``c_out = max`` of V over I's corners
(exact: V is convex), B = the ellipsoid's bounding box ``x_c +- sqrt(c_out
(P^-1)_ii)`` (enlarged slightly, refused if it leaves X); eps (and, for interval
backends on up to 3 states, a proportional part ``rate``) give the smallest time bound
the sampled decrease in the annulus allows, half of it kept in reserve; a candidate
whose bound exceeds the horizon T is dropped before any solver runs.
Every number is kept short (P to 3 or 6 significant digits, levels to 4, B on a
dyadic grid): z3 is many times slower on long rationals.

Every candidate is screened by sampling first; only survivors reach a backend.
The verdict is VERIFIED only when every obligation query is unsat from a sound
backend; a candidate answer is an abstract counterexample (reported with the
obligation evaluated there in floating point); unknown answers give UNKNOWN.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import sympy as sp

from .basis import Basis, Policy
from .certificate import (
    DEFINED,
    EXACT,
    NOT_VERIFIED,
    UNKNOWN_VERDICT,
    VERIFIED,
    Certificate,
    Obligation,
    ObligationResult,
    load_certificate,
    policy_obligations,
)
from .errors import BadInput, SolverFailure
from .problem import Box, Problem
from .solvers.query import CANDIDATE, UNKNOWN, UNSAT, Answer, Query

DEFAULT_BACKEND = "codac"
DEFAULT_DELTA = 1e-3
DEFAULT_TIMEOUT = 300.0

GOAL_SHRINK = 0.9  # c_in: this fraction of the largest level set inside G
START_MARGIN = 1.001  # c_out: this factor above V's maximum over I
BOX_MARGIN = 1.02  # B: the sublevel set's bounding box, enlarged by this factor
DOMAIN_SHRINK = 0.97  # the SDP keeps {V <= 1} inside this fraction of X
EPS_FRACTION = 0.5  # eps + rate (V - c_in): this fraction of the sampled decrease
MARGIN_FRACTIONS = (EPS_FRACTION, 0.75, 0.9)  # larger ones when the bound misses T


# --- the closed loop, numerically ---------------------------------------------------------


def closed_loop_rhs(policy: Policy) -> Callable[[np.ndarray], np.ndarray]:
    """x -> f(x) = F(x, sat_U(pi(x))) for batches (B, n) -> (B, n)."""
    problem = policy.problem
    return lambda X: problem.rhs(X, policy(X))


def closed_loop_equilibrium(policy: Policy) -> np.ndarray:
    """A zero of f, shape (n,): the nominal equilibrium when f vanishes there; else Newton
    (hybr) from it; else the end of a long closed-loop run from it, polished by Newton.

    A learned policy need not vanish at the nominal point, and where an input saturates
    there Newton from it fails (the learned ducted-fan policies: both inputs at their bounds
    at x = 0, where f is not 0); the run finds the point the traces settle at instead. The
    zero may lie outside G (callers check). With no zero found, the nominal point is
    returned: callers check |f| there (:func:`is_equilibrium`)."""
    from scipy.optimize import root

    f = closed_loop_rhs(policy)
    x0 = np.array(policy.problem.equilibrium_state, float)
    if is_equilibrium(policy, x0, 1e-12):
        return x0

    def polish(start: np.ndarray) -> np.ndarray | None:
        if is_equilibrium(policy, start):
            return start
        # hybr may report "not making good progress" at a residual of 1e-18 (the learned
        # car policy): the residual, not the flag, decides
        sol = root(lambda x: f(x[None])[0], start, method="hybr", tol=1e-14)
        ok = policy.problem.domain.contains(sol.x[None])[0]
        return sol.x if ok and is_equilibrium(policy, sol.x) else None

    found = polish(x0)
    if found is None:
        end = settling_point(policy, x0)
        if end is not None:
            found = polish(end)
    return x0 if found is None else found


def settling_point(policy: Policy, x0: np.ndarray) -> np.ndarray | None:
    """Where the closed loop from x0 is after 10 T (LSODA, tight tolerances), or None when
    the run fails or blows up."""
    from scipy.integrate import solve_ivp

    f = closed_loop_rhs(policy)
    run = solve_ivp(lambda t, x: f(x[None])[0], (0.0, 10.0 * policy.problem.horizon),
                    np.asarray(x0, float), method="LSODA", rtol=1e-10, atol=1e-12)
    end = run.y[:, -1]
    return end if run.success and np.all(np.isfinite(end)) else None


def settles_outside_goal(policy: Policy, x_e: np.ndarray | None = None) -> np.ndarray | None:
    """The equilibrium outside G where the closed loop from the centre of I settles, or
    None (it settles in G, or no equilibrium was found). ``x_e``: the closed loop's
    equilibrium if already known (:func:`closed_loop_equilibrium`). Such a policy can
    satisfy "reach G within T" (its traces cross G on the way) but has no certificate of
    the form of :mod:`fpl_verify.certificate` (see :func:`verify`)."""
    if x_e is None:
        x_e = closed_loop_equilibrium(policy)
    if not is_equilibrium(policy, x_e) or policy.problem.goal_set.contains(x_e[None])[0]:
        return None
    end = settling_point(policy, policy.problem.initial_set.center)
    return x_e if end is not None and np.max(np.abs(end - x_e)) < 1e-6 else None


def is_equilibrium(policy: Policy, x: np.ndarray, tol: float = 1e-9) -> bool:
    """|f(x)| < tol in every component (f the saturated closed loop)."""
    fx = closed_loop_rhs(policy)(np.asarray(x, float)[None])[0]
    return bool(np.all(np.isfinite(fx)) and np.max(np.abs(fx)) < tol)


def closed_loop_jacobian(policy: Policy, x: np.ndarray) -> np.ndarray:
    """df/dx at x by central differences, shape (n, n). Where an input is saturated its
    row of d sat(pi)/dx is zero, which the differences reproduce."""
    f = closed_loop_rhs(policy)
    h = 1e-6 * np.maximum(1.0, np.abs(x))
    E = np.diag(h)
    fp = f(x[None, :] + E)
    fm = f(x[None, :] - E)
    return ((fp - fm) / (2 * h[:, None])).T


def lqr_policy(problem: Problem, Q: np.ndarray | None = None, R: np.ndarray | None = None,
               scale: float = 1.0) -> Policy:
    """The continuous-time LQR ``u = u* + K (x - x*)`` as an affine policy (the MPC's
    stage weights by default), ``scale`` multiplying K. A baseline and a test policy."""
    from scipy.linalg import solve_continuous_are

    A, B = problem.linearization()
    w = np.array(problem.mpc.stage_weights, float)
    m = problem.m
    Q = np.diag(np.maximum(w[m:], 1e-6)) if Q is None else np.asarray(Q, float)
    R = np.diag(np.maximum(w[:m], 1e-6)) if R is None else np.asarray(R, float)
    S = solve_continuous_are(A, B, Q, R)
    K = -scale * np.linalg.solve(R, B.T @ S)
    xe = np.array(problem.equilibrium_state)
    ue = np.array(problem.equilibrium_input)
    theta = np.hstack([(ue - K @ xe)[:, None], K])
    return Policy(problem, Basis.affine(problem), theta, {"origin": f"lqr(scale={scale})"})


# --- the tube of traces from I -------------------------------------------------------------


@dataclass(frozen=True)
class Tube:
    """Simulated closed-loop traces from I (corners, then random states), RK4.

    ``points`` (k, n): states along the traces before they first enter G (where a
    certificate needs V to decrease); ``lo``, ``hi`` (n,): the box of every state seen;
    ``left``: (x0, t, x) of the first trace that left the domain X, else None (S must
    contain every trace from I, so then no certificate with B inside X exists)."""

    points: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    left: tuple | None = None
    unreached: int = 0
    traces: int = 0


def simulate_tube(policy: Policy, rng: np.random.Generator, traces: int = 400,
                  keep: int = 4000) -> Tube:
    problem = policy.problem
    I, G, X = problem.initial_set, problem.goal_set, problem.domain
    f = closed_loop_rhs(policy)
    corners = I.corners() if problem.n <= 8 else I.sample(rng, 256)
    X0 = np.vstack([corners, I.sample(rng, max(traces - len(corners), 0))])
    T = float(problem.horizon)
    dt = min(0.02, T / 500)
    steps = int(math.ceil(T / dt))
    Z = X0.copy()
    alive = ~G.contains(Z)
    lo, hi = Z.min(0), Z.max(0)
    pts = [Z[alive]]
    left = None
    every = max(1, steps // 200)
    for k in range(steps):
        k1 = f(Z)
        k2 = f(Z + dt / 2 * k1)
        k3 = f(Z + dt / 2 * k2)
        k4 = f(Z + dt * k3)
        Z = Z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not np.all(np.isfinite(Z)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(Z), 1))[0])
            left = (X0[bad], (k + 1) * dt, Z[bad])
            break
        lo, hi = np.minimum(lo, Z.min(0)), np.maximum(hi, Z.max(0))
        out = ~X.contains(Z)
        if out.any() and left is None:
            j = int(np.flatnonzero(out)[0])
            left = (X0[j], (k + 1) * dt, Z[j].copy())
        alive &= ~G.contains(Z)
        if k % every == 0:
            pts.append(Z[alive])
        if not alive.any():
            break
    P = np.vstack(pts)
    if len(P) > keep:
        P = P[rng.choice(len(P), keep, replace=False)]
    return Tube(P, lo, hi, left, int(alive.sum()), len(X0))


# --- short numbers ---------------------------------------------------------------------------


def round_sig(x: float, digits: int, direction: str = "near") -> float:
    """x to about ``digits`` significant decimal digits, rounded down, up or to nearest, as
    a short *binary* number: ``ceil(3.33 digits) + 1`` significant bits. A certificate's
    numbers enter the proof as their exact doubles (the number rule), and a dyadic with a
    short mantissa is a short exact rational (0.408072 as a double is p/2^54 with a
    16-digit p: z3 slows down badly on such fractions; 0.40807247... = 427901/2^20 is
    quick)."""
    if x == 0 or not math.isfinite(x):
        return float(x)
    bits = math.ceil(3.33 * digits) + 1
    m, e = math.frexp(x)  # x = m 2^e, 0.5 <= |m| < 1: exact
    scaled = math.ldexp(m, bits)  # exact
    k = {"down": math.floor, "up": math.ceil}.get(direction, round)(scaled)
    return math.ldexp(float(k), e - bits)  # exact: k has at most bits + 1 bits


def tidy_matrix(P: np.ndarray, digits: int = 6) -> np.ndarray:
    """A symmetric matrix with short entries (entries below 1e-9 of the largest become 0)."""
    P = 0.5 * (P + P.T)
    big = float(np.max(np.abs(P)))
    out = np.array([[0.0 if abs(v) < 1e-9 * big else round_sig(float(v), digits) for v in row]
                    for row in P])
    return 0.5 * (out + out.T)


def tidy_vector(x: np.ndarray, digits: int = 8) -> np.ndarray:
    return np.array([0.0 if abs(v) < 1e-12 else round_sig(float(v), digits) for v in x])


def outward_box(lo: np.ndarray, hi: np.ndarray, within: Box | None = None) -> Box:
    """[lo, hi] rounded outward to a dyadic grid (about 1/1000 of each width), so every
    bound is a double with a short exact value; clipped to ``within`` (whose bounds are
    kept exactly) if given."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    out_lo, out_hi = [], []
    for i, (a, b) in enumerate(zip(lo, hi)):
        step = 2.0 ** math.floor(math.log2(max(b - a, 1e-12) / 1000))
        a2, b2 = math.floor(a / step) * step, math.ceil(b / step) * step
        if within is not None:
            a2, b2 = max(a2, within.lo[i]), min(b2, within.hi[i])
        out_lo.append(a2)
        out_hi.append(b2)
    return Box(tuple(out_lo), tuple(out_hi))


# --- levels, box and margin of a quadratic V -----------------------------------------------


@dataclass(frozen=True)
class Screening:
    """A candidate V checked by sampling before any solver runs."""

    origin: str
    certificate: Certificate | None
    reason: str = ""  # why it was dropped
    violations: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (k, n)


def quadratic_levels(problem: Problem, P: np.ndarray, center: np.ndarray
                     ) -> tuple[float, float, Box] | str:
    """(c_in, c_out, B) for V = (x-c)'P(x-c), or the reason there are none."""
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return "P is not positive definite"
    Pinv = np.linalg.inv(P)
    d = np.sqrt(np.diag(Pinv))  # the unit ellipsoid's half-widths
    G, I, X = problem.goal_set, problem.initial_set, problem.domain
    room = np.minimum(G.upper - center, center - G.lower)
    if np.any(room <= 0):
        return "the center of V is not inside G"
    c_in = round_sig(GOAL_SHRINK * float(np.min(room**2 / np.diag(Pinv))), 4, "down")
    C = I.corners() - center
    c_out = round_sig(START_MARGIN * float(np.max(np.einsum("bi,ij,bj->b", C, P, C))), 4, "up")
    c_out = max(c_out, round_sig(1.5 * c_in, 4, "up"))
    half = BOX_MARGIN * np.sqrt(c_out) * d
    lo, hi = center - half, center + half
    bad = np.flatnonzero((lo < X.lower) | (hi > X.upper))
    if bad.size:
        i = int(bad[0])
        return (f"the sublevel set V <= c_out that covers I leaves the domain X in "
                f"{problem.states[i].name} (it spans [{lo[i]:.4g}, {hi[i]:.4g}], X is "
                f"[{X.lo[i]:.4g}, {X.hi[i]:.4g}])")
    return c_in, c_out, outward_box(lo, hi, X)


def sample_annulus_quadratic(P: np.ndarray, center: np.ndarray, c_in: float, c_out: float,
                             rng: np.random.Generator, count: int) -> np.ndarray:
    """Points with c_in <= V <= c_out, denser near the inner level: (count, n)."""
    n = len(center)
    L = np.linalg.cholesky(np.linalg.inv(P))  # x = c + L z with |z|^2 = V
    z = rng.normal(size=(count, n))
    z /= np.linalg.norm(z, axis=1)[:, None]
    # half of the levels log-uniform (the thin inner shell), half uniform in volume
    k = count // 2
    lv = np.empty(count)
    lv[:k] = np.exp(rng.uniform(np.log(c_in), np.log(c_out), k))
    lv[k:] = (c_in ** (n / 2) + rng.uniform(size=count - k) * (c_out ** (n / 2) - c_in ** (n / 2))
              ) ** (2 / n)
    return center + (z * np.sqrt(lv)[:, None]) @ L.T


def screen_quadratic(policy: Policy, P: np.ndarray, center: np.ndarray, origin: str,
                     rng: np.random.Generator, count: int = 20000, *,
                     proportional: bool = True) -> Screening:
    """Levels, box, eps (and rate, if ``proportional``) for a quadratic V, checked on
    ``count`` annulus samples. P's entries are kept to 3 significant digits when that
    survives the samples (exact solvers are much faster on short numbers), else 6."""
    first = _screen(policy, tidy_matrix(P, 3), tidy_vector(center), origin, rng, count,
                    proportional)
    if first.certificate is not None:
        return first
    second = _screen(policy, tidy_matrix(P, 6), tidy_vector(center), origin, rng, count,
                     proportional)
    return second if second.certificate is not None or not len(first.violations) else first


def _screen(policy: Policy, P: np.ndarray, center: np.ndarray, origin: str,
            rng: np.random.Generator, count: int, proportional: bool) -> Screening:
    problem = policy.problem
    lv = quadratic_levels(problem, P, center)
    if isinstance(lv, str):
        return Screening(origin, None, lv)
    c_in, c_out, B = lv
    Z = sample_annulus_quadratic(P, center, c_in, c_out, rng, count)
    Z = Z[B.contains(Z)]
    F = closed_loop_rhs(policy)(Z)
    D = Z - center
    Vdot = 2 * np.einsum("bi,ij,bj->b", D, P, F)
    worst = float(Vdot.max()) if len(Vdot) else -1.0
    if worst >= 0:
        order = np.argsort(-Vdot)[:50]
        order = order[Vdot[order] >= 0]
        return Screening(origin, None, f"V increases at sampled points of the annulus "
                         f"(max grad V . f = {worst:.4g} at x = {_fmt(Z[order[0]])})",
                         Z[order])
    Vz = np.einsum("bi,ij,bj->b", D, P, D)
    # half of the sampled decrease in reserve; less when that bound misses T (the backend
    # decides either way)
    for fraction in MARGIN_FRACTIONS:
        eps, rate = fastest_margin(Vdot, Vz, c_in, c_out, proportional, fraction)
        cert = Certificate.quadratic(problem.states, P, center, B, c_in, c_out, eps, origin,
                                     rate)
        late = beyond_horizon(cert, problem)
        if not late:
            return Screening(origin, cert)
    return Screening(origin, None, late)


def beyond_horizon(cert: Certificate, problem: Problem) -> str:
    """Why a candidate cannot prove "within T" (its bound exceeds the horizon), or ""."""
    from .certificate import horizon_text, meets_horizon, reach_time_bound, seconds_text

    if meets_horizon(cert, problem.horizon):
        return ""
    shown = seconds_text(reach_time_bound(cert)[1], problem.horizon)
    return (f"the decrease the samples allow (eps {cert.eps:.3g}, rate {cert.rate:.3g}) "
            f"proves G within {shown} s at best, beyond the horizon T = "
            f"{horizon_text(problem.horizon)} s")


def fastest_margin(Vdot: np.ndarray, V: np.ndarray, c_in: float, c_out: float,
                   proportional: bool = True, fraction: float = EPS_FRACTION
                   ) -> tuple[float, float]:
    """(eps, rate) of ``V' <= -eps - rate (V - c_in)`` with the smallest time bound the
    annulus samples allow, asking ``fraction`` of each sampled decrease
    (``eps + rate (V_j - c_in) <= fraction (-V'_j)``). For a fixed rate the largest eps
    is a minimum over the samples; the bound falls in both, so a search over the rate
    (0 and a log grid up to the largest feasible one) picks the pair. Both are rounded
    down to 3 digits (still feasible). ``proportional=False``: rate 0 (exact solvers pay
    dearly for the proportional part)."""
    D = fraction * -np.asarray(Vdot, float)
    above = np.maximum(np.asarray(V, float) - c_in, 0.0)
    gap = c_out - c_in
    eps0 = round_sig(float(D.min()), 3, "down")
    if not proportional or not eps0 > 0:
        return eps0, 0.0
    best = (gap / eps0, eps0, 0.0)
    pos = above > 0
    if pos.any():
        top = float(np.min(D[pos] / above[pos]))
        for r in np.geomspace(top * 1e-4, top, 120) if top > 0 and math.isfinite(top) else ():
            r3 = round_sig(float(r), 3, "down")
            eps = round_sig(float(np.min(D - r3 * above)), 3, "down")
            if r3 > 0 and eps > 0 and math.log1p(r3 * gap / eps) / r3 < best[0]:
                best = (math.log1p(r3 * gap / eps) / r3, eps, r3)
    return best[1], best[2]


def _fmt(x) -> str:
    return "[" + ", ".join(f"{v:.4g}" for v in np.asarray(x, float)) + "]"


def lyapunov_candidates(policy: Policy, center: np.ndarray, A_cl: np.ndarray
                        ) -> list[tuple[str, np.ndarray]]:
    """P solving A_cl' P + P A_cl = -Q for several Q; empty if A_cl is not Hurwitz."""
    from scipy.linalg import solve_continuous_lyapunov

    problem = policy.problem
    n, m = problem.n, problem.m
    if np.max(np.linalg.eigvals(A_cl).real) >= 0:
        return []
    I = problem.initial_set
    spread = np.maximum(np.maximum(I.upper - center, center - I.lower), 1e-9)
    w = np.array(problem.mpc.stage_weights[m:], float)
    h = np.array(problem.mpc.terminal_weights, float)
    choices = [("identity", np.eye(n))]
    if np.all(w > 0):
        choices.append(("mpc stage weights", np.diag(w)))
    if np.all(h > 0):
        choices.append(("mpc terminal weights", np.diag(h)))
    choices.append(("shape of I", np.diag(1 / spread**2)))
    out = []
    for name, Q in choices:
        P = solve_continuous_lyapunov(A_cl.T, -Q)
        P = 0.5 * (P + P.T)
        out.append((f"lyapunov(Q={name})", P))
    return out


def _level_set_shape(P, W, I, center, r) -> list:
    """SDP constraints on V = (x - c)'P(x - c): P >= 1e-6 W, the corners of I inside
    {V <= 1}, and {V <= 1} inside the box of half-widths r about c (Schur complements)."""
    import cvxpy as cp

    n = len(center)
    cons = [P >> 1e-6 * W]
    for c in I.corners() - center:
        cons.append(cp.sum(cp.multiply(np.outer(c, c), P)) <= 1)
    for i in range(n):
        e = np.zeros((n, 1))
        e[i] = 1
        cons.append(cp.bmat([[np.array([[r[i] ** 2]]), e.T], [e, P]]) >> 0)
    return cons


def sdp_quadratic(policy: Policy, center: np.ndarray, A_cl: np.ndarray, points: np.ndarray,
                  ) -> tuple[np.ndarray, float] | str:
    """The P of the counterexample-guided SDP (see the module docstring) for the sample
    set ``points`` (k, n): (P, t) with t the decrease rate achieved, or a reason."""
    import cvxpy as cp

    problem = policy.problem
    n = problem.n
    I, X = problem.initial_set, problem.domain
    spread = np.maximum(np.maximum(I.upper - center, center - I.lower), 1e-6)
    W = np.diag(1 / spread**2)
    r = DOMAIN_SHRINK * np.minimum(X.upper - center, center - X.lower)
    if np.any(r <= 0):
        return "the closed-loop equilibrium is on the boundary of X"
    P = cp.Variable((n, n), symmetric=True)
    t = cp.Variable()
    cons = [*_level_set_shape(P, W, I, center, r), t <= 10.0]
    M = A_cl.T @ P + P @ A_cl
    cons.append(0.5 * (M + M.T) << -t * W)
    if len(points):
        D = points - center
        F = closed_loop_rhs(policy)(points)
        G = np.einsum("bi,bj->bij", D, F)  # V'(x_j) = 2 <G_j, P>
        G = 0.5 * (G + np.transpose(G, (0, 2, 1)))
        nrm = np.einsum("bi,ij,bj->b", D, W, D)
        flat = G.reshape(len(points), -1)
        cons.append(2 * flat @ cp.vec(P, order="F") <= -t * nrm)
    prob = cp.Problem(cp.Maximize(t), cons)
    for solver in ("CLARABEL", "SCS"):
        try:
            from .mve import solve_quietly

            solve_quietly(prob, solver=solver)
        except Exception:  # noqa: BLE001 - a solver failure: try the next one
            continue
        if prob.status in ("optimal", "optimal_inaccurate") and P.value is not None:
            break
    else:
        return f"the SDP for a quadratic V failed ({prob.status})"
    if prob.status not in ("optimal", "optimal_inaccurate") or P.value is None:
        return f"the SDP for a quadratic V is {prob.status}"
    if t.value is None or t.value <= 1e-9:
        return (f"no quadratic V decreases on all {len(points)} sample points and covers I "
                f"inside X (best rate {float(t.value or 0):.3g})")
    Pv = 0.5 * (P.value + P.value.T)
    return Pv, float(t.value)



# --- the FPU rounding mode ---------------------------------------------------------------------
#
# Importing codac (GAOL) switches the process to upward rounding, which its interval
# arithmetic needs, and which perturbs everything else (float('4251e-6') parses one ulp
# high). The codac backend imports codac and solves inside ``solvers.rounding.upward()``;
# the verifier additionally restores the caller's mode around every backend call, so
# that no backend can leave the rest of the toolkit rounding upward.


def rounding_mode() -> int | None:
    from .solvers.rounding import get_mode

    return get_mode()


def get_backend_guarded(name: str):
    """``solvers.get_backend(name)``, the caller's rounding mode kept."""
    from .solvers import get_backend
    from .solvers.rounding import get_mode, set_mode

    before = get_mode()
    try:
        return get_backend(name)
    finally:
        set_mode(before)


def solve_guarded(be, query: Query, *, delta: float, timeout: float) -> Answer:
    """``be.solve``, the caller's rounding mode restored afterwards."""
    from .solvers.rounding import get_mode, set_mode

    before = get_mode()
    try:
        return be.solve(query, delta=delta, timeout=timeout)
    finally:
        set_mode(before)


# --- running obligations through a backend ---------------------------------------------------


def _solve_one(backend_name: str, query: Query, delta: float, timeout: float) -> Answer:
    """One query in a worker process (codac on one process: the pool is the split)."""
    if backend_name == "codac":
        from .solvers import get_backend
        from .solvers.rounding import get_mode, set_mode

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

INTERVAL_BACKENDS = ("codac", "dreal", "ivk")  # they take a decrease query over the level shell


def _from_shell(answer: Answer, center: Sequence[float]) -> Answer:
    """A shell query's answer in state coordinates: (z, s) -> x = center + s z (a box
    by its interval hull, used to look for a point violating the original query)."""
    n = len(center)

    def state(p):
        return tuple(float(c + p[n] * z) for c, z in zip(center, p[:n]))

    point = state(answer.point) if answer.point is not None else None
    box = None
    if answer.box is not None:
        sl, sh = answer.box[n]
        box = []
        for c, (zl, zh) in zip(center, answer.box[:n]):
            ends = [sl * zl, sl * zh, sh * zl, sh * zh]
            box.append((float(c + min(ends)), float(c + max(ends))))
        box = tuple(box)
    return replace(answer, point=point, box=box, candidates=())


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
        parts = split_query(q0, split) if ob.kind == "decrease" and split > 1 else [q0]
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
        from .solvers.workers import WorkerLost, Workers, WorkerTimeout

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
            pairs = [(q, _from_shell(a, ob.shell_center)) for q, a in pairs]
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
            results[k] = ObligationResult(ob.kind, ob.name, UNSAT, backend, seconds, stats=stats)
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


# --- user-supplied V ------------------------------------------------------------------------


def user_certificate(policy: Policy, V: sp.Expr | str, *, rng: np.random.Generator,
                     samples: int = 20000) -> Certificate | str:
    """Levels, box and eps for a V the user gives (text in the file grammar or sympy)."""
    from scipy.optimize import minimize

    from .expr import parse

    problem = policy.problem
    xs = problem.states
    if isinstance(V, str):
        V = parse(V, {s.name: s for s in xs})
    extra = V.free_symbols - set(xs)
    if extra:
        raise BadInput(f"V uses symbol(s) {sorted(map(str, extra))} that are not states")
    # A quadratic V with a positive definite Hessian gets the closed forms.
    try:
        poly = sp.Poly(sp.expand(V), *xs)
    except sp.PolynomialError:
        poly = None
    if poly is not None and poly.total_degree() == 2:
        H = np.array(sp.hessian(V, xs), dtype=float)
        grad0 = np.array([float(sp.diff(V, x).subs({s: 0 for s in xs})) for x in xs])
        try:
            np.linalg.cholesky(H)
            center = np.linalg.solve(H, -grad0)
            P = H / 2
            const = float(V.subs(dict(zip(xs, center))))
            if abs(const) < 1e-12:
                scr = screen_quadratic(policy, P, center, "user", rng, samples)
                if scr.certificate is None:
                    return scr.reason
                c = scr.certificate
                return Certificate(tuple(xs), V, c.box, c.c_in, c.c_out, c.eps, origin="user",
                                   rate=c.rate)
        except np.linalg.LinAlgError:
            pass
    from .certificate import _lambdified

    raw_fV = _lambdified(V, xs)

    def fV(Z):  # nan where V is undefined (numpy's warnings silenced; checked below)
        with np.errstate(all="ignore"):
            return raw_fV(Z)

    I, G, X = problem.initial_set, problem.goal_set, problem.domain
    # c_out: V's maximum over I (corners, samples, then a local search from the best).
    S = np.vstack([I.corners() if problem.n <= 12 else I.sample(rng, 4096), I.sample(rng, samples)])
    vals = fV(S)
    if not np.all(np.isfinite(vals)):
        return (f"V is undefined (or not finite) at x = {_fmt(S[~np.isfinite(vals)][0])} in I: "
                "a certificate's V must be defined on all of B")
    best = S[np.argsort(-vals)[:5]]
    top = float(vals.max())
    for x0 in best:
        r = minimize(lambda x: -fV(x[None])[0], x0, bounds=list(zip(I.lo, I.hi)),
                     method="L-BFGS-B")
        top = max(top, -float(r.fun))
    c_out = round_sig(top * START_MARGIN + 1e-9 * max(1.0, abs(top)), 4, "up")
    # B: the samples of X with V <= c_out, their bounding box enlarged, inside X.
    Z = X.sample(rng, 20 * samples)
    inside = Z[fV(Z) <= c_out]
    inside = np.vstack([inside, I.corners() if problem.n <= 12 else I.sample(rng, 1)])
    pad = 0.05 * X.width
    B = outward_box(inside.min(0) - pad, inside.max(0) + pad, X)
    # c_in: below V's minimum over B outside G (sampled on the faces of G and outside).
    faces = []
    for i in range(problem.n):
        for g in (G.lo[i], G.hi[i]):
            P_ = G.sample(rng, max(samples // (2 * problem.n), 64))
            P_[:, i] = g
            faces.append(P_)
    out = B.sample(rng, samples)
    undefined = ~np.isfinite(fV(out))
    if undefined.any():  # the definedness obligations would refute it; say so plainly
        return (f"V is undefined (or not finite) at x = {_fmt(out[undefined][0])}, in the box "
                "B it needs: a certificate's V must be defined on all of B")
    out = out[~G.contains(out)]
    cand = np.vstack(faces + [out])
    low = float(fV(cand).min())
    c_in = round_sig(GOAL_SHRINK * low, 4, "down")
    if not 0 < c_in < c_out:
        return (f"V has no level set inside G below the level covering I (min over B outside G "
                f"{low:.4g}, max over I {top:.4g})")
    # eps: the smallest sampled decrease in the annulus.
    Vdot = derivative_fn(policy, V)
    Z = B.sample(rng, 20 * samples)
    v = fV(Z)
    Z = Z[(v >= c_in) & (v <= c_out)]
    if not len(Z):
        return "no sample fell in the annulus c_in <= V <= c_out"
    d = Vdot(Z)
    if d.max() >= 0:
        return (f"V increases at sampled points of the annulus (max grad V . f = "
                f"{d.max():.4g} at x = {_fmt(Z[np.argmax(d)])})")
    eps, rate = fastest_margin(d, fV(Z), c_in, c_out)
    return Certificate(tuple(xs), V, B, c_in, c_out, eps, origin="user", rate=rate)


def derivative_fn(policy: Policy, V: sp.Expr) -> Callable[[np.ndarray], np.ndarray]:
    """x -> grad V(x) . f(x) numerically: (B, n) -> (B,)."""
    from .certificate import _lambdified

    xs = policy.problem.states
    grads = [_lambdified(sp.diff(V, x), xs) for x in xs]
    f = closed_loop_rhs(policy)

    def fn(X):
        X = np.atleast_2d(X)
        F = f(X)
        return sum(g(X) * F[:, i] for i, g in enumerate(grads))

    return fn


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
            return (f"VERIFIED by {c.backend} (delta {c.delta:g}): {c.kind} V ({c.origin}), "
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


def _failure_reason(cert: Certificate) -> str:
    bad = cert.failures()
    cands = [r for r in bad if r.status == CANDIDATE]
    shown = (cands or list(bad))[:3]
    text = "; ".join(r.describe() for r in shown)
    more = len(bad) - len(shown)
    return text + (f" (and {more} more)" if more > 0 else "")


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

    def check(cert: Certificate) -> Certificate:
        say(f"checking {cert.kind} V ({cert.origin}) with {backend}")
        return check_certificate(cert, policy, backend=backend, delta=delta, timeout=timeout,
                                 workers=workers, split=split, progress=say)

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
        cert = check(cert)
        attempts.append(Attempt("user", cert, "" if cert.verdict == VERIFIED else
                                _failure_reason(cert)))
        return finish(cert.verdict, cert, "" if cert.verdict == VERIFIED else
                      _failure_reason(cert))

    # The proportional decrease gives a short reach-time bound but costs exact solvers
    # dearly, and codac too past 3 states (measured on the car: 745k boxes against 540k).
    proportional = backend in ("codac", "dreal") and policy.problem.n <= 3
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
    sent = 0
    for origin, P in lyapunov_candidates(policy, center, A_cl):
        scr = screen_quadratic(policy, P, center, origin, rng, samples,
                               proportional=proportional)
        if scr.certificate is None:
            say(f"{origin}: screened out: {scr.reason}")
            attempts.append(Attempt(origin, None, scr.reason))
            if len(scr.violations):
                pool = np.vstack([pool, scr.violations[:20]])
                hints.extend(scr.violations[:3])
            continue
        last = check(scr.certificate)
        sent += 1
        attempts.append(Attempt(origin, last, "" if last.verdict == VERIFIED else
                                _failure_reason(last)))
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
            attempts.append(Attempt(f"sdp[{it}]", None, sol))
            say(f"sdp[{it}]: {sol}")
            break
        P, rate = sol
        origin = f"sdp(rate {rate:.3g}, {len(pool)} points)"
        scr = screen_quadratic(policy, P, center, origin, rng, samples,
                               proportional=proportional)
        if scr.certificate is None:
            say(f"{origin}: screened out: {scr.reason}")
            attempts.append(Attempt(origin, None, scr.reason))
            if not len(scr.violations):
                break
            hints.extend(scr.violations[:3])
            pool = np.vstack([pool, scr.violations[:30]])
            continue
        last = check(scr.certificate)
        sent += 1
        attempts.append(Attempt(origin, last, "" if last.verdict == VERIFIED else
                                _failure_reason(last)))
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
                attempts.append(Attempt(f"fast-sdp[{it}]", None, sol))
                say(f"fast-sdp[{it}]: {sol}")
                break
            origin = f"fast-sdp(V' <= -{sol[1]:.3g} V on {len(pool)} points)"
            scr = screen_quadratic(policy, sol[0], center, origin, rng, samples)
            if scr.certificate is None:
                say(f"{origin}: screened out: {scr.reason}")
                attempts.append(Attempt(origin, None, scr.reason))
                worst = _slowest(policy, sol[0], center, rng, samples)
                if not len(worst):
                    break
                pool = np.vstack([pool, worst])
                continue
            last = check(scr.certificate)
            sent += 1
            attempts.append(Attempt(origin, last, "" if last.verdict == VERIFIED else
                                    _failure_reason(last)))
            if last.verdict == VERIFIED:
                return finish(VERIFIED, last, "")
            pool = np.vstack([_grow(pool, last), _slowest(policy, sol[0], center, rng, samples)])
    if last is None:
        reasons = "; ".join(f"{a.origin}: {a.reason}" for a in attempts[-3:])
        return finish(UNKNOWN_VERDICT, None, f"no quadratic certificate candidate survived "
                      f"sampling ({reasons})")
    return finish(last.verdict, last, _failure_reason(last))


FAST_ROUNDS = 4  # counterexample rounds of the fastest-decrease SDP


def _slowest(policy: Policy, P: np.ndarray, center: np.ndarray, rng: np.random.Generator,
             count: int, keep: int = 40) -> np.ndarray:
    """The annulus samples of V = (x-c)'P(x-c) where -V'/V is smallest (the fast SDP's
    counterexamples), (k, n)."""
    lv = quadratic_levels(policy.problem, tidy_matrix(P, 6), tidy_vector(center))
    if isinstance(lv, str):
        return np.zeros((0, policy.problem.n))
    c_in, c_out, B = lv
    Z = sample_annulus_quadratic(P, center, c_in, c_out, rng, count)
    Z = Z[B.contains(Z)]
    D = Z - center
    ratio = -2 * np.einsum("bi,ij,bj->b", D, P, closed_loop_rhs(policy)(Z)) / \
        np.einsum("bi,ij,bj->b", D, P, D)
    return Z[np.argsort(ratio)[:keep]]


def sdp_fast_quadratic(policy: Policy, center: np.ndarray, A_cl: np.ndarray,
                       points: np.ndarray, steps: int = 12) -> tuple[np.ndarray, float] | str:
    """The quadratic V with the largest lam such that ``V' <= -lam V`` at every sample
    point and for the linearisation (``A_cl' P + P A_cl <= -lam P``), I's corners in
    {V <= 1} and {V <= 1} inside X: for a fixed lam an SDP feasibility problem, so lam by
    bisection. A large lam gives a short time bound (about ln(c_out / c_in) / lam)."""
    import cvxpy as cp

    problem = policy.problem
    n = problem.n
    I, X = problem.initial_set, problem.domain
    r = DOMAIN_SHRINK * np.minimum(X.upper - center, center - X.lower)
    if np.any(r <= 0):
        return "the closed-loop equilibrium is on the boundary of X"
    spread = np.maximum(np.maximum(I.upper - center, center - I.lower), 1e-6)
    W = np.diag(1 / spread**2)
    D = points - center
    F = closed_loop_rhs(policy)(points) if len(points) else np.zeros((0, n))
    Gm = np.einsum("bi,bj->bij", D, F)
    Gm = 0.5 * (Gm + np.transpose(Gm, (0, 2, 1)))
    H = np.einsum("bi,bj->bij", D, D)

    def feasible(lam: float):
        P = cp.Variable((n, n), symmetric=True)
        cons = _level_set_shape(P, W, I, center, r)
        M = A_cl.T @ P + P @ A_cl
        cons.append(0.5 * (M + M.T) << -lam * P)
        if len(points):
            flat = (2 * Gm + lam * H).reshape(len(points), -1)
            cons.append(flat @ cp.vec(P, order="F") <= 0)
        prob = cp.Problem(cp.Minimize(0), cons)
        try:
            prob.solve(solver="CLARABEL")
        except Exception:  # noqa: BLE001 - a solver failure: treated as infeasible
            return None
        return P.value if prob.status == "optimal" and P.value is not None else None

    lo, hi = 0.0, 2.0 * float(np.min(-np.linalg.eigvals(A_cl).real))
    best = None
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        P = feasible(mid)
        if P is None:
            hi = mid
        else:
            lo, best = mid, P
    if best is None:
        return "no quadratic V decreases exponentially on the sample points inside X"
    return 0.5 * (best + best.T), lo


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


# --- re-checking certificate files ---------------------------------------------------------


@dataclass(frozen=True)
class RecheckResult:
    path: str
    verdict: str  # VERIFIED, NOT VERIFIED, UNKNOWN, REFUSED, SOLVER FAILURE
    seconds: float
    reason: str = ""
    certificate: Certificate | None = None

    @property
    def exit_code(self) -> int:
        from .errors import EXIT_BAD_INPUT, EXIT_COUNTEREXAMPLE, EXIT_OK, EXIT_SOLVER_ERROR

        return {VERIFIED: EXIT_OK, NOT_VERIFIED: EXIT_COUNTEREXAMPLE,
                "REFUSED": EXIT_BAD_INPUT}.get(self.verdict, EXIT_SOLVER_ERROR)

    def line(self) -> str:
        text = f"{self.path}: {self.verdict} ({self.seconds:.2f}s)"
        return text + (f": {self.reason}" if self.reason else "")


def certified_policy(path: str | os.PathLike) -> Policy:
    """The policy a certificate file (Lyapunov or reach) proves, hashes checked."""
    if _format_of(path).startswith("fpl-verify/reach-certificate/"):
        return load_reach_certificate(path).policy
    if _format_of(path).startswith("fpl-verify/composite/"):
        from .proving.composite import load_composite

        return load_composite(path).policy
    return load_bound(path)[1]


def load_bound(path: str | os.PathLike) -> tuple[Certificate, Policy]:
    """A certificate and the policy it proves, with the hashes checked.

    A policy or problem that changed since the proof is refused (BadInput): the
    proof must be regenerated."""
    cert = load_certificate(path)
    policy = bound_policy(path, cert.policy_path, cert.policy_sha256, cert.problem_sha256)
    return cert, policy


def bound_policy(path: str | os.PathLike, policy_path: str | None, policy_sha256: str | None,
                 problem_sha256: str | None, method: str = "lyapunov") -> Policy:
    """The policy a proof file names (relative to the proof's directory), refused when it
    or its problem changed since the proof (the hashes the proof records); the message
    gives the command that regenerates a proof of this ``method``."""
    from .files import load_policy, problem_to_dict, sha256_file, sha256_json

    if not policy_path:
        raise BadInput("the certificate names no policy file", file=str(path),
                       path="$.policy.path")
    pp = Path(policy_path)
    ppath = pp if pp.is_absolute() else Path(path).resolve().parent / pp
    if not ppath.is_file():
        raise BadInput(f"the policy file {policy_path!r} it proves is missing",
                       file=str(path), path="$.policy.path")
    how = f" --method {method}" if method != "lyapunov" else ""
    regen = f"the proof must be regenerated (fpl-verify check {ppath}{how} --certificate {path})"
    digest = sha256_file(ppath)
    if policy_sha256 != digest:
        raise BadInput(f"the policy file {policy_path!r} has changed since the proof "
                       f"(sha256 {digest[:12]}..., the certificate records "
                       f"{(policy_sha256 or 'none')[:12]}...): {regen}",
                       file=str(path), path="$.policy.sha256")
    policy = load_policy(ppath)
    pdigest = sha256_json(problem_to_dict(policy.problem))
    if problem_sha256 != pdigest:
        raise BadInput(f"the problem has changed since the proof (sha256 {pdigest[:12]}..., "
                       f"the certificate records {(problem_sha256 or 'none')[:12]}...): "
                       f"{regen}", file=str(path), path="$.problem.sha256")
    return policy


@dataclass(frozen=True)
class ReachCertificateFile:
    """A reach certificate file, checked against the files it names (no integration)."""

    data: dict
    policy: Policy
    settings: object  # reach.ReachSettings
    order: int
    leaves: int
    target: object = None  # proving.flowpipe.Target; None: the box G (files without one)


def load_reach_certificate(path: str | os.PathLike) -> ReachCertificateFile:
    """Schema, bound policy and problem (hashes), states, settings and a well-formed
    cover tree of I; BadInput naming what is wrong."""
    from . import reach
    from .files import read_json, validate_schema

    name = str(path)
    d = read_json(path)
    validate_schema(d, "reach-certificate", name)
    policy = bound_policy(path, d["policy"].get("path"), d["policy"].get("sha256"),
                          d["problem"].get("sha256"), method="reach")
    names = [s.name for s in policy.problem.states]
    if d["states"] != names:
        raise BadInput(f"the certificate's states {d['states']} are not the problem's "
                       f"{names}", file=name, path="$.states")
    settings, order = reach.settings_of_file(d, name)
    I = policy.problem.initial_set
    try:
        boxes = reach.leaves_of(d["cover"]["tree"], I.lo, I.hi)
    except ValueError as exc:
        raise BadInput(f"the cover tree is malformed: {exc}", file=name,
                       path="$.cover.tree") from None
    if len(boxes) > reach.MAX_LEAVES:
        raise BadInput(f"the cover has {len(boxes)} leaves, more than {reach.MAX_LEAVES}",
                       file=name, path="$.cover.tree")
    from .proving.flowpipe import target_of_file

    target = target_of_file(d, policy.problem, name)
    return ReachCertificateFile(d, policy, settings, order, len(boxes), target)


def recheck_reach(path: str | os.PathLike, *, workers: int | None = None,
                  timeout: float | None = None) -> RecheckResult:
    """Re-check a reach certificate: rebuild its cover of I, integrate every leaf again
    (within ``timeout`` seconds, default 600: past it SOLVER FAILURE, never a verdict)."""
    from . import reach

    t0 = time.perf_counter()
    name = str(path)
    try:
        f = load_reach_certificate(path)
        verdict, reason, t = reach.recheck_cover(f.policy, f.data["cover"]["tree"], f.settings,
                                                 f.order, workers=workers,
                                                 timeout=timeout or 600.0, target=f.target,
                                                 splits=reach.splits_of_file(f.data, f.leaves,
                                                                             name))
        if verdict == VERIFIED and f.target is not None \
                and not f.target.inside_box(f.policy.problem.goal_set):
            return RecheckResult(name, "UNKNOWN", time.perf_counter() - t0,
                                 f"every trace reaches {f.target.describe()}, which is not "
                                 "proven inside G by this file (a composite proof does that)")
        if verdict == VERIFIED:  # the recomputed time, never the file's reach_time
            reason = reach.time_text(t, f.policy.problem.horizon)
    except BadInput as exc:
        return RecheckResult(name, "REFUSED", time.perf_counter() - t0, str(exc))
    except SolverFailure as exc:
        return RecheckResult(name, "SOLVER FAILURE", time.perf_counter() - t0, str(exc))
    return RecheckResult(name, verdict, time.perf_counter() - t0, reason)


def recheck(path: str | os.PathLike, *, backend: str | None = None, delta: float | None = None,
            timeout: float | None = None, workers: int | None = None,
            split: int | None = None) -> RecheckResult:
    """Re-prove every obligation of a certificate file from the files alone (no synthesis).
    By default with the backend, delta and timeout the certificate records."""
    t0 = time.perf_counter()
    name = str(path)
    if _format_of(path).startswith("fpl-verify/reach-certificate/"):
        return recheck_reach(path, workers=workers, timeout=timeout)
    if _format_of(path).startswith("fpl-verify/composite/"):
        from .proving.composite import recheck_composite

        return recheck_composite(path, backend=backend, delta=delta, timeout=timeout,
                                 workers=workers)
    try:
        cert, policy = load_bound(path)
    except BadInput as exc:
        return RecheckResult(name, "REFUSED", time.perf_counter() - t0, str(exc))
    # the obligations its V, B and levels give (definedness ones included), compared with
    # the file's before any backend runs
    try:
        obls = policy_obligations(cert, policy)
    except BadInput as exc:
        return RecheckResult(name, "REFUSED", time.perf_counter() - t0, str(exc))
    # (the time obligation is recomputed from the numbers and T, never read from the file)
    recorded = [r.name for r in cert.results if r.kind != "time"]
    now = [o.name for o in obls if o.kind != "time"]
    if recorded and recorded != now:
        missing = [k for k in now if k not in recorded]
        return RecheckResult(name, "REFUSED", time.perf_counter() - t0,
                             "the certificate's obligations are not the ones its V, B and "
                             "levels give" + (f" (it lacks {missing[0]!r})" if missing else "")
                             + ": the proof must be regenerated")
    try:
        checked = check_certificate(
            cert, policy, backend=backend or cert.backend or DEFAULT_BACKEND,
            delta=delta or cert.delta or DEFAULT_DELTA,
            timeout=timeout or cert.timeout or DEFAULT_TIMEOUT, workers=workers, split=split,
            obligations=obls)
    except BadInput as exc:
        return RecheckResult(name, "REFUSED", time.perf_counter() - t0, str(exc))
    except SolverFailure as exc:
        return RecheckResult(name, "SOLVER FAILURE", time.perf_counter() - t0, str(exc))
    reason = time_note(checked) if checked.verdict == VERIFIED else _failure_reason(checked)
    return RecheckResult(name, checked.verdict, time.perf_counter() - t0, reason, checked)


def time_note(cert: Certificate) -> str:
    """The time obligation's note of a checked certificate ("proves G within ... s, the
    horizon T is ... s"), or ""."""
    return next((r.reason for r in cert.results if r.kind == "time"), "")


def _format_of(path: str | os.PathLike) -> str:
    """The "format" a JSON file declares ("" when unreadable: the caller reports it)."""
    from .files import read_json

    try:
        d = read_json(path)
    except BadInput:
        return ""
    f = d.get("format") if isinstance(d, dict) else None
    return f if isinstance(f, str) else ""


CERTIFICATE_KINDS = ("certificate", "reach-certificate", "composite")


def certificate_files(targets: Sequence[str | os.PathLike]) -> list[Path]:
    """Certificate files among FILES|DIRS (a directory: its *.json files whose format is a
    certificate, recursively)."""
    import json

    out: list[Path] = []
    for t in targets:
        p = Path(t)
        if p.is_dir():
            for f in sorted(p.rglob("*.json")):
                try:
                    head = f.read_text(errors="replace")[:4096]
                except OSError:
                    continue
                if any(f'"fpl-verify/{k}/' in head for k in CERTIFICATE_KINDS):
                    out.append(f)
                else:
                    try:
                        if json.loads(f.read_text()).get("format", "").startswith(
                                tuple(f"fpl-verify/{k}/" for k in CERTIFICATE_KINDS)):
                            out.append(f)
                    except (ValueError, AttributeError, OSError):
                        continue
        elif p.exists():
            out.append(p)
        else:
            raise BadInput("no such file or directory", file=str(p))
    return out


# --- in the learning loop -----------------------------------------------------------------


class FormalLoopVerifier:
    """The formal verifier as the loop's verifier (``fpl-verify learn --verifier formal``).

    Accepts a candidate only when it is VERIFIED. Otherwise it returns the abstract
    counterexample points (each a (1, n) "trace") for the loop's witness search, and,
    since an abstract point may be compatible with the demonstrator, the falsifier's
    real trace after them when it finds one (sub-sampled at the MPC step)."""

    name = "formal"

    def __init__(self, backend: str = DEFAULT_BACKEND, *, falsifier=None,
                 delta: float = DEFAULT_DELTA, timeout: float = 120.0, rounds: int = 2):
        self.backend, self.falsifier = backend, falsifier
        self.delta, self.timeout, self.rounds = delta, timeout, rounds

    def __call__(self, policy: Policy, *, seed: int):
        from .loop import VerifierVerdict, _trace_step, trace_at_step

        t0 = time.perf_counter()
        r = verify(policy, backend=self.backend, delta=self.delta, timeout=self.timeout,
                   rounds=self.rounds, seed=seed % (2**32))
        if r.verified:
            return VerifierVerdict(True, r.summary(), seconds=time.perf_counter() - t0,
                                   detail={"verdict": r.verdict})
        traces = [np.asarray(p, float)[None, :] for p in r.abstract_states()]
        note = r.summary()
        if self.falsifier is not None:
            fv = self.falsifier(policy, seed=seed)
            if not fv.accepted:
                problem = policy.problem
                traces += [trace_at_step(t, _trace_step(problem), problem.mpc.step)
                           for t in fv.traces]
                note += f"; falsifier: {fv.summary}"
        return VerifierVerdict(False, note, tuple(traces), "abstract",
                               time.perf_counter() - t0,
                               {"verdict": r.verdict, "abstract_points": len(r.abstract_states())})
