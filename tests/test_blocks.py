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


def test_joint_rows_are_the_unsplit_demonstration():
    """Demonstrator.joint_rows(d) is exactly U_lambda(x) with the paper's joint row."""
    import car

    p2 = car.make_problem(2)
    rng = np.random.default_rng(5)
    with Demonstrator(p2) as d2, Demonstrator(p2, split_blocks=False) as dj:
        for x in p2.initial_set.sample(rng, 3):
            q = d2.query(x)
            assert q.decrease_rows == 2
            A, b = d2.joint_rows(q)
            qj = dj.query(x)
            np.testing.assert_allclose(A, qj.A, atol=1e-9)
            np.testing.assert_allclose(b, qj.b, atol=1e-9)


class _ContradictoryBlocks:
    """A fake demonstrator of two blocks (the 2-car problem's shape) whose block rows at x
    and -x contradict each other for a linear policy (theta_1 . x <= -0.5 and >= 0.5),
    while their joint rows, (e_1 + e_3) . u <= 1, are met by theta = 0."""

    blocks = (((0, 1, 2, 3), (0, 1)), ((4, 5, 6, 7), (2, 3)))

    def __init__(self, problem):
        self.problem, self.x = problem, np.full(problem.n, 0.5)

    def trajectory(self, x0):
        from types import SimpleNamespace

        return SimpleNamespace(states=np.array([self.x, -self.x]))

    def _box(self, D, beta):
        U, m = self.problem.input_box, self.problem.m
        return (np.vstack([D, np.eye(m), -np.eye(m)]),
                np.concatenate([beta, U.upper, -U.lower]))

    def query(self, x, split=None):
        from types import SimpleNamespace

        e = np.eye(4)
        D, beta = (np.array([e[0], e[2]]), np.array([-0.5, 0.0])) if split else \
            (np.array([(e[0] + e[2]) / np.sqrt(2)]), np.array([1 / np.sqrt(2)]))
        A, b = self._box(D, beta)
        return SimpleNamespace(x=np.asarray(x, float), A=A, b=b, u_star=np.zeros(4), value=1.0)

    def joint_rows(self, d):
        return self.query(d.x, split=False).A, self.query(d.x, split=False).b


def test_block_rows_that_empty_theta_escalate_to_the_joint_rows():
    """Without escalation the contradictory block rows FAIL; with it (the default) Theta
    is rebuilt from the joint rows (the paper's rows) and the loop goes on to SUCCESS."""
    import car

    from fpl_verify.basis import Basis
    from fpl_verify.loop import FAIL, SUCCESS, VerifierVerdict, learn

    p2 = car.make_problem(2)
    fake = _ContradictoryBlocks(p2)

    def accept(policy, *, seed):
        return VerifierVerdict(True, "accepted")

    for rows in ("always", "adaptive"):
        stuck = learn(p2, Basis.linear(p2), demonstrator=fake, verifier=accept, seed=0,
                      max_iterations=3, block_rows=rows, escalate=False)
        assert stuck.outcome == FAIL and "radius" in stuck.reason
        notes = []
        r = learn(p2, Basis.linear(p2), demonstrator=fake, verifier=accept, seed=0,
                  max_iterations=3, block_rows=rows, report=notes.append)
        assert r.outcome == SUCCESS, r.reason
        assert any("at level 1" in n for n in notes), notes
        for s in r.samples:  # the accepted candidate meets every sample's joint rows
            assert s.joint is not None and len(s.A) == 2 + 2 * 4
            u = r.policy(np.array(s.x)[None, :])[0]
            assert np.all(np.array(s.joint[0]) @ u <= np.array(s.joint[1]) + 1e-9)


class _ContradictoryJoint(_ContradictoryBlocks):
    """The other way round: the joint rows at x and -x, (e_1 + e_3) . sat(u) <= -0.1 at
    both, contradict for every linear policy at every relaxation level (sat is odd: the
    two left sides add up to 0), while the block rows e_1 . u <= 1, e_3 . u <= 1 are met
    by theta = 0."""

    def query(self, x, split=None):
        from types import SimpleNamespace

        e = np.eye(4)
        D, beta = (np.array([e[0], e[2]]), np.array([1.0, 1.0])) if split else \
            (np.array([(e[0] + e[2]) / np.sqrt(2)]), np.array([-0.1]))
        A, b = self._box(D, beta)
        return SimpleNamespace(x=np.asarray(x, float), A=A, b=b, u_star=np.zeros(4), value=1.0)


def test_contradictory_joint_rows_start_again_with_block_rows():
    """block_rows="fallback" (the default): joint rows that leave no candidate at the
    loosest level make the loop start again with block rows everywhere, from a fresh
    initial trace and with a fresh run's falsifier seeds; "never" and escalate=False FAIL."""
    import car

    from fpl_verify.basis import Basis
    from fpl_verify.loop import FAIL, SUCCESS, VerifierVerdict, learn

    p2 = car.make_problem(2)
    fake = _ContradictoryJoint(p2)
    seeds = []

    def accept(policy, *, seed):
        seeds.append(seed)
        return VerifierVerdict(True, "accepted")

    for kw in (dict(block_rows="never"), dict(escalate=False)):
        stuck = learn(p2, Basis.linear(p2), demonstrator=fake, verifier=accept, seed=3,
                      max_iterations=5, **kw)
        assert stuck.outcome == FAIL and "radius" in stuck.reason, kw
    assert seeds == []
    notes = []
    r = learn(p2, Basis.linear(p2), demonstrator=fake, verifier=accept, seed=3,
              max_iterations=5, report=notes.append)
    assert r.outcome == SUCCESS, r.reason
    assert any("starting again" in n for n in notes), notes
    assert [s.outcome for s in r.iterations] == ["no-candidate", "accepted"]
    assert seeds == [3 * 100_003 + 1]  # the fresh run's first seed
    for s in r.samples:  # only the restarted run's samples, with block rows
        assert len(s.A) == 2 + 2 * 4 and s.joint is not None
