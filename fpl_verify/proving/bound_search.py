"""A quadratic candidate with a short time bound, by a local search over its shape.

When every candidate of the SDPs proves "reaches G" but not within T (its bound
``ln(1 + rate (c_out - c_in) / eps) / rate``, from the sampled decrease, exceeds the
horizon), the bound itself is minimised over V = (x - c)' L L' (x - c), L lower
triangular (so V stays positive definite), by Nelder-Mead from the SDP's P: for each P,
the levels c_in, c_out and the box come from the problem (:func:`quadratic_levels`:
{V <= c_in} inside G, I inside {V <= c_out} inside X), and eps and the rate from the
closed loop's V' on a fixed set of annulus samples (:func:`fastest_margin`, the same
fraction of the sampled decrease as the screening asks). A P where V' >= 0 at a sample
is penalised by how much.

This is a heuristic that proposes a candidate, nothing more: the candidate is screened
on fresh samples and then every obligation (decrease, time and the rest) is proved by
the backend, exactly as for the SDPs' candidates. On the learned car on the shrunk I
(|y|, |v| <= 0.5, |a|, |b| <= 0.2) the SDPs' best bound was 15.9 s against T = 10 s;
this search's candidate is VERIFIED (``benchmarks/results/interval_kernel.md``).
"""

from __future__ import annotations

import math

import numpy as np

PENALTY = 100.0  # the objective where V increases at a sample (plus how much)
INVALID = 1e3  # where P gives no levels (not inside G, I's cover leaves X)


def sampled_bound(policy, P: np.ndarray, center: np.ndarray, directions: np.ndarray,
                  uniforms: np.ndarray, fraction: float) -> float:
    """The time bound the samples allow for V = (x-c)'P(x-c) (or a penalty): the annulus
    points are the fixed ``directions`` (unit vectors) at levels from ``uniforms``, half
    log-uniform and half uniform in volume, as the screening samples them."""
    from .analysis import closed_loop_rhs
    from .levels import fastest_margin, quadratic_levels

    lv = quadratic_levels(policy.problem, P, center)
    if isinstance(lv, str):
        return INVALID
    c_in, c_out, _ = lv
    n = len(center)
    try:
        L = np.linalg.cholesky(np.linalg.inv(P))
    except np.linalg.LinAlgError:
        return INVALID
    k = len(uniforms) // 2
    level = np.empty(len(uniforms))
    level[:k] = np.exp(np.log(c_in) + uniforms[:k] * (np.log(c_out) - np.log(c_in)))
    level[k:] = (c_in ** (n / 2) + uniforms[k:] * (c_out ** (n / 2) - c_in ** (n / 2))
                 ) ** (2 / n)
    X = center + (directions * np.sqrt(level)[:, None]) @ L.T
    D = X - center
    Vdot = 2 * np.einsum("bi,ij,bj->b", D, P, closed_loop_rhs(policy)(X))
    if not np.all(np.isfinite(Vdot)):
        return INVALID
    if Vdot.max() >= 0:
        return PENALTY + 10 * float(Vdot.max()) / c_out
    Vz = np.einsum("bi,ij,bj->b", D, P, D)
    eps, rate = fastest_margin(Vdot, Vz, c_in, c_out, True, fraction)
    if not eps > 0:
        return PENALTY
    gap = c_out - c_in
    return math.log1p(rate * gap / eps) / rate if rate > 0 else gap / eps


def shortest_bound_quadratic(policy, center: np.ndarray, P0: np.ndarray, *, seed: int = 0,
                             samples: int = 6000, fraction: float = 0.75,
                             evaluations: int | None = None) -> tuple[np.ndarray, float] | str:
    """(P, its sampled bound) from Nelder-Mead over P's Cholesky factor, started at P0 (a
    positive definite shape; its scale does not matter), or the reason there is none.
    ``evaluations``: the budget (default 150 per parameter)."""
    from scipy.optimize import minimize

    n = len(center)
    P0 = 0.5 * (P0 + P0.T)
    try:
        start = np.linalg.cholesky(P0 / np.max(np.linalg.eigvalsh(P0)))[np.tril_indices(n)]
    except np.linalg.LinAlgError:
        return "the starting P is not positive definite"
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(samples, n))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    uniforms = rng.uniform(size=samples)

    def shape(p: np.ndarray) -> np.ndarray:
        L = np.zeros((n, n))
        L[np.tril_indices(n)] = p
        return L @ L.T

    def objective(p: np.ndarray) -> float:
        return sampled_bound(policy, shape(p), center, directions, uniforms, fraction)

    budget = evaluations or 150 * len(start)
    r = minimize(objective, start, method="Nelder-Mead",
                 options={"maxfev": budget, "xatol": 1e-7, "fatol": 1e-4, "adaptive": True})
    best = float(r.fun)
    if best >= PENALTY:
        return (f"no quadratic V with a decrease at every sample found near the SDP's "
                f"(the search ended at {best:.4g})")
    return shape(r.x), best


def bound_search_attempt(policy, center, A_cl, pool, rng, samples: int, check, dropped):
    """One candidate from :func:`shortest_bound_quadratic`, screened and checked: the
    search's ``check(origin, cert)`` (which records the attempt) gives the checked
    certificate; a candidate that never reaches the backend is ``dropped(origin, reason,
    how)`` and None returned. Started from the SDP's P for the sample set ``pool`` (or its
    first half, quarter, ...)."""
    from .candidates import sdp_quadratic
    from .levels import screen_quadratic

    # the pool's first points are the tube's, the later ones counterexamples of earlier
    # candidates (possibly where no quadratic V decreases): the latest are dropped, half
    # at a time, until the SDP has a solution to start from
    k = len(pool)
    while True:
        sol = sdp_quadratic(policy, center, A_cl, pool[:k])
        if not isinstance(sol, str) or k <= 1:
            break
        k //= 2
    if isinstance(sol, str):
        return dropped("bound-search", f"no SDP start: {sol}")
    got = shortest_bound_quadratic(policy, center, sol[0], seed=int(rng.integers(2**31)))
    if isinstance(got, str):
        return dropped("bound-search", got)
    P, bound = got
    origin = f"bound-search(sampled bound {bound:.3g} s)"
    scr = screen_quadratic(policy, P, center, origin, rng, samples)
    if scr.certificate is None:
        return dropped(origin, scr.reason, "screened out: ")
    return check(origin, scr.certificate)
