"""The learner: MVE (native against cvxpy and closed forms), Chebyshev ball, FAIL, Theorem 2."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fpl_verify.errors import SolverFailure
from fpl_verify.learner import (
    Candidate,
    Learner,
    NoCandidate,
    iteration_bound,
    sample_constraints,
)
from fpl_verify.mve import analytic_centre, chebyshev, dikin, mve_cvxpy, mve_native, normalise_rows


def box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    K = len(lo)
    return np.vstack([np.eye(K), -np.eye(K)]), np.concatenate([hi, -lo])


def random_polytope(K, cuts, seed, scale=1.0):
    """The box [-1, 1]^K and random cuts at distance 0.05-0.6 from the origin."""
    rng = np.random.default_rng(seed)
    A, b = box(-np.ones(K), np.ones(K))
    G = rng.normal(size=(cuts, K))
    G /= np.linalg.norm(G, axis=1)[:, None]
    h = rng.uniform(0.05, 0.6, size=cuts)
    return np.vstack([A, G]), scale * np.concatenate([b, h])


def unit_rows(A, b):
    n = np.linalg.norm(A, axis=1)
    return A / n[:, None], b / n


def centre_distance(e1, e2):
    """||E1^{-1} (c2 - c1)||: the centres' distance in units of the ellipsoid."""
    return float(np.linalg.norm(np.linalg.solve(e1.shape, e2.center - e1.center)))


# ---------------------------------------------------------------- closed forms


@pytest.mark.parametrize("solve", [mve_native, mve_cvxpy], ids=["native", "cvxpy"])
def test_box_mve_is_the_box_ellipse(solve):
    A, b = box([-1.0, 2.0], [3.0, 2.5])
    e = solve(A, b)
    tol = 1e-8 if solve is mve_native else 1e-5
    np.testing.assert_allclose(e.center, [1.0, 2.25], atol=tol)
    np.testing.assert_allclose(e.shape, np.diag([2.0, 0.25]), atol=tol)
    assert e.log_det == pytest.approx(math.log(2.0 * 0.25), abs=tol)


@pytest.mark.parametrize("solve", [mve_native, mve_cvxpy], ids=["native", "cvxpy"])
def test_triangle_mve_is_the_steiner_inellipse(solve):
    # The MVE of a triangle is its Steiner inellipse: centre = centroid, area = pi/(3 sqrt 3) * area.
    P = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0]])
    rows, rhs = [], []
    for i in range(3):
        p, q, r = P[i], P[(i + 1) % 3], P[(i + 2) % 3]
        n = np.array([q[1] - p[1], p[0] - q[0]])
        if n @ (r - p) > 0:
            n = -n
        rows.append(n)
        rhs.append(n @ p)
    e = solve(np.array(rows), np.array(rhs))
    tol = 1e-8 if solve is mve_native else 1e-5
    np.testing.assert_allclose(e.center, P.mean(axis=0), atol=tol)
    (u1, u2), (v1, v2) = P[1] - P[0], P[2] - P[0]
    area = 0.5 * abs(u1 * v2 - u2 * v1)
    assert e.log_det == pytest.approx(math.log(area / (3 * math.sqrt(3))), abs=tol)


def test_thin_rotated_box_is_solved_exactly():
    # Flat: widths 2e-4 and 200, the ratio the learner meets (min_radius 1e-4, Delta 100).
    K = 6
    half = np.array([1e-4, 100, 50, 100, 3, 100.0])
    Q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(K, K)))
    A, b = box(-half, half)
    shift = np.linspace(-1, 1, K)
    A = A @ Q.T  # the box rotated by Q and shifted
    b = b + A @ shift
    e = mve_native(A, b)
    np.testing.assert_allclose(e.center, shift, atol=1e-9)
    np.testing.assert_allclose(e.shape, Q @ np.diag(half) @ Q.T, atol=1e-8)
    assert e.log_det == pytest.approx(float(np.sum(np.log(half))), abs=1e-8)


# ---------------------------------------------------------------- native against cvxpy


@pytest.mark.parametrize("K,cuts,seed", [(2, 6, 0), (3, 12, 1), (5, 30, 2), (8, 50, 3),
                                         (12, 80, 4), (20, 120, 5), (36, 200, 6)])
