"""The learner: a compatible parameter vector for the observations so far.

Paper, section "Learner". Every observation (x_j, U_j) with U_j = {u : A_j u <= b_j}
constrains the parameters linearly: pi_theta(x_j) = Phi(x_j) theta, so the
compatibility condition pi_theta(x_j) in U_j is A_j Phi(x_j) theta <= b_j
(Theorem 1) and

    Theta_i = Theta_0 ∩ {theta : A_j Phi(x_j) theta <= b_j, j <= i},   Theta_0 = [-Delta, Delta]^K.

The learner returns the centre of the maximum-volume inscribed ellipsoid of
Theta_i (:mod:`fpl_verify.mve`), and FAILs when no K-ball of radius delta fits in
Theta_i (the Chebyshev radius, an LP). With these two choices the loop stops
after at most :func:`iteration_bound` iterations (Theorem 2).

:class:`Learner` is mutable: :meth:`Learner.add` appends rows in place, and
:meth:`Learner.candidate` is cached until the next :meth:`Learner.add`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog
from threadpoolctl import threadpool_limits

from .errors import EXIT_INCONCLUSIVE, BadInput, FplError, SolverFailure
from .mve import (
    MAX_SYSTEM_ROWS,
    Ellipsoid,
    TooManyRows,
    chebyshev,
    dikin,
    mve_cvxpy,
    mve_native,
)

__all__ = [
    "Candidate",
    "Learner",
    "NoCandidate",
    "iteration_bound",
    "sample_constraints",
]

_METHODS = ("native", "cvxpy", "cvxpy-SCS", "cvxpy-CLARABEL")
# A warm MVE starts its working set from the rows within this fraction of the last
# MVE's half-width along the row's normal (benchmarks/mve.py --replay measures it).
WARM_MARGIN = 0.1
# Ellipsoids that lie inside Theta_i exactly (cvxpy's only to its tolerance).
_INSCRIBED = ("native", "dikin")


@dataclass(frozen=True, eq=False)
class Candidate:
    """The learner's answer for Theta_i.

    theta (K,): the MVE centre; radius: the Chebyshev radius of Theta_i, or a lower
    bound of it that is at least min_radius (the MVE's smallest semi-axis) when the
    learner could skip the Chebyshev LP (see Learner.candidate);
    log_volume: log det E of the MVE (its log volume up to the constant log of
    the unit ball's volume); seconds: time of the LP and the MVE together;
    rows: the constraints added so far (Theta_0's 2K box rows not counted);
    method: the MVE solver that produced theta ("native", or "cvxpy-SCS" also
    when the native solver failed and the reference took over; "dikin" when Theta_i
    has more rows than the MVE's Newton system takes, mve.MAX_SYSTEM_ROWS: then theta
    is the analytic centre and the ellipsoid its Dikin ellipsoid); ellipsoid: the MVE.
    """

    theta: np.ndarray
    radius: float
    log_volume: float
    seconds: float
    rows: int = 0
    method: str = "native"
    ellipsoid: Ellipsoid | None = None

    def __post_init__(self):
        theta = np.array(self.theta, dtype=float)
        theta.setflags(write=False)
        object.__setattr__(self, "theta", theta)


def _inner_radius(ell: Ellipsoid) -> float:
    """The smallest semi-axis of the ellipsoid: a ball of this radius lies in it."""
    return float(np.linalg.svd(ell.shape, compute_uv=False).min())


class NoCandidate(FplError):
    """The learner's FAIL: no K-ball of radius min_radius fits in Theta_i.

    radius: the Chebyshev radius (0 if Theta_i is flat, -inf if it is empty);
    rows: the constraints added so far (Theta_0's box not counted).
    """

    exit_code = EXIT_INCONCLUSIVE

    def __init__(self, radius: float, rows: int, min_radius: float):
        self.radius = radius
        self.rows = rows
        self.min_radius = min_radius
        if radius == -math.inf:
            what = "the parameter polytope is empty"
        else:
            what = f"its largest ball has radius {radius:.3g} < min_radius {min_radius:.3g}"
        super().__init__(f"FAIL: no policy of this form is compatible with {rows} constraints "
                         f"({what}); try a larger basis")


def iteration_bound(K: int, theta_bound: float, min_radius: float) -> float:
    """Theorem 2: K (log Delta - log delta) / (-log(1 - 1/K)) iterations at most.

    For K = 1 (1 - 1/K = 0) the MVE of an interval is the interval, and a cut through
    its centre halves it: log2(Delta / delta) iterations.
    """
    ratio = math.log(theta_bound) - math.log(min_radius)
    if K == 1:
        return ratio / math.log(2.0)
    return K * ratio / -math.log1p(-1.0 / K)


def sample_constraints(A_u, b_u, Phi) -> tuple[np.ndarray, np.ndarray]:
    """Rows in theta of one observation: A_u (r, m), b_u (r,), Phi (m, K) -> (G (r, K), h (r,)).

    pi_theta(x_j) = Phi(x_j) theta (Phi = Basis.block_features(x_j, m)), so
    A_u pi_theta(x_j) <= b_u is G theta <= h with G = A_u Phi, h = b_u.
    """
    A_u = np.atleast_2d(np.asarray(A_u, dtype=float))
    b_u = np.atleast_1d(np.asarray(b_u, dtype=float))
    Phi = np.atleast_2d(np.asarray(Phi, dtype=float))
    if A_u.ndim != 2 or b_u.ndim != 1 or Phi.ndim != 2:
        raise ValueError("expected A_u (r, m), b_u (r,), Phi (m, K)")
    if A_u.shape[0] != b_u.shape[0] or A_u.shape[1] != Phi.shape[0]:
        raise ValueError(
            f"shapes do not match: A_u {A_u.shape}, b_u {b_u.shape}, Phi {Phi.shape}"
        )
    return A_u @ Phi, b_u.copy()


class Learner:
    """Theta_i as a growing list of rows G theta <= h, and its MVE centre (mutable).

    K: number of parameters (for m inputs and a basis of size k, K = m k with
    theta ordered as Policy.theta.ravel()); theta_bound: Delta; min_radius: delta;
    method: "native" (falls back to cvxpy/SCS if the native solver fails),
    "cvxpy" (= "cvxpy-SCS") or "cvxpy-CLARABEL".
    """

    def __init__(self, K: int, *, theta_bound: float, min_radius: float, method: str = "native"):
        if not (isinstance(K, int | np.integer) and K >= 1):
            raise ValueError(f"K must be a positive integer, got {K!r}")
        theta_bound = float(theta_bound)
        min_radius = float(min_radius)
        if not (theta_bound > 0 and math.isfinite(theta_bound)):
            raise BadInput("theta_bound must be positive and finite", path="$.learning.theta_bound")
        if not (0 < min_radius < theta_bound):
            raise BadInput("min_radius must lie in (0, theta_bound)", path="$.learning.min_radius")
        if method not in _METHODS:
            raise ValueError(f"method must be one of {', '.join(_METHODS)}, got {method!r}")
        self.K = int(K)
        self.theta_bound = theta_bound
        self.min_radius = min_radius
        self.method = method
        eye = np.eye(self.K)
        self._G: list[np.ndarray] = [np.vstack([eye, -eye])]  # Theta_0 = [-Delta, Delta]^K
        self._h: list[np.ndarray] = [np.full(2 * self.K, theta_bound)]
        self._labels: list[tuple[object, int, int]] = []
        self._rows = 0
        self._cached: Candidate | None = None
        # the last MVE and the number of rows (box included) it was computed for: the
        # next MVE starts its working set from the rows near it (see _warm_rows)
        self._last: tuple[Ellipsoid, int] | None = None

    # ------------------------------------------------------------ the data

    @property
    def rows(self) -> int:
        """Number of rows added with :meth:`add` (the 2K rows of Theta_0 not counted)."""
        return self._rows

    @property
    def labels(self) -> tuple[tuple[object, int, int], ...]:
        """(label, first row, end row) of every :meth:`add`, rows counted as in :attr:`rows`."""
        return tuple(self._labels)

    def add(self, G, h, label=None) -> int:
        """Append rows G theta <= h: G (r, K) or (K,), h (r,) or scalar. Returns r.

        Raises BadInput if the shapes do not fit or a number is not finite.
        """
        G = np.atleast_2d(np.asarray(G, dtype=float))
        h = np.atleast_1d(np.asarray(h, dtype=float))
        if G.ndim != 2 or G.shape[1] != self.K or h.shape != (G.shape[0],):
            raise BadInput(
                f"learner rows: expected G (r, {self.K}) and h (r,), got {G.shape} and {h.shape}"
            )
        if not (np.all(np.isfinite(G)) and np.all(np.isfinite(h))):
            raise BadInput(f"learner rows{f' ({label})' if label is not None else ''}: "
                           "non-finite number")
        r = G.shape[0]
        if r == 0:
            return 0
        self._G.append(G.copy())
        self._h.append(h.copy())
        self._labels.append((label, self._rows, self._rows + r))
        self._rows += r
        self._cached = None
        return r

    def add_sample(self, A_u, b_u, Phi, label=None) -> int:
        """:meth:`add` the rows of one observation (see :func:`sample_constraints`)."""
        return self.add(*sample_constraints(A_u, b_u, Phi), label=label)

    def constraints(self, *, include_box: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """All rows: (G (n, K), h (n,)), Theta_0's 2K box rows first when include_box."""
        start = 0 if include_box else 1
        if len(self._G) <= start:
            return np.zeros((0, self.K)), np.zeros(0)
        return np.vstack(self._G[start:]), np.concatenate(self._h[start:])

    # ------------------------------------------------------------ the answer

    def candidate(self) -> Candidate:
        """The MVE centre of Theta_i. Raises NoCandidate if no ball of radius
        min_radius fits, SolverFailure if both MVE solvers fail."""
        if self._cached is not None:
            return self._cached
        t0 = time.perf_counter()
        G, h = self.constraints()
        # The LP's answers, an interior point and whether a ball of radius min_radius
        # fits, are had more cheaply after an MVE: a point of the last MVE (inside the
        # last, larger polytope) that meets the new rows strictly, and the new MVE's
        # smallest semi-axis (a ball that fits). The LP runs when either is missing.
        ell = None
        start = self._interior_from_last(G, h)
        if start is not None:
            try:
                ell = self._mve(G, h, start)
            except SolverFailure:
                ell = None
        radius = _inner_radius(ell) if ell is not None and ell.method in _INSCRIBED else 0.0
        if not radius >= self.min_radius:
            center, radius = chebyshev(G, h)
            if center is None or not radius >= self.min_radius:
                raise NoCandidate(radius, self._rows, self.min_radius)
            if ell is None:
                ell = self._mve(G, h, center)
        if ell.method in _INSCRIBED:
            self._last = (ell, G.shape[0])
        theta = ell.center
        # The centre lies inside the ellipsoid, which lies inside Theta_i: check it.
        norms = np.linalg.norm(G, axis=1)
        live = norms > 0  # zero rows (0 <= h_i) were checked by the LP
        slack = (h[live] - G[live] @ theta) / norms[live]
        if not np.all(slack > 0):
            raise SolverFailure(
                f"learner: the MVE centre violates a row by {-float(slack.min()):.3g}"
            )
        self._cached = Candidate(
            theta=theta,
            radius=float(radius),
            log_volume=float(ell.log_det),
            seconds=time.perf_counter() - t0,
            rows=self._rows,
            method=ell.method,
            ellipsoid=ell,
        )
        return self._cached

    def _interior_from_last(self, G, h) -> np.ndarray | None:
        """A point strictly inside Theta_i from the last MVE {c + E s : ||s|| <= 1}, or None.

        Theta_i is the last polytope cut by the rows added since, and the open ellipsoid
        lies in the last polytope's interior, so c + E s with ||s|| < 1 meeting every new
        row strictly is interior. A small LP in s: the largest t with (E g).s + t ||E g||
        <= h - g.c for the new rows and |s_k| + t <= 1/sqrt(K) (a cube in the unit ball).
        """
        if self._last is None:
            return None
        ell, n_old = self._last
        Gn, hn = G[n_old:], h[n_old:]
        if len(Gn) == 0:
            return np.array(ell.center)
        EG = Gn @ ell.shape
        norms = np.linalg.norm(EG, axis=1)
        K = self.K
        eye = np.eye(K)
        A_ub = np.vstack([np.hstack([EG, norms[:, None]]),
                          np.hstack([eye, np.ones((K, 1))]), np.hstack([-eye, np.ones((K, 1))])])
        b_ub = np.concatenate([hn - Gn @ ell.center, np.full(2 * K, 1.0 / math.sqrt(K))])
        cost = np.zeros(K + 1)
        cost[-1] = -1.0
        res = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * K + [(0, None)],
                      method="highs")
        if res.status != 0 or res.x is None or not res.x[-1] > 0:
            return None
        x = ell.center + ell.shape @ res.x[:K]
        return x if np.all(h - G @ x > 0) else None  # checked, not assumed

    def _warm_rows(self, G, h) -> np.ndarray | None:
        """The rows to start the MVE's working set with: those the last MVE (of a larger
        polytope: rows are only added) comes within WARM_MARGIN of its own size of, and
        every row added since. None before the first MVE."""
        if self._last is None:
            return None
        ell, n_old = self._last
        old = slice(0, n_old)
        with threadpool_limits(limits=1, user_api="blas"):  # 3-30x faster here than two
            hw = ell.half_widths(G[old])
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = (h[old] - G[old] @ ell.center - hw) / hw
        near = np.flatnonzero(~(rel > WARM_MARGIN))  # nan (zero rows) kept too
        return np.concatenate([near, np.arange(n_old, G.shape[0])])

    def _mve(self, G, h, center) -> Ellipsoid:
        box = np.arange(2 * self.K)
        if self.method == "native":
            # The working-set scheme (warm: from the rows near the last MVE), then cold,
            # then all rows, then without the start point and at a looser tolerance: each
            # retry costs a fraction of a second, cvxpy minutes.
            warm = self._warm_rows(G, h)
            attempts = ([dict(x0=center, keep=box, start_rows=warm)] if warm is not None
                        else []) + [
                        dict(x0=center, keep=box),
                        dict(x0=center, full_rows=G.shape[0]),
                        dict(full_rows=G.shape[0]),
                        dict(full_rows=G.shape[0], tol=1e-8)]
            native_error: SolverFailure | None = None
            for kw in attempts:
                try:
                    return mve_native(G, h, **kw)
                except TooManyRows as exc:
                    # the later starts grow their working sets by the same rule, from
                    # fewer rows: they would pay as much to end the same way
                    native_error = exc
                    break
                except SolverFailure as exc:
                    native_error = exc
            if G.shape[0] > MAX_SYSTEM_ROWS:
                # Too many rows for the MVE's Newton system (and for cvxpy's cone
                # program, m K^2 nonzeros): the analytic centre's Dikin ellipsoid.
                return dikin(G, h, x0=center)
            try:
                return mve_cvxpy(G, h, solver="SCS")
            except SolverFailure as exc:
                raise SolverFailure(
                    f"learner: native MVE failed ({native_error}); so did cvxpy ({exc})"
                ) from None
        solver = "SCS" if self.method == "cvxpy" else self.method.split("-", 1)[1]
        return mve_cvxpy(G, h, solver=solver)

    def __repr__(self) -> str:
        return (f"Learner(K={self.K}, rows={self._rows}, theta_bound={self.theta_bound:g}, "
                f"min_radius={self.min_radius:g}, method={self.method!r})")
