"""Levels, box and margin of a quadratic V, and the screening of a candidate by sampling.

Levels for a quadratic V are closed forms: ``c_in = min_i g_i^2 / (P^-1)_ii``
(the largest ellipsoid in G, shrunk), ``c_out = max`` of V over I's corners
(exact: V is convex), B = the ellipsoid's bounding box ``x_c +- sqrt(c_out
(P^-1)_ii)`` (enlarged slightly, refused if it leaves X); eps (and, for interval
backends on up to 3 states, a proportional part ``rate``) give the smallest time bound
the sampled decrease in the annulus allows, half of it kept in reserve; a candidate
whose bound exceeds the horizon T is dropped before any solver runs.
Every number is kept short (P to 3 or 6 significant digits, levels to 4, B on a
dyadic grid): z3 is many times slower on long rationals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..basis import Policy
from ..certificate import Certificate
from ..problem import Box, Problem
from .analysis import closed_loop_rhs

GOAL_SHRINK = 0.9  # c_in: this fraction of the largest level set inside G
START_MARGIN = 1.001  # c_out: this factor above V's maximum over I
BOX_MARGIN = 1.02  # B: the sublevel set's bounding box, enlarged by this factor
EPS_FRACTION = 0.5  # eps + rate (V - c_in): this fraction of the sampled decrease
MARGIN_FRACTIONS = (EPS_FRACTION, 0.75, 0.9)  # larger ones when the bound misses T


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
    from ..certificate import horizon_text, meets_horizon, reach_time_bound, seconds_text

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