def test_native_matches_cvxpy(K, cuts, seed):
    A, b = random_polytope(K, cuts, seed)
    nat = mve_native(A, b)
    ref = mve_cvxpy(A, b)
    assert nat.log_det == pytest.approx(ref.log_det, abs=1e-4)
    assert centre_distance(nat, ref) < 1e-4
    # both inscribed: ||E a_i|| + a_i'c <= b_i (rows of unit norm)
    An, bn = unit_rows(A, b)
    assert nat.margins(An, bn).min() >= -1e-12
    assert ref.margins(An, bn).min() >= -1e-6
    # the native optimum is certified: the duality gap is tiny and it is at least as large
    assert nat.gap <= 1e-8 * K
    assert nat.log_det >= ref.log_det - 1e-6


def test_thin_polytope_native_matches_cvxpy():
    A, b = random_polytope(8, 40, 7, scale=100.0)
    d = np.random.default_rng(7).normal(size=8)
    A = np.vstack([A, d, -d])
    b = np.concatenate([b, 1e-4 * np.linalg.norm(d) * np.ones(2)])  # a slab of width 2e-4
    assert chebyshev(A, b)[1] == pytest.approx(1e-4, rel=1e-6)
    nat, ref = mve_native(A, b), mve_cvxpy(A, b)
    assert nat.log_det == pytest.approx(ref.log_det, abs=1e-4)
    assert centre_distance(nat, ref) < 1e-3
    assert nat.margins(*unit_rows(A, b)).min() >= -1e-12


def test_working_set_gives_the_full_solution():
    # 600 rows in K = 6: the working set (full_rows=40) must reach the full-system optimum.
    A, b = random_polytope(6, 600, 8)
    full = mve_native(A, b, full_rows=10_000)
    ws = mve_native(A, b, full_rows=40)
    assert full.rows_used == A.shape[0]
    assert ws.rows_used < A.shape[0] // 2
    assert ws.log_det == pytest.approx(full.log_det, abs=1e-8)
    assert centre_distance(full, ws) < 1e-7
    assert ws.margins(*unit_rows(A, b)).min() >= -1e-12


@pytest.mark.parametrize("first", ["box", "far", "touching"])
def test_any_first_working_set_gives_the_full_solution(first):
    # start_rows only chooses where the working set starts (rows may leave it and come
    # back): from the box alone, from the rows farthest from the MVE, or from the rows it
    # touches, the answer is the full-system optimum.
    A, b = random_polytope(6, 600, 11)
    full = mve_native(A, b, full_rows=10_000)
    margins = full.margins(*unit_rows(A, b))
    rows = {"box": np.arange(12), "far": np.argsort(-margins)[:60],
            "touching": np.flatnonzero(margins < 1e-6)}[first]
    ws = mve_native(A, b, full_rows=40, keep=np.arange(12), start_rows=rows)
    assert ws.rows_used < A.shape[0] // 2
    assert ws.log_det == pytest.approx(full.log_det, abs=1e-8)
    assert centre_distance(full, ws) < 1e-7
    assert ws.margins(*unit_rows(A, b)).min() >= -1e-12


def test_learner_warm_mves_match_cold_ones(monkeypatch):
    # The Learner starts each MVE's working set from the rows near its last MVE (and the
    # new rows): cuts through the centre and looser rows, as in the loop; every warm
    # centre must be the cold full-system MVE's centre.
    import fpl_verify.mve as mve_module

    K = 8
    monkeypatch.setattr(mve_module, "_WS_FACTOR", 2.0)
    rng = np.random.default_rng(12)
    L = Learner(K, theta_bound=10.0, min_radius=1e-6)
    A, b = random_polytope(K, 400, 12)
    L.add(A[2 * K:], b[2 * K:] * 10.0)
    warm_used = []
    for _ in range(8):
        c = L.candidate()
        G, h = L.constraints()
        full = mve_native(G, h, full_rows=10**6)
        assert centre_distance(full, c.ellipsoid) < 1e-6
        assert c.log_volume == pytest.approx(full.log_det, abs=1e-7)
        warm_used.append(c.ellipsoid.rows_used)
        g = rng.normal(size=(60, K))
        L.add(g, g @ c.theta + np.concatenate([[0.0], rng.uniform(0.1, 3.0, 59)]))
    assert L._last is not None and max(warm_used[1:]) < G.shape[0]


