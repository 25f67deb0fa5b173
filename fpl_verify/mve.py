"""Maximum-volume inscribed ellipsoid (MVE) and Chebyshev ball of a polytope.

The learner (paper, section "Learner", Theorem 2) returns the centre of the MVE
of Theta_i = {theta : A theta <= b}. The MVE problem (Vandenberghe, Boyd, Wu
1998; Zhang and Gao 2003) is

    max  log det E   s.t.  ||E a_i|| + a_i' c <= b_i,   E symmetric positive definite,

and the ellipsoid is {c + E s : ||s|| <= 1}.

Two implementations, cross-checked in the tests and in ``benchmarks/mve.py``:

* :func:`mve_native`: a primal-dual interior-point method on the optimality
  conditions in the form of Zhang and Gao, derived below, written for this project;
* :func:`mve_cvxpy`: the reference, cvxpy's ``log_det`` cone (SCS by default).

Optimality conditions used by the native solver. With multipliers u_i >= 0 the
stationarity in E gives E^{-1} = sum_i u_i (E a_i a_i' + a_i a_i' E) / (2 ||E a_i||);
writing u_i = y_i ||E a_i|| it is solved by E^2 = H(y) = (A' Y A)^{-1}. Then with
h_i(y) = sqrt(a_i' H a_i) = ||E a_i||, slack s = b - A c and z >= 0 the conditions are

    (1)  A' (y o h) = 0          stationarity in c
    (2)  s - h - z = 0           the ellipsoid lies inside every half-space
    (3)  y o z = mu -> 0         complementarity (perturbed)

and the duality gap in log det is sum_i y_i h_i z_i (the Lagrangian is minimised
over E exactly by E = H^{1/2}; sum_i y_i h_i^2 = trace(H A'YA) = K). Newton's
method on (1)-(3), using dh = -(1/2) diag(1/h) (Q o Q) dy with Q = A H A', and
eliminating dz and dy, leaves an m x m symmetric positive definite system
G = Y (Q o Q) Y + 2 diag(y h z) and a K x K system for dc. A Mehrotra
predictor-corrector chooses mu. The iteration is affine invariant, and the code
works in the coordinates d = R dc where A'YA = R'R (W = A R^{-1}, W'YW = I), so a
flat or elongated polytope does not make the K x K system ill conditioned.

Pre-processing (both solvers): every row is scaled to unit norm (a positive
scaling of a row changes nothing), rows of zero norm are dropped (or the
polytope is empty if such a row has b_i < 0), and rows with the same normal are
merged into the tightest one.

Many rows: the m x m system costs m^3/3 per iteration, so when there are many
more rows than the ellipsoid can touch, :func:`mve_native` solves on a working
set (the rows nearest the start point) and adds the rows that the working-set
MVE violates until it is inscribed in the whole polytope. The MVE of a
relaxation that is inscribed in the polytope is the polytope's MVE, so this is
exact, not a heuristic.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from scipy.optimize import linprog
from threadpoolctl import threadpool_limits

from .errors import SolverFailure

# Fraction of the distance to the boundary of y, z, s > 0 taken by a step.
_TAU = 0.99
# First working set: the 5K rows nearest the start point (the MVE of the random
# polytopes in benchmarks/mve.py touched 2.7K-4.5K rows).
_WS_FACTOR = 5.0
# A row of the working set whose margin to the working set's MVE exceeds this fraction
# of the ellipsoid's half-width along it leaves the working set (once).
_DROP = 0.25
# Stop when the merit max(gap / K, residual) has not halved for this many iterations.
_STALL = 25
# The largest working set whose m x m Newton system is solved: 4,000 rows are 128 MB per
# matrix and about a second per Cholesky. Measured on Table I's 4 cars affine row (seed 1,
# after Theta was rebuilt at relaxation level 2): a working set of 18,122 rows held
# 10.5 GB and took minutes per iteration. A working set that would pass it raises
# SolverFailure; the learner then takes the Dikin ellipsoid at the analytic centre.
MAX_SYSTEM_ROWS = 4000


class TooManyRows(SolverFailure):
    """The MVE's working set would pass MAX_SYSTEM_ROWS."""


