"""Independent blocks: the demonstrator's per-block decrease rows (l cars that do not interact)."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp

from fpl_verify.demonstrator import Demonstrator, independent_blocks
from fpl_verify.problem import Box, LearningSettings, MPCSettings, Problem


def _blocks_of(dynamics, states, inputs):
    n, m = len(states), len(inputs)
    p = Problem(name="t", description="", states=tuple(states), inputs=tuple(inputs),
                dynamics=tuple(dynamics), domain=Box((-5.0,) * n, (5.0,) * n),
                input_box=Box((-1.0,) * m, (1.0,) * m),
                initial_set=Box((-1.0,) * n, (1.0,) * n),
                goal_set=Box((-0.1,) * n, (0.1,) * n), horizon=5.0,
                mpc=MPCSettings((1.0,) * (n + m), (1.0,) * n, 0.2, 5, "rk4"),
                learning=LearningSettings(lam=0.5, theta_bound=10.0, min_radius=1e-4))
    return independent_blocks(p)


def test_blocks_follow_the_equations():
    x1, x2, x3, u1, u2 = sp.symbols("x1 x2 x3 u1 u2", real=True)
    # x1, x2 driven by u1; x3 by u2: two blocks
    assert _blocks_of([x2, u1, -x3 + u2], [x1, x2, x3], [u1, u2]) == \
        (((0, 1), (0,)), ((2,), (1,)))
    # one coupling term (x1 in x3') joins them
    assert _blocks_of([x2, u1, -x3 + x1 * u2], [x1, x2, x3], [u1, u2]) == \
        (((0, 1, 2), (0, 1)),)
    # an input shared by two chains joins them
    assert _blocks_of([u1, u1 + x2 * 0 + u2, -x3 + u1], [x1, x2, x3], [u1, u2]) == \
        (((0, 1, 2), (0, 1)),)


def test_one_car_is_one_block(car_problem):
    assert independent_blocks(car_problem) == (((0, 1, 2, 3), (0, 1)),)
    d = Demonstrator(car_problem)
    q = d.query(np.array([1.0, -1.0, 0.5, 0.2]))
    assert q.decrease_rows == 1 and q.A.shape == (5, 2)


class _TraceVerifier:
    """A cheap verifier for the test: numpy simulation from a few states of I."""

    name = "test"

    def __init__(self, starts):
        self.starts = starts

    def __call__(self, policy, *, seed):
        from fpl_verify.loop import VerifierVerdict
        from fpl_verify.simulate import simulate

        for x0 in self.starts:
            tr = simulate(policy, x0)
            if not tr.ok:
                return VerifierVerdict(False, tr.reason, (np.asarray(tr.states),), "trace",
                                       detail={"x0": list(map(float, x0)), "step": 0.05})
        return VerifierVerdict(True, "no counterexample")


def test_two_cars_learn_with_the_one_car_demonstrations():
    """Learn 2 cars (a few iterations), then check every demonstration's rows: one
    decrease row per car, and each car's row, bound and u* are the one-car demonstrator's
    at that car's own state (V* = V*_1 + V*_2)."""
    import car

    from fpl_verify.basis import Basis
    from fpl_verify.loop import learn

    p2, p1 = car.make_problem(2), car.make_problem(1)
    assert independent_blocks(p2) == (((0, 1, 2, 3), (0, 1)), ((4, 5, 6, 7), (2, 3)))
    rng = np.random.default_rng(3)
    starts = np.vstack([p2.initial_set.corners()[[0, 77, 200, 255]],
                        p2.initial_set.sample(rng, 4)])
    with Demonstrator(p2) as d2, Demonstrator(p1) as d1, \
            Demonstrator(p2, split_blocks=False) as dj:
        r = learn(p2, Basis.linear(p2), demonstrator=d2, verifier=_TraceVerifier(starts),
                  seed=1, max_iterations=4, block_rows="always")
        assert len(r.samples) >= 5
        for s in r.samples:
            A, b = np.array(s.A), np.array(s.b)
            assert len(A) == 2 * 4 + 2, "one decrease row per car, then the box rows"
            x = np.array(s.x)
            total = 0.0
            for k in range(2):
                q1 = d1.query(x[4 * k:4 * k + 4])
                total += q1.value
                row = A[k]
                assert np.all(row[[2 - 2 * k, 3 - 2 * k]] == 0), "a car's row uses its inputs only"
                np.testing.assert_allclose(row[2 * k:2 * k + 2], q1.A[0], atol=1e-6)
                assert b[k] == pytest.approx(q1.b[0], abs=1e-6)
                np.testing.assert_allclose(s.u_star[2 * k:2 * k + 2], q1.u_star, atol=1e-6)
                # the MPC itself is compatible with its car's row (lambda <= 1)
                assert row @ np.array(s.u_star) <= b[k] + 1e-9
            assert s.value == pytest.approx(total, rel=1e-6, abs=1e-9)
            # together the car rows imply the joint row of eq. (U-extraction)
            qj = dj.query(x)
            assert qj.decrease_rows == 1
            # sum of the unscaled block rows is the joint row: check on random inputs
            U = rng.uniform(p2.input_box.lower, p2.input_box.upper, size=(2000, 4))
            in_blocks = np.all(U @ A[:2].T <= b[:2] + 1e-12, axis=1)
            in_joint = U @ qj.A[0] <= qj.b[0] + 1e-9
            assert np.all(in_joint[in_blocks])