def test_row_scaling_duplicates_and_zero_rows_change_nothing():
    A, b = random_polytope(5, 25, 9)
    base = mve_native(A, b)
    rng = np.random.default_rng(9)
    f = 10.0 ** rng.uniform(-8, 8, size=len(b))
    A2 = np.vstack([A * f[:, None], A[:4] * 7.0, np.zeros((2, 5))])
    b2 = np.concatenate([b * f, b[:4] * 7.0, [0.0, 3.0]])
    e = mve_native(A2, b2)
    np.testing.assert_allclose(e.center, base.center, atol=1e-9)
    assert e.log_det == pytest.approx(base.log_det, abs=1e-9)
    An, bn, index, feasible = normalise_rows(A2, b2)
    assert feasible and An.shape[0] == A.shape[0] and set(index) == set(range(A.shape[0]))


def test_warm_start_gives_the_same_answer():
    A, b = random_polytope(7, 40, 10)
    cold = mve_native(A, b)
    warm = mve_native(A, b, x0=cold.center)
    bad = mve_native(A, b, x0=np.full(7, 50.0))  # outside: ignored
    for e in (warm, bad):
        assert centre_distance(cold, e) < 1e-7
        assert e.log_det == pytest.approx(cold.log_det, abs=1e-9)


def test_unbounded_or_empty_polytopes_are_refused():
    with pytest.raises(SolverFailure):
        mve_native(np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]), np.ones(3))  # a strip
    A, b = box([0, 0], [1, 1])
    with pytest.raises(SolverFailure):
        mve_native(np.vstack([A, [1.0, 1.0]]), np.concatenate([b, [-1.0]]))  # empty
    with pytest.raises(SolverFailure):
        mve_native(np.vstack([A, [0.0, 0.0]]), np.concatenate([b, [-1.0]]))  # 0 <= -1


# ---------------------------------------------------------------- Chebyshev ball


def test_chebyshev_radius_of_a_box_is_half_its_smallest_width():
    A, b = box([0.0, -1.0, 5.0], [4.0, 2.0, 5.5])
    c, r = chebyshev(A * np.array([[3.0], [1], [2], [5], [1e-3], [7]]),
                     b * np.array([3.0, 1, 2, 5, 1e-3, 7]))
    assert r == pytest.approx(0.25, rel=1e-9)
    assert c[2] == pytest.approx(5.25, abs=1e-9)
    assert np.all(A @ c <= b - r + 1e-9)


def test_chebyshev_flat_empty_unbounded():
    A, b = box([0, 0], [1, 0])  # a segment: no interior
    assert chebyshev(A, b) == (None, 0.0)
    A, b = box([0, 0], [1, 1])
    c, r = chebyshev(np.vstack([A, [1.0, 1.0]]), np.concatenate([b, [-0.5]]))
    assert c is None and r == -math.inf
    c, r = chebyshev(np.vstack([A, [0.0, 0.0]]), np.concatenate([b, [-1.0]]))
    assert c is None and r == -math.inf
    c, r = chebyshev(np.array([[1.0, 0.0]]), np.array([1.0]))  # a half-plane
    assert c is None and r == math.inf


# ---------------------------------------------------------------- the learner