__all__ = [
    "Ellipsoid",
    "TooManyRows",
    "MAX_SYSTEM_ROWS",
    "chebyshev",
    "dikin",
    "mve_cvxpy",
    "mve_native",
    "normalise_rows",
]


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """The ellipsoid {center + shape @ s : ||s|| <= 1}.

    center (K,); shape E (K, K) symmetric positive definite; log_det = log det E
    (the log volume up to the constant log of the unit ball's volume);
    iterations: interior-point iterations (summed over working-set rounds);
    method: "native" or "cvxpy-<SOLVER>"; gap (native only, nan for cvxpy): the
    duality gap sum_i y_i h_i z_i, a bound on (optimal log det - log_det) up to the
    dual residual (<= tol); seconds: wall time of the call; rows_used: rows in the
    final working set (native) or all rows after normalisation (cvxpy).
    """

    center: np.ndarray
    shape: np.ndarray
    log_det: float
    iterations: int
    method: str
    gap: float = float("nan")
    seconds: float = 0.0
    rows_used: int = 0

    def __post_init__(self):
        for name in ("center", "shape"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def E(self) -> np.ndarray:
        return self.shape

    def half_widths(self, A: np.ndarray) -> np.ndarray:
        """||E a_i|| for rows A (m, K) -> (m,): the support function minus a_i' c."""
        return np.linalg.norm(np.asarray(A, float) @ self.shape, axis=1)

    def margins(self, A: np.ndarray, b: np.ndarray) -> np.ndarray:
        """b_i - a_i' c - ||E a_i|| (m,); all >= 0 iff the ellipsoid lies in {A x <= b}."""
        A = np.asarray(A, float)
        return np.asarray(b, float) - A @ self.center - self.half_widths(A)

    def contains(self, X: np.ndarray, tol: float = 1e-12) -> np.ndarray:
        """Whether points X (B, K) lie in the ellipsoid -> (B,) bool."""
        X = np.atleast_2d(np.asarray(X, float))
        S = np.linalg.solve(self.shape, (X - self.center).T).T
        return np.einsum("ij,ij->i", S, S) <= (1 + tol) ** 2


# ---------------------------------------------------------------- pre-processing


def _check_system(A, b) -> tuple[np.ndarray, np.ndarray]:
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    if A.ndim != 2 or b.ndim != 1 or A.shape[0] != b.shape[0]:
        raise ValueError(f"expected A (m, K) and b (m,), got {A.shape} and {b.shape}")
    if A.shape[1] < 1:
        raise ValueError("the polytope needs at least one dimension")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        raise ValueError("A and b must be finite")
    return A, b


def normalise_rows(A, b, *, dedupe: bool = True, decimals: int = 12):
    """Unit-norm rows of {A x <= b}: A (m, K), b (m,) -> (An (p, K), bn (p,), index (p,), feasible).

    index[k] is the original row of An[k]. Zero rows are dropped; feasible is False
    when one of them has b_i < 0 (0 <= b_i fails: the polytope is empty).
    With ``dedupe`` rows whose unit normals agree to ``decimals`` digits are merged
    into the one with the smallest b (order of first occurrence kept).
    """
    A, b = _check_system(A, b)
    norms = np.linalg.norm(A, axis=1)
    zero = norms <= np.finfo(float).tiny
    feasible = bool(np.all(b[zero] >= 0))
    index = np.flatnonzero(~zero)
    An = A[index] / norms[index, None]
    bn = b[index] / norms[index]
    if dedupe and len(index) > 1:
        keys = np.round(An, decimals) + 0.0  # + 0.0 turns -0.0 into 0.0
        _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.ravel()
        bmin = np.full(len(first), np.inf)
        np.minimum.at(bmin, inverse, bn)
        order = np.argsort(first, kind="stable")
        rep = first[order]
        An, bn, index = An[rep], bmin[order], index[rep]
    return An, bn, index, feasible


# ---------------------------------------------------------------- Chebyshev ball


def chebyshev(A, b) -> tuple[np.ndarray | None, float]:
    """The largest ball in {x : A x <= b}: A (m, K), b (m,) -> (center (K,) | None, radius).

    An LP solved with scipy's HiGHS: max r s.t. a_i' x + r ||a_i|| <= b_i, r >= 0.
    Returns (None, 0.0) when the polytope has no interior (r = 0), (None, -inf)
    when it is empty and (None, inf) when it holds arbitrarily large balls.
    Raises SolverFailure if HiGHS gives no answer.
    """
    An, bn, _, feasible = normalise_rows(A, b)
    K = np.asarray(A).shape[1]
    if not feasible:
        return None, -math.inf
    if An.shape[0] == 0:
        return None, math.inf
    cost = np.zeros(K + 1)
    cost[-1] = -1.0
    A_ub = np.hstack([An, np.ones((An.shape[0], 1))])
    bounds = [(None, None)] * K + [(0, None)]
    res = linprog(cost, A_ub=A_ub, b_ub=bn, bounds=bounds, method="highs")
    if res.status == 4 or (res.status != 0 and res.status not in (2, 3)):
        # HiGHS gave up (seen: status 15, "model_status is Unknown" on a nearly empty
        # 3-car polytope): try its dual simplex and its interior-point method.
        for method in ("highs-ds", "highs-ipm"):
            res = linprog(cost, A_ub=A_ub, b_ub=bn, bounds=bounds, method=method)
            if res.status in (0, 2, 3):
                break
        else:
            if "primal_status is Infeasible" in str(res.message):
                return None, -math.inf  # every method finds no feasible point
    if res.status == 2:
        return None, -math.inf
    if res.status == 3:
        return None, math.inf
    if res.status != 0 or res.x is None:
        raise SolverFailure(f"Chebyshev LP failed: {res.message}")
    r = float(res.x[-1])
    if not r > 0:
        return None, 0.0
    return np.array(res.x[:K]), r


# ---------------------------------------------------------------- native MVE


def _factor(As: np.ndarray, y: np.ndarray):
    """R upper triangular with R'R = As' Y As (via QR), W = As R^{-1}, h_i = ||W_i||."""
    R = np.linalg.qr(np.sqrt(y)[:, None] * As, mode="r")
    d = np.diag(R)
    if not np.all(np.abs(d) > 0) or not np.all(np.isfinite(R)):
        raise SolverFailure("MVE: the rows do not bound the polytope (A'YA is singular)")
    R = R * np.sign(d)[:, None]  # positive diagonal
    W = sla.solve_triangular(R, As.T, trans="T", lower=False).T
    h = np.sqrt(np.einsum("ij,ij->i", W, W))
    return R, W, h


def _cho(G: np.ndarray):
    """Cholesky of the SPD m x m system, regularising the diagonal if it breaks down."""
    reg = 0.0
    scale = float(np.max(np.diag(G))) or 1.0
    for _ in range(8):
        try:
            if reg:
                G = G + reg * np.eye(G.shape[0])
            return sla.cho_factor(G, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            reg = max(reg * 100, 1e-14 * scale)
    raise SolverFailure("MVE: the Newton system is singular")


def _step_to_boundary(v: np.ndarray, dv: np.ndarray) -> float:
    """Largest alpha with v + alpha dv >= 0 (inf if none limits it); v > 0."""
    neg = dv < 0
    if not np.any(neg):
        return math.inf
    return float(np.min(-v[neg] / dv[neg]))


@dataclass(frozen=True)
class _IPMResult:
    x: np.ndarray  # centre (K,)
    R: np.ndarray  # (K, K), E^2 = (R'R)^{-1}
    y: np.ndarray  # (m,) multipliers (u = y h)
    h: np.ndarray  # (m,)
    log_det: float
    gap: float
    residual: float
    iterations: int
    converged: bool


def _ipm(A: np.ndarray, b: np.ndarray, x0: np.ndarray, tol: float, max_iter: int) -> _IPMResult:
    """Primal-dual interior-point MVE of {A x <= b} from the strictly interior x0."""
    m, K = A.shape
    s0 = b - A @ x0
    if not np.all(s0 > 0):
        raise SolverFailure("MVE: the start point is not strictly inside the polytope")
    # Rows rescaled so that x0 has unit slack everywhere; x is the offset from x0.
    As = A / s0[:, None]
    x = np.zeros(K)
    s = np.ones(m)
    y = np.ones(m)
    R, W, h = _factor(As, y)
    # Start inside: y <- y / t^2 scales the ellipsoid by t, so that max h_i = 1/2.
    t = 0.5 / float(np.max(h))
    y = y / (t * t)
    R, W, h = R / t, W * t, h * t
    z = s - h
    best = None
    it = last_gain = 0
    for it in range(1, max_iter + 1):
        u = y * h
        r_d = W.T @ u  # R^{-T} A'(y h): condition (1) in the d = R dc coordinates
        r_p = s - h - z  # condition (2)
        gap = float(y @ (h * z))
        # The dual residual relative to the size of its terms: its floor is rounding.
        rd_scale = max(1.0, float(np.linalg.norm(np.abs(W).T @ u)))
        res = max(float(np.max(np.abs(r_p))), float(np.linalg.norm(r_d)) / rd_scale)
        log_det = -float(np.sum(np.log(np.diag(R))))
        merit = max(gap / K, res)
        if best is None or merit < best[0]:
            if best is None or merit < 0.5 * best[0]:
                last_gain = it
            best = (merit, gap, res, x.copy(), R.copy(), y.copy(), h.copy(), log_det)
        if gap <= tol * K and res <= tol:
            return _IPMResult(x0 + x, R, y / s0**2, h, log_det, gap, res, it - 1, True)
        if it - last_gain > _STALL:
            break
        mu = float(y @ z) / m

        # Newton system: G w = 2 y h (W d - r23), W'P W d = -r_d + (P'W)' r23, w = dy / y.
        Q = W @ W.T
        G = Q * Q
        G *= y[:, None]
        G *= y[None, :]
        G[np.diag_indices(m)] += 2.0 * y * h * z
        cho = _cho(G)
        T = sla.cho_solve(cho, ((h + z) * y)[:, None] * W, check_finite=False)
        PW = (2.0 * y * h)[:, None] * T - y[:, None] * W  # P' W (m, K)
        Mk = PW.T @ W
        try:
            lu = sla.lu_factor(Mk, check_finite=False)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise SolverFailure(f"MVE: singular reduced system ({exc})") from None

        def direction(r3, r_p=r_p, r_d=r_d, cho=cho, lu=lu, PW=PW, W=W, y=y, h=h, z=z):
            r23 = r_p - r3 / y
            d = sla.lu_solve(lu, -r_d + PW.T @ r23, check_finite=False)
            Wd = W @ d  # = As dc
            w = sla.cho_solve(cho, 2.0 * y * h * (Wd - r23), check_finite=False)
            dz = r3 / y - z * w
            return d, Wd, w, dz

        def max_step(Wd, w, dz, s=s, z=z):
            return min(
                _step_to_boundary(np.ones(m), w),  # y (1 + alpha w) > 0
                _step_to_boundary(z, dz),
                _step_to_boundary(s, -Wd),
            )

        # Mehrotra predictor-corrector for the centring parameter.
        d, Wd, w, dz = direction(-y * z)
        a_aff = min(1.0, max_step(Wd, w, dz))
        mu_aff = float((y * (1 + a_aff * w)) @ (z + a_aff * dz)) / m
        sigma = min(1.0, (mu_aff / mu) ** 3) if mu > 0 else 0.0
        r3 = sigma * mu - y * z - (y * w) * dz
        d, Wd, w, dz = direction(r3)
        alpha = min(1.0, _TAU * max_step(Wd, w, dz))
        if not (alpha > 0 and math.isfinite(alpha) and np.all(np.isfinite(d))):
            break  # (an unbounded polytope: the direction is not finite)

        x = x + alpha * sla.solve_triangular(R, d, lower=False)
        s = 1.0 - As @ x
        y = y * (1.0 + alpha * w)
        z = z + alpha * dz
        if not (np.all(y > 0) and np.all(z > 0) and np.all(s > 0)):
            break
        try:
            R, W, h = _factor(As, y)
        except SolverFailure:
            break
    _, gap, res, x, R, y, h, log_det = best
    return _IPMResult(x0 + x, R, y / s0**2, h, log_det, gap, res, it, False)


def _shape(R: np.ndarray) -> np.ndarray:
    """E = (R'R)^{-1/2}, symmetric, from the SVD of R^{-1} = U S V' (E = U S U')."""
    Rinv = sla.solve_triangular(R, np.eye(R.shape[0]), lower=False)
    U, S, _ = np.linalg.svd(Rinv)
    E = (U * S) @ U.T
    return 0.5 * (E + E.T)


def analytic_centre(A, b, x0, *, max_iter: int = 100, tol: float = 1e-8) -> np.ndarray:
    """Minimiser of -sum log(b - A x) by damped Newton from the strictly interior x0 (K,).

    A start point for the MVE that is central even in a flat polytope (the Chebyshev
    centre of a thin slab can sit near one end of it). Returns the last iterate if the
    Newton decrement has not reached tol after max_iter steps.
    """
    x = np.asarray(x0, float).copy()
    s = b - A @ x
    if not np.all(s > 0):
        raise SolverFailure("analytic centre: the start point is not strictly inside")
    phi = -float(np.sum(np.log(s)))
    for _ in range(max_iter):
        As = A / s[:, None]
        g = As.sum(axis=0)
        # Newton step dx = -(As'As)^{-1} g with As'As = R'R from the R of a QR of As
        # (stable when flat; faster than numpy's SVD-based lstsq).
        R = np.linalg.qr(As, mode="r")
        dx = -sla.solve_triangular(R, sla.solve_triangular(R, g, trans="T"))
        lam2 = float(-g @ dx)  # Newton decrement squared
        if lam2 <= tol:
            break
        Adx = A @ dx
        t = 1.0
        while True:
            s_new = s - t * Adx
            if np.all(s_new > 0):
                phi_new = -float(np.sum(np.log(s_new)))
                if phi_new <= phi - 0.25 * t * lam2:
                    break
            t *= 0.5
            if t < 1e-12:
                return x
        x = x + t * dx
        s, phi = s_new, phi_new
    return x


def _bounded_rows(A, b, who: str):
    """The normalised rows (An, bn, index) of a polytope that can bound a K-ellipsoid."""
    A, b = _check_system(A, b)
    An, bn, index, feasible = normalise_rows(A, b)
    if not feasible or An.shape[0] <= A.shape[1]:
        raise SolverFailure(f"{who}: the polytope is empty or unbounded")
    return An, bn, index


def dikin(A, b, *, x0=None) -> Ellipsoid:
    """The Dikin ellipsoid at the analytic centre c of {x : A x <= b}, with s = b - A c:
    {x : sum_i (a_i'(x - c) / s_i)^2 <= 1}.

    Inscribed: every term of the sum is at most 1, so |a_i'(x - c)| <= s_i (its half-width
    along row i is s_i times the row's leverage, at most 1); it is then scaled until it
    touches the nearest row, less 1e-12 (inside exactly, as the native MVE). The analytic
    centre is the centre of the analytic-centre cutting-plane method (Goffin and Vial), the
    learner's centre when the MVE's m x m Newton system would pass MAX_SYSTEM_ROWS: its
    Newton steps are QRs of (m, K). method "dikin"; gap nan (no bound on the MVE's log det).
    """
    t0 = time.perf_counter()
    An, bn, _ = _bounded_rows(A, b, "Dikin ellipsoid")
    K = An.shape[1]
    c = analytic_centre(An, bn, _start(An, bn, x0))
    s = bn - An @ c
    if not np.all(s > 0):
        raise SolverFailure("Dikin ellipsoid: the analytic centre left the polytope")
    R = np.linalg.qr(An / s[:, None], mode="r")
    d = np.abs(np.diag(R))
    if not np.all(d > 0) or not np.all(np.isfinite(R)):
        raise SolverFailure("Dikin ellipsoid: the rows do not bound the polytope")
    E = _shape(R)
    hw = np.linalg.norm(An @ E, axis=1)
    f = float(np.min(s / hw)) * (1.0 - 1e-12)
    return Ellipsoid(center=c, shape=E * f, log_det=-float(np.sum(np.log(d))) + K * math.log(f),
                     iterations=0, method="dikin", seconds=time.perf_counter() - t0,
                     rows_used=An.shape[0])


def _start(An, bn, x0):
    if x0 is not None:
        x0 = np.asarray(x0, float).reshape(-1)
        if x0.shape == (An.shape[1],) and np.all(np.isfinite(x0)) and np.all(bn - An @ x0 > 0):
            return x0
    c, r = chebyshev(An, bn)
    if c is None or not r > 0:
        raise SolverFailure(f"MVE: the polytope has no interior (Chebyshev radius {r})")
    if not np.all(bn - An @ c > 0):
        raise SolverFailure("MVE: the Chebyshev centre is not strictly inside the polytope")
    return c


def mve_native(
    A,
    b,
    *,
    tol: float = 1e-10,
    max_iter: int = 200,
    x0=None,
    keep=None,
    full_rows: int | None = None,
    threads: int | None = 1,
    start_rows=None,
) -> Ellipsoid:
    """The MVE of {x : A x <= b} (bounded, with interior): A (m, K), b (m,) -> Ellipsoid.

    tol: bound on the duality gap in log det per dimension and on the residuals.
    x0 (K,): a strictly interior point (e.g. the Chebyshev centre, which is computed
    by an LP when x0 is None or not strictly inside); the solver starts from the
    analytic centre, found by Newton's method from x0. keep: indices of rows (of A)
    always in the working set (e.g. the box Theta_0, which keeps it bounded).
    full_rows: solve on all rows when there are at most this many (default
    max(600, 6K)); above it the exact working-set scheme of the module docstring.
    start_rows: indices of rows (of A) to start the working set with instead of the
    rows nearest the start point (a warm start: e.g. the rows the previous, larger
    polytope's MVE touched and the rows added since); the answer is the same, since
    the working set still grows until its MVE is inscribed in the whole polytope.
    threads: BLAS threads while solving (None: leave the setting alone). One thread
    is the default because it was 3-8x faster than two on the 2-core machine here
    (see benchmarks/mve.py --threads).
    Deterministic. Raises SolverFailure (no interior, unbounded, no convergence).
    """
    if threads is None:
        return _mve_native(A, b, tol, max_iter, x0, keep, full_rows, start_rows)
    with threadpool_limits(limits=threads, user_api="blas"):
        return _mve_native(A, b, tol, max_iter, x0, keep, full_rows, start_rows)


def _positions(m_orig: int, index: np.ndarray, rows) -> np.ndarray:
    """Positions among the normalised rows of the original rows ``rows`` (dropped or
    merged rows left out)."""
    pos = np.full(m_orig, -1)
    pos[index] = np.arange(len(index))
    out = pos[np.asarray(rows, int)]
    return out[out >= 0]


def _mve_native(A, b, tol, max_iter, x0, keep, full_rows, start_rows=None) -> Ellipsoid:
    t0 = time.perf_counter()
    A, b = _check_system(A, b)
    K = A.shape[1]
    An, bn, index, feasible = normalise_rows(A, b)
    if not feasible or An.shape[0] <= K:
        raise SolverFailure("MVE: the polytope is empty or unbounded")
    m = An.shape[0]
    forced = np.zeros(m, bool)
    if keep is not None:  # rows dropped or merged into an earlier one: not forced
        forced[_positions(A.shape[0], index, keep)] = True
    first = None if start_rows is None else _positions(A.shape[0], index, start_rows)
    if full_rows is None:
        full_rows = max(600, 6 * K)
    interior = _start(An, bn, x0)
    # The analytic centre is a well-centred start even in a flat polytope, where the
    # Chebyshev centre may sit at one end (the IPM then needs many more iterations).
    # If the solver fails from there, it tries once more from the interior point itself.
    failure = None
    for start in (analytic_centre(An, bn, interior), interior):
        try:
            out, E, work, iterations = _solve(An, bn, start, forced, full_rows, tol, max_iter,
                                              first)
            break
        except SolverFailure as exc:
            failure = failure or exc
    else:
        raise failure
    hw = np.linalg.norm(An @ E, axis=1)
    sl = bn - An @ out.x
    if not np.all(sl > 0):
        raise SolverFailure("MVE: the centre left the polytope")
    # Shrink by a factor 1 - O(tol) if needed, so that the ellipsoid is inscribed exactly.
    f = min(1.0, float(np.min(sl / hw)))
    return Ellipsoid(
        center=out.x,
        shape=E * f,
        log_det=out.log_det + K * math.log(f),
        iterations=iterations,
        method="native",
        gap=out.gap - K * math.log(f),
        seconds=time.perf_counter() - t0,
        rows_used=len(work),
    )


def _solve(An, bn, start, forced, full_rows, tol, max_iter, first=None):
    """The working-set loop (module docstring) from the strictly interior start;
    ``first``: the rows of the first working set (with the forced ones), if given."""
    m, K = An.shape
    if m <= full_rows:
        work = np.arange(m)
    elif first is not None:
        chosen = forced.copy()
        chosen[first] = True
        work = np.flatnonzero(chosen)
    else:
        n0 = min(m, max(int(_WS_FACTOR * K), full_rows // 2))
        # Rank rows by how close they come in the metric of the Dikin ellipsoid at the
        # start point, {x : sum_i (a_i'(x - x0) / s_i)^2 <= 1} (affine invariant).
        _, _, hd = _factor(An / (bn - An @ start)[:, None], np.ones(m))
        order = np.argsort(-hd, kind="stable")
        chosen = forced.copy()
        chosen[order[: max(0, n0 - int(forced.sum()))]] = True
        work = np.flatnonzero(chosen)
    iterations = 0
    sticky = forced.copy()  # rows never dropped again: forced, or dropped once and re-added
    was_dropped = np.zeros(m, bool)
    for _round in range(50):
        if len(work) > MAX_SYSTEM_ROWS:
            raise TooManyRows(f"MVE: a working set of {len(work)} rows, more than the "
                              f"{MAX_SYSTEM_ROWS} of the largest Newton system solved")
        out = _ipm(An[work], bn[work], start, tol, max_iter)
        iterations += out.iterations
        if not out.converged and not (out.gap <= 1e-6 * K and out.residual <= 1e-6):
            raise SolverFailure(
                f"MVE: no convergence in {out.iterations} iterations "
                f"(gap {out.gap:.2e}, residual {out.residual:.2e}, {len(work)} rows)"
            )
        E = _shape(out.R)
        if len(work) == m:
            return out, E, work, iterations
        hw = np.linalg.norm(An @ E, axis=1)
        excess = (hw - (bn - An @ out.x)) / hw  # > 0: the ellipsoid crosses row i
        in_work = np.zeros(m, bool)
        in_work[work] = True
        bad = np.flatnonzero((excess > tol) & ~in_work)
        if len(bad) == 0:
            return out, E, work, iterations
        # The most violated rows first, at most max(K / 2, |work| / 4) per round; rows of
        # the working set the ellipsoid stays far from (margin over _DROP of its
        # half-width) leave it, once: a row that comes back stays.
        bad = bad[np.argsort(-excess[bad], kind="stable")][: max(K // 2, len(work) // 4)]
        sticky[bad[was_dropped[bad]]] = True
        far = in_work & ~sticky & (excess < -_DROP)
        was_dropped |= far
        in_work &= ~far
        in_work[bad] = True
        work = np.flatnonzero(in_work)
    raise SolverFailure("MVE: the working set did not settle")


# ---------------------------------------------------------------- cvxpy reference

# cvxpy's UserWarnings that only repeat the status (optimal_inaccurate,
# infeasible_or_unbounded), as regular expressions matched at the message's start
STATUS_WARNINGS = ("Solution may be inaccurate", r"\s*The problem is either infeasible or "
                   "unbounded")


def solve_quietly(prob, **options) -> None:
    """``prob.solve(**options)`` without the UserWarnings of STATUS_WARNINGS on stderr:
    the status says the same, and every caller reads it (an SDP's V is only a
    candidate: the backend proves it or not). Every other warning passes."""
    import warnings

    with warnings.catch_warnings():
        for message in STATUS_WARNINGS:
            warnings.filterwarnings("ignore", message=message, category=UserWarning)
        prob.solve(**options)


def mve_cvxpy(A, b, *, solver: str = "SCS", eps: float = 1e-9, max_iters: int = 200_000,
              verbose: bool = False) -> Ellipsoid:
    """Reference MVE with cvxpy's log_det cone: A (m, K), b (m,) -> Ellipsoid.

    The rows are normalised and the problem is put in the coordinates v of the
    Dikin ellipsoid at the analytic centre x_a, x = x_a + L v with
    L = (A' S^-2 A)^{-1/2} (an affine change of coordinates only: the MVE is affine
    equivariant; it keeps the first-order SCS accurate on flat polytopes).
    eps: SCS eps_abs/eps_rel, or the Clarabel tolerances. Raises SolverFailure if
    the solver gives no optimum.
    """
    import cvxpy as cp

    t0 = time.perf_counter()
    An, bn, _ = _bounded_rows(A, b, "MVE")
    K = An.shape[1]
    xa = analytic_centre(An, bn, _start(An, bn, None))
    sa = bn - An @ xa
    R = np.linalg.qr(An / sa[:, None], mode="r")
    L = sla.solve_triangular(R, np.eye(K), lower=False)  # L L' = (A' S^-2 A)^{-1}
    Av = An @ L
    nv = np.linalg.norm(Av, axis=1)
    Av, bv = Av / nv[:, None], sa / nv
    B = cp.Variable((K, K), PSD=True)
    d = cp.Variable(K)
    cons = [cp.norm(Av @ B, 2, axis=1) + Av @ d <= bv]
    prob = cp.Problem(cp.Maximize(cp.log_det(B)), cons)
    name = solver.upper()
    opts: dict = {}
    if name == "SCS":
        opts = {"eps_abs": eps, "eps_rel": eps, "max_iters": max_iters}
    elif name == "CLARABEL":
        opts = {"tol_gap_abs": eps, "tol_gap_rel": eps, "tol_feas": eps}
    try:
        solve_quietly(prob, solver=name, verbose=verbose, **opts)
    except cp.error.SolverError as exc:
        raise SolverFailure(f"MVE: cvxpy/{name} failed: {exc}") from None
    if prob.status not in ("optimal", "optimal_inaccurate") or B.value is None:
        raise SolverFailure(f"MVE: cvxpy/{name} status {prob.status}")
    Bv = 0.5 * (B.value + B.value.T)
    # Back in x: the ellipsoid {xa + L (d + B s)}; its symmetric shape is (L B^2 L')^{1/2}.
    F = L @ Bv
    U, S, _ = np.linalg.svd(F)
    if not np.all(S > 0):
        raise SolverFailure(f"MVE: cvxpy/{name} returned a singular shape")
    E = (U * S) @ U.T
    stats = prob.solver_stats
    return Ellipsoid(
        center=xa + L @ np.asarray(d.value),
        shape=0.5 * (E + E.T),
        log_det=float(np.sum(np.log(S))),
        iterations=int(getattr(stats, "num_iters", 0) or 0),
        method=f"cvxpy-{name}",
        seconds=time.perf_counter() - t0,
        rows_used=An.shape[0],
    )
