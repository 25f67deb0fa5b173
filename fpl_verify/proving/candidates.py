"""Candidate quadratic V: the Lyapunov equation of the closed loop's linearisation, the
counterexample-guided SDP, the fastest-decrease SDP; and the levels of a V the user gives."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import sympy as sp

from ..basis import Policy
from ..certificate import Certificate
from ..errors import BadInput
from .analysis import closed_loop_rhs
from .levels import (
    GOAL_SHRINK,
    START_MARGIN,
    _fmt,
    fastest_margin,
    outward_box,
    quadratic_levels,
    round_sig,
    sample_annulus_quadratic,
    screen_quadratic,
    tidy_matrix,
    tidy_vector,
)

DOMAIN_SHRINK = 0.97  # the SDP keeps {V <= 1} inside this fraction of X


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
    """The P of the counterexample-guided SDP (see :mod:`fpl_verify.proving.search`) for
    the sample set ``points`` (k, n): (P, t) with t the decrease rate achieved, or a
    reason."""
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
            from ..mve import solve_quietly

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


# --- user-supplied V ------------------------------------------------------------------------


def user_certificate(policy: Policy, V: sp.Expr | str, *, rng: np.random.Generator,
                     samples: int = 20000) -> Certificate | str:
    """Levels, box and eps for a V the user gives (text in the file grammar or sympy)."""
    from scipy.optimize import minimize

    from ..expr import parse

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
                # P and the centre kept: interval backends then ask the decrease over
                # the level shell (certificate._shell re-derives P from V, exactly)
                return Certificate(tuple(xs), V, c.box, c.c_in, c.c_out, c.eps, P=P,
                                   center=tuple(float(v) for v in center), origin="user",
                                   rate=c.rate)
        except np.linalg.LinAlgError:
            pass
    from ..certificate import _lambdified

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
    from ..certificate import _lambdified

    xs = policy.problem.states
    grads = [_lambdified(sp.diff(V, x), xs) for x in xs]
    f = closed_loop_rhs(policy)

    def fn(X):
        X = np.atleast_2d(X)
        F = f(X)
        return sum(g(X) * F[:, i] for i, g in enumerate(grads))

    return fn