def test_learner_candidate_satisfies_every_row_and_is_the_mve():
    K = 6
    L = Learner(K, theta_bound=10.0, min_radius=1e-3)
    c0 = L.candidate()
    np.testing.assert_allclose(c0.theta, 0.0, atol=1e-9)  # centre of Theta_0
    assert c0.radius == pytest.approx(10.0)
    assert c0.log_volume == pytest.approx(K * math.log(10.0), abs=1e-8)
    rng = np.random.default_rng(11)
    for j in range(5):
        G = rng.normal(size=(3, K))
        L.add(G, G @ c0.theta + rng.uniform(0.2, 3, size=3), label=f"x{j}")
    assert L.rows == 15
    assert [lab for lab, _, _ in L.labels] == [f"x{j}" for j in range(5)]
    c = L.candidate()
    assert isinstance(c, Candidate) and c.rows == 15
    G, h = L.constraints()
    assert G.shape == (15 + 2 * K, K)
    assert np.all(G @ c.theta < h)
    assert np.all(np.abs(c.theta) < 10.0)
    assert c.radius >= 1e-3 and c.log_volume < c0.log_volume
    assert L.candidate() is c  # cached until the next add
    ref = mve_cvxpy(G, h)
    assert centre_distance(c.ellipsoid, ref) < 1e-4
    cv = Learner(K, theta_bound=10.0, min_radius=1e-3, method="cvxpy")
    cv.add(*L.constraints(include_box=False))
    assert centre_distance(c.ellipsoid, cv.candidate().ellipsoid) < 1e-4


def test_learner_fails_on_empty_and_thin_polytopes():
    L = Learner(3, theta_bound=5.0, min_radius=1e-2)
    L.add([1.0, 0, 0], 1.0)
    L.add([-1.0, 0, 0], -2.0)  # theta_1 <= 1 and theta_1 >= 2
    with pytest.raises(NoCandidate) as info:
        L.candidate()
    assert info.value.radius == -math.inf and info.value.rows == 2
    T = Learner(3, theta_bound=5.0, min_radius=1e-2)
    T.add(np.array([[0, 1.0, 1.0], [0, -1.0, -1.0]]), np.array([0.01, 0.0]))  # width 0.0071
    with pytest.raises(NoCandidate) as info:
        T.candidate()
    assert info.value.radius == pytest.approx(0.005 / math.sqrt(2), rel=1e-6)
    assert info.value.exit_code == 2


def test_learner_rejects_bad_rows():
    from fpl_verify.errors import BadInput

    L = Learner(2, theta_bound=1.0, min_radius=0.1)
    with pytest.raises(BadInput):
        L.add(np.ones((2, 3)), np.ones(2))
    with pytest.raises(BadInput):
        L.add([1.0, np.nan], 1.0)
    assert L.rows == 0


def test_sample_constraints_match_the_policy(car_problem):
    from fpl_verify.basis import Basis, Policy

    basis = Basis.affine(car_problem)
    m = car_problem.m
    rng = np.random.default_rng(12)
    theta = rng.normal(size=(m, basis.size))
    policy = Policy(car_problem, basis, theta)
    x = car_problem.domain.sample(rng, 1)[0]
    A_u = rng.normal(size=(5, m))
    b_u = rng.normal(size=5)
    G, h = sample_constraints(A_u, b_u, basis.block_features(x, m))
    assert G.shape == (5, m * basis.size)
    np.testing.assert_allclose(G @ theta.ravel(), A_u @ policy.raw(x[None, :])[0], atol=1e-10)
    np.testing.assert_array_equal(h, b_u)
    with pytest.raises(ValueError):
        sample_constraints(A_u, b_u, np.ones((m + 1, 3)))


def test_cutting_plane_loop_ends_within_theorem_2():
    # Cuts through the candidate (the counterexample's rows exclude it) until FAIL.
    K, Delta, delta = 3, 1.0, 1e-2
    L = Learner(K, theta_bound=Delta, min_radius=delta)
    rng = np.random.default_rng(13)
    volumes = []
    for _ in range(1000):
        try:
            c = L.candidate()
        except NoCandidate:
            break
        volumes.append(c.log_volume)
        g = rng.normal(size=K)
        L.add(g, g @ c.theta)
    else:
        pytest.fail("the loop did not end")
    assert len(volumes) <= iteration_bound(K, Delta, delta)
    assert np.all(np.diff(volumes) < 0)


# ---------------------------------------------------------------- Theorem 2's volume decrease


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(K=st.integers(2, 7), seed=st.integers(0, 2**31 - 1), depth=st.floats(0.0, 1.0))
def test_a_cut_through_the_centre_shrinks_the_mve(K, seed, depth):
    A, b = random_polytope(K, 3 * K, seed)
    e = mve_native(A, b)
    g = np.random.default_rng(seed + 1).normal(size=K)
    g /= np.linalg.norm(g)
    # a cut through the centre, or deeper (depth in units of the ellipsoid's half-width)
    cut = g @ e.center - depth * np.linalg.norm(e.shape @ g)
    e2 = mve_native(np.vstack([A, g]), np.append(b, cut))
    # sound: the old MVE is not inside the new polytope, and the MVE is unique
    assert e2.log_det < e.log_det - 1e-6
    assert np.all(e2.margins(*unit_rows(np.vstack([A, g]), np.append(b, cut))) >= -1e-12)


def test_iteration_bound():
    assert iteration_bound(2, 100.0, 1e-4) == pytest.approx(2 * math.log(1e6) / math.log(2))
    assert iteration_bound(1, 8.0, 1.0) == pytest.approx(3.0)


def test_learner_falls_back_to_cvxpy_when_native_fails(monkeypatch):
    import fpl_verify.learner as learner_module

    def failing(*args, **kwargs):
        raise SolverFailure("forced failure")

    monkeypatch.setattr(learner_module, "mve_native", failing)
    L = Learner(3, theta_bound=2.0, min_radius=1e-3)
    L.add([1.0, 1.0, 0.0], 1.0)
    c = L.candidate()
    assert c.method == "cvxpy-SCS"
    G, h = L.constraints()
    assert np.all(G @ c.theta < h)


def test_the_dikin_ellipsoid_is_inscribed_at_the_analytic_centre():
    A, b = random_polytope(5, 60, seed=4)
    ell = dikin(A, b)
    An, bn, _, _ = normalise_rows(A, b)
    assert ell.method == "dikin"
    assert np.all(ell.margins(A, b) >= 0)  # inside every row exactly
    assert np.min(ell.margins(An, bn)) < 1e-6  # and touches one: it is not shrunk further
    # The analytic centre: the barrier's gradient sum_i a_i / s_i vanishes there.
    s = bn - An @ ell.center
    assert np.linalg.norm((An / s[:, None]).sum(axis=0)) < 1e-3
    np.testing.assert_allclose(ell.center, analytic_centre(An, bn, np.zeros(5)), atol=1e-6)
    # The ellipsoid's points that reach the boundary are where a row's leverage is 1;
    # sampled points of its surface stay inside.
    rng = np.random.default_rng(0)
    S = rng.normal(size=(2000, 5))
    S /= np.linalg.norm(S, axis=1)[:, None]
    X = ell.center + S @ ell.shape.T
    assert np.all(A @ X.T <= b[:, None] + 1e-12)
    # It is smaller than the MVE (the MVE has the largest volume of all inscribed ones).
    assert ell.log_det < mve_native(A, b).log_det
    with pytest.raises(SolverFailure):
        dikin(np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]), -np.ones(4))  # empty


def test_a_working_set_past_the_newton_system_limit_is_refused(monkeypatch):
    import fpl_verify.mve as mve_module

    monkeypatch.setattr(mve_module, "MAX_SYSTEM_ROWS", 30)
    A, b = random_polytope(4, 80, seed=2)
    with pytest.raises(SolverFailure, match="working set of"):
        mve_native(A, b, full_rows=A.shape[0])
    mve_native(A, b, full_rows=20)  # a working set that stays small still solves


def test_the_learner_takes_the_dikin_centre_where_theta_has_too_many_rows(monkeypatch):
    import fpl_verify.learner as learner_module
    import fpl_verify.mve as mve_module

    K = 4
    L = Learner(K, theta_bound=2.0, min_radius=1e-3)
    A, b = random_polytope(K, 80, seed=5)
    L.add(A[2 * K:], b[2 * K:])
    native = L.candidate()
    assert native.method == "native"
    # The same rows with the limit below them: every MVE attempt refuses, none runs cvxpy.
    monkeypatch.setattr(mve_module, "MAX_SYSTEM_ROWS", 20)
    monkeypatch.setattr(learner_module, "MAX_SYSTEM_ROWS", 20)
    monkeypatch.setattr(learner_module, "mve_cvxpy", lambda *a, **k: pytest.fail("cvxpy ran"))
    calls = []

    def counted(*args, **kwargs):
        calls.append(kwargs)
        return mve_native(*args, **kwargs)

    monkeypatch.setattr(learner_module, "mve_native", counted)
    L2 = Learner(K, theta_bound=2.0, min_radius=1e-3)
    L2.add(A[2 * K:], b[2 * K:])
    c = L2.candidate()
    assert c.method == "dikin"
    assert len(calls) == 1  # the first start that passes the limit ends the MVE attempts
    G, h = L2.constraints()
    assert np.all(G @ c.theta < h) and np.all(c.ellipsoid.margins(G, h) >= 0)
    assert c.radius >= 1e-3
    # Both are central: the centres lie inside each other's ellipsoid scaled by 2.
    assert native.ellipsoid.contains(native.theta + 0.5 * (c.theta - native.theta))
    # The next candidate starts warm from the Dikin ellipsoid and stays inside Theta.
    L2.add(np.eye(K)[:1], np.array([c.theta[0] - 0.05]))
    c2 = L2.candidate()
    G, h = L2.constraints()
    assert c2.method == "dikin" and np.all(G @ c2.theta < h)


def test_learning_loop_solves_converge_quickly():
    # The loop's shape: Theta_0 = [-100, 100]^K, a cut through each candidate and two
    # looser rows; each MVE must converge (gap <= 1e-8 K) in few iterations.
    K = 20
    rng = np.random.default_rng(14)
    L = Learner(K, theta_bound=100.0, min_radius=1e-4)
    for _ in range(40):
        c = L.candidate()
        assert c.method == "native"
        assert c.ellipsoid.gap <= 1e-8 * K and c.ellipsoid.iterations < 40
        g = rng.normal(size=K)
        extra = rng.normal(size=(2, K))
        L.add(np.vstack([g, extra]),
              np.concatenate([[g @ c.theta], extra @ c.theta + rng.uniform(0.1, 50, 2)]))


def test_learner_accepts_zero_rows_that_hold():
    L = Learner(2, theta_bound=1.0, min_radius=0.1)
    L.add(np.zeros((2, 2)), np.array([0.0, 1.0]))  # 0 <= 0 and 0 <= 1 hold for every theta
    np.testing.assert_allclose(L.candidate().theta, 0.0, atol=1e-9)
    L.add([0.0, 0.0], -1e-9)  # 0 <= -1e-9 fails: empty
    with pytest.raises(NoCandidate):
        L.candidate()


def test_learner_skips_the_lp_only_when_its_answer_is_known(monkeypatch):
    # After an MVE the learner finds an interior point from it and reads "a ball of
    # radius min_radius fits" off the new MVE's smallest semi-axis, skipping the
    # Chebyshev LP: the centres must be a cold learner's, and a polytope thinner than
    # 2 min_radius must still FAIL (the LP decides whenever the semi-axis is too small).
    import fpl_verify.learner as learner_module

    calls = []
    real = learner_module.chebyshev
    monkeypatch.setattr(learner_module, "chebyshev", lambda G, h: calls.append(1) or real(G, h))
    K = 6
    rng = np.random.default_rng(21)
    A, b = random_polytope(K, 30, 21)
    warm = Learner(K, theta_bound=5.0, min_radius=1e-3)
    warm.add(A[2 * K:], b[2 * K:])
    for _ in range(12):
        c = warm.candidate()
        cold = Learner(K, theta_bound=5.0, min_radius=1e-3)
        cold.add(*warm.constraints(include_box=False))
        ref = cold.candidate()
        assert centre_distance(ref.ellipsoid, c.ellipsoid) < 1e-6
        assert 1e-3 <= c.radius <= ref.radius + 1e-12
        g = rng.normal(size=K)
        warm.add(g, g @ c.theta)  # a cut through the centre
    assert len(calls) < 12 + 12  # the warm learner skipped some of its LPs
    g = rng.normal(size=K)
    theta = warm.candidate().theta
    warm.add(np.vstack([g, -g]), np.array([g @ theta + 1e-4, -(g @ theta) + 1e-4]))
    with pytest.raises(NoCandidate):
        warm.candidate()  # a slab of width 2e-4 / |g| < 2 min_radius
