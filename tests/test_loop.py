"""The counterexample-guided loop: compatibility rows, SUCCESS on real components, resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fpl_verify.loop import ThetaRows, compatibility_rows, saturation_set


def _box_polytope(a, beta, lo, hi):
    m = len(a)
    A = np.vstack([a[None, :], np.eye(m), -np.eye(m)])
    b = np.concatenate([[beta], hi, -lo])
    return A, b


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 4), st.integers(0, 10_000))
def test_compatibility_rows_are_sound_and_cut_witnesses(m, seed):
    rng = np.random.default_rng(seed)
    lo, hi = -rng.uniform(0.5, 3, m), rng.uniform(0.5, 3, m)
    a = rng.normal(size=m)
    a[rng.random(m) < 0.2] = 0.0
    u_star = np.where(rng.random(m) < 0.6, np.where(a < 0, hi, lo), rng.uniform(lo, hi))
    beta = float(a @ u_star) + rng.uniform(0, 1)
    A, b = _box_polytope(a, beta, lo, hi)
    R_A, R_b = compatibility_rows(A, b, m, u_star=u_star)
    R = rng.uniform(lo - 4, hi + 4, size=(4000, m))
    in_R = np.all(R @ R_A.T <= R_b + 1e-12, axis=1)
    sat = np.clip(R, lo, hi)
    in_U = np.all(sat @ A.T <= b + 1e-9, axis=1)
    assert np.all(in_U[in_R]), "r in R must imply sat(r) in U"
    # the paper's rows (r in U) are contained in R
    plain = np.all(R @ A.T <= b + 1e-12, axis=1)
    assert np.all(in_R[plain])


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 4), st.integers(1, 3), st.integers(0, 10_000))
def test_compatibility_rows_with_several_decrease_rows_are_sound(m, k, seed):
    # k decrease rows (one per independent block, or overlapping ones), every saturated
    # input relaxed: r in R must still imply sat(r) in U, and R must contain the paper's set
    rng = np.random.default_rng(seed)
    lo, hi = -rng.uniform(0.5, 3, m), rng.uniform(0.5, 3, m)
    D = rng.normal(size=(k, m))
    D[rng.random((k, m)) < 0.3] = 0.0
    u_star = np.where(rng.random(m) < 0.7, np.where(D[0] < 0, hi, lo), rng.uniform(lo, hi))
    beta = D @ u_star + rng.uniform(0, 1, k)
    A = np.vstack([D, np.eye(m), -np.eye(m)])
    b = np.concatenate([beta, hi, -lo])
    R_A, R_b = compatibility_rows(A, b, m, u_star=u_star)
    R = rng.uniform(lo - 4, hi + 4, size=(4000, m))
    in_R = np.all(R @ R_A.T <= R_b + 1e-12, axis=1)
    in_U = np.all(np.clip(R, lo, hi) @ A.T <= b + 1e-9, axis=1)
    assert np.all(in_U[in_R]), "r in R must imply sat(r) in U"
    assert np.all(in_R[np.all(R @ A.T <= b + 1e-12, axis=1)])


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 4), st.integers(1, 3), st.integers(0, 10_000))
def test_relaxing_every_input_at_its_preferred_bound_is_sound(m, k, seed):
    # relax="preferred" (learn's last relaxation level): r in R still implies sat(r) in U,
    # and R contains relax="bound"'s set, whatever u* is
    rng = np.random.default_rng(seed)
    lo, hi = -rng.uniform(0.5, 3, m), rng.uniform(0.5, 3, m)
    D = rng.normal(size=(k, m))
    D[rng.random((k, m)) < 0.3] = 0.0
    if rng.random() < 0.5:  # rows agreeing in sign per input (block rows, or one row)
        D = np.abs(D) * np.sign(rng.normal(size=m))
    u_star = np.where(rng.random(m) < 0.3, np.where(D[0] < 0, hi, lo), rng.uniform(lo, hi))
    beta = D @ u_star + rng.uniform(0, 1, k)
    A = np.vstack([D, np.eye(m), -np.eye(m)])
    b = np.concatenate([beta, hi, -lo])
    R_A, R_b = compatibility_rows(A, b, m, u_star=u_star, relax="preferred")
    B_A, B_b = compatibility_rows(A, b, m, u_star=u_star)
    R = rng.uniform(lo - 4, hi + 4, size=(4000, m))
    in_R = np.all(R @ R_A.T <= R_b + 1e-12, axis=1)
    in_U = np.all(np.clip(R, lo, hi) @ A.T <= b + 1e-9, axis=1)
    assert np.all(in_U[in_R]), "r in R must imply sat(r) in U"
    assert np.all(in_R[np.all(R @ B_A.T <= B_b + 1e-12, axis=1)])


def test_preferred_relaxation_reaches_past_an_interior_optimum():
    # u* inside the box, the row prefers hi: relax="bound" keeps r <= hi, "preferred" lets
    # r go past hi (sat(r) = hi is in U); a mixed-sign column is never relaxed
    A, b = _box_polytope(np.array([-1.0]), 0.5, np.array([-1.0]), np.array([1.0]))
    u_star = np.array([0.2])
    bound = compatibility_rows(A, b, 1, u_star=u_star)
    pref = compatibility_rows(A, b, 1, u_star=u_star, relax="preferred")
    assert not np.all(bound[0] @ [3.0] <= bound[1])
    assert np.all(pref[0] @ [3.0] <= pref[1])
    assert not np.all(pref[0] @ [-0.6] <= pref[1])  # sat(-0.6) = -0.6 violates -u <= 0.5
    D = np.array([[-1.0], [1.0]])
    A2 = np.vstack([D, [[1.0]], [[-1.0]]])
    b2 = np.array([0.5, 0.5, 1.0, 1.0])
    mixed = compatibility_rows(A2, b2, 1, u_star=u_star, relax="preferred")
    assert not np.all(mixed[0] @ [3.0] <= mixed[1])
    with pytest.raises(ValueError):
        compatibility_rows(A, b, 1, relax="everything")


def test_compatibility_rows_relax_every_saturated_input():
    # 8 inputs, all at the bound the row prefers: all 8 are relaxed (not at most 4), so a
    # raw output far past each bound is still compatible
    m = 8
    a = -np.ones(m)
    lo, hi = -np.ones(m), np.ones(m)
    A = np.vstack([a, np.eye(m), -np.eye(m)])
    b = np.concatenate([[-m + 0.1], hi, -lo])
    R_A, R_b = compatibility_rows(A, b, m, u_star=hi)
    far = np.full(m, 5.0)
    assert np.all(R_A @ far <= R_b + 1e-12)
    assert len(R_A) == 2**m + m  # 2^8 pieces and the 8 lower box rows
    assert not np.all(R_A @ np.full(m, 0.9) <= R_b)  # sat(0.9) is not in U


def test_compatibility_rows_relax_a_saturated_input():
    # one input, U_lambda = [2.9, 3] inside the box [-3, 3], u* = 3 (saturated)
    A, b = _box_polytope(np.array([-1.0]), -2.9, np.array([-3.0]), np.array([3.0]))
    R_A, R_b = compatibility_rows(A, b, 1, u_star=np.array([3.0]))
    for r, expected in ((2.95, True), (10.0, True), (2.8, False), (-5.0, False)):
        assert bool(np.all(R_A @ [r] <= R_b)) is expected, r


@pytest.fixture(scope="module")
def duffing_learned(tmp_path_factory, examples_dir):
    out = tmp_path_factory.mktemp("learn") / "duffing.policy.json"
    from fpl_verify import cli

    code = cli.main(["learn", str(examples_dir / "duffing.json"), "-o", str(out), "--samples",
                     "20000", "--searches", "2", "--iterations", "100", "--quiet"])
    return code, out


def test_learn_duffing_succeeds_and_is_compatible(duffing_learned):
    from fpl_verify.demonstrator import Demonstrator
    from fpl_verify.files import load_policy

    code, out = duffing_learned
    assert code == 0
    policy = load_policy(out)
    learning = policy.learning
    assert learning["outcome"] == "SUCCESS"
    assert learning["iterations"][-1]["outcome"] == "accepted"
    # the learned policy is compatible with every demonstration it was learned from
    for s in learning["dataset"]:
        u = policy(np.array([s["x"]]))[0]
        assert np.all(np.array(s["A"]) @ u <= np.array(s["b"]) + 1e-7), s["x"]
    # and a fresh demonstrator agrees on a witness state's U_lambda
    d = Demonstrator(policy.problem)
    w = [s for s in learning["dataset"] if s["source"] == "witness"]
    if w:
        q = d.query(np.array(w[0]["x"]))
        np.testing.assert_allclose(q.b, w[0]["b"], rtol=1e-5, atol=1e-6)


def test_learned_policy_survives_an_independent_falsification(duffing_learned):
    from fpl_verify.falsifier import falsify
    from fpl_verify.files import load_policy

    policy = load_policy(duffing_learned[1])
    r = falsify(policy, samples=20000, searches=2, iterations=50, seed=12345)
    assert not r.found, r.summary()


@pytest.mark.slow
def test_sigkill_then_resume(tmp_path, examples_dir):
    out = tmp_path / "car.policy.json"
    ckpt = tmp_path / "car.ckpt.json"
    cmd = [sys.executable, "-m", "fpl_verify", "learn", str(examples_dir / "car.json"), "-o",
           str(out), "--checkpoint", str(ckpt), "--samples", "100000", "--searches", "2",
           "--iterations", "100", "--seed", "1", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 240
    held = None
    while time.time() < deadline and proc.poll() is None:
        if ckpt.exists():
            try:
                d = json.loads(ckpt.read_text())
            except json.JSONDecodeError:  # never happens with atomic writes
                pytest.fail("checkpoint was not valid JSON while the run was going")
            if len(d["iterations"]) >= 2:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                held = d
                break
        time.sleep(0.05)
    assert held is not None, "the run finished (or timed out) before it could be killed"
    assert not out.exists()
    killed = json.loads(ckpt.read_text())  # still valid after SIGKILL
    assert len(killed["samples"]) >= len(held["samples"])
    r = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 2), r.stderr[-2000:]
    from fpl_verify.files import load_policy

    dataset = load_policy(out).learning["dataset"]
    first = killed["samples"]
    assert [s["x"] for s in dataset[:len(first)]] == [s["x"] for s in first]
    assert len(dataset) >= len(first)


class _AcceptingDemonstrator:
    """Every input is in U_lambda (the decrease row 0.u <= 1): no witness anywhere."""

    def __init__(self, problem):
        self.problem = problem

    def _demo(self, x):
        from types import SimpleNamespace

        m = self.problem.m
        U = self.problem.input_box
        A = np.vstack([np.zeros((1, m)), np.eye(m), -np.eye(m)])
        b = np.concatenate([[1.0], U.upper, -U.lower])
        return SimpleNamespace(x=np.asarray(x, float), A=A, b=b, u_star=np.zeros(m), value=1.0,
                               contains=lambda u: True)

    def trajectory(self, x0):
        from types import SimpleNamespace

        return SimpleNamespace(states=np.asarray(x0, float)[None, :] * np.ones((3, 1)))

    def query(self, x):
        return self._demo(x)


class _FailingVerifier:
    """Every candidate fails from the first state of I not in ``skip`` (deterministic)."""

    accepts_skip = True
    name = "test"

    def __init__(self, problem):
        self.starts = problem.initial_set.corners()
        self.calls = []

    def __call__(self, policy, *, seed, skip=()):
        from fpl_verify.loop import VerifierVerdict

        self.calls.append(len(skip))
        for x0 in self.starts:
            if not any(np.array_equal(x0, y) for y in skip):
                trace = np.vstack([x0, x0 * 50.0])  # leaves X at the second state
                return VerifierVerdict(False, "left X", (trace,), "trace",
                                       detail={"x0": list(map(float, x0)), "step": 0.05})
        return VerifierVerdict(True, "nothing left")


def test_no_witness_counterexamples_are_distinct_states_and_the_cause_is_named(duffing_problem):
    from fpl_verify.basis import Basis
    from fpl_verify.loop import BUDGET, learn

    verifier = _FailingVerifier(duffing_problem)
    r = learn(duffing_problem, Basis.affine(duffing_problem),
              demonstrator=_AcceptingDemonstrator(duffing_problem), verifier=verifier, seed=0,
              max_iterations=20, max_no_witness=3)
    assert r.outcome == BUDGET
    assert verifier.calls == [0, 1, 2], "each no-witness state is skipped afterwards"
    assert "3 counterexamples (distinct initial states)" in r.reason
    assert "D2" not in r.reason and "stays in U_lambda" in r.reason


# --- the saturation sets one row at a time (learn(saturation_rows="lazy")) ------------


def _random_saturation_set(rng, m, k, relax):
    lo, hi = -rng.uniform(0.5, 3, m), rng.uniform(0.5, 3, m)
    D = rng.normal(size=(k, m))
    D[rng.random((k, m)) < 0.3] = 0.0
    if rng.random() < 0.5:
        D = np.abs(D) * np.sign(rng.normal(size=m))
    u_star = np.where(rng.random(m) < 0.7, np.where(D[0] < 0, hi, lo), rng.uniform(lo, hi))
    beta = D @ u_star + rng.uniform(0, 1, k)
    A = np.vstack([D, np.eye(m), -np.eye(m)])
    b = np.concatenate([beta, hi, -lo])
    return saturation_set(A, b, m, u_star=u_star, relax=relax), lo, hi, u_star


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 6), st.integers(1, 3), st.sampled_from(["bound", "preferred"]),
       st.integers(0, 10_000))
def test_max_form_is_the_set_of_all_its_linear_rows(m, k, relax, seed):
    # contains() (the max form) agrees with the 2^p listed rows everywhere; violated()
    # names a listed row that r violates; the rows active at u* hold at u*
    rng = np.random.default_rng(seed)
    S, lo, hi, u_star = _random_saturation_set(rng, m, k, relax)
    R_A, R_b = S.all_rows()
    R = rng.uniform(lo - 4, hi + 4, size=(600, m))
    for r in R:
        listed = bool(np.all(R_A @ r <= R_b + 1e-12))
        assert S.contains(r) == listed
        for j, mask in S.violated(r):
            row, rhs = S.row(j, mask)
            assert row @ r > rhs
    for j, mask in S.start_masks():
        row, rhs = S.row(j, mask)
        assert row @ u_star <= rhs + 1e-9


def _theta_rows_problem(lazy, contradict=False):
    """Eight inputs, one state, r = theta (Phi = I): 12 samples whose single decrease
    row prefers every input's upper bound (u* at it: 2^8 linear rows each)."""
    from fpl_verify.learner import Learner

    m = 8
    rng = np.random.default_rng(3)
    rows = ThetaRows(Learner(m, theta_bound=10.0, min_radius=1e-3), lazy=lazy)
    sets = []
    for _ in range(12):
        a = -rng.uniform(0.2, 2.0, m)
        lo, hi = -np.ones(m), np.ones(m)
        best = hi
        if contradict and len(sets) % 2:  # every other sample prefers the lower bounds
            a, best = -a, lo
        beta = float(a @ best) + rng.uniform(0.05, 0.3)
        A = np.vstack([a, np.eye(m), -np.eye(m)])
        b = np.concatenate([[beta], hi, -lo])
        S = saturation_set(A, b, m, u_star=best)
        sets.append(S)
        rows.add(S, np.eye(m))
    return rows, sets


def test_lazy_theta_rows_give_the_same_centre_with_fewer_rows():
    lazy, sets = _theta_rows_problem(True)
    full, _ = _theta_rows_problem(False)
    c_lazy, c_full = lazy.candidate(), full.candidate()
    for S in sets:
        assert S.contains(c_lazy.theta) and S.contains(c_full.theta)
        # and so sat(theta) meets the sample's decrease row (Theorem 1)
        sat = np.clip(c_lazy.theta, -1, 1)
        assert S.D[0] @ sat <= S.beta[0] + 1e-9
    assert full.rows == 12 * (2**8 + 8)
    assert lazy.rows < full.rows / 3
    # the MVE of the rows held is inscribed in the whole sets: it is their MVE
    np.testing.assert_allclose(c_lazy.theta, c_full.theta, atol=1e-6)
    assert abs(c_lazy.log_volume - c_full.log_volume) < 1e-6
    assert all(len(p) >= 1 for p in lazy.pieces())


def test_lazy_theta_rows_fail_where_the_exact_sets_leave_no_candidate():
    # each sample alone has candidates (sat(r) near hi, or near lo); together none
    from fpl_verify.learner import Learner, NoCandidate

    for S in _theta_rows_problem(True, contradict=True)[1][:2]:
        one = ThetaRows(Learner(8, theta_bound=10.0, min_radius=1e-3))
        one.add(S, np.eye(8))
        assert S.contains(one.candidate().theta)
    for lazy in (True, False):
        rows, _ = _theta_rows_problem(lazy, contradict=True)
        with pytest.raises(NoCandidate):
            rows.candidate()


def test_checkpoint_keeps_the_saturation_rows_and_refuses_malformed_ones(tmp_path, car_problem):
    from fpl_verify.basis import Basis
    from fpl_verify.errors import BadInput
    from fpl_verify.loop import Sample, load_checkpoint, save_checkpoint

    basis = Basis.linear(car_problem)
    m, n = car_problem.m, car_problem.n
    A = tuple(tuple(r) for r in np.vstack([-np.ones((1, m)), np.eye(m), -np.eye(m)]))
    sample = Sample((0.5,) * n, A, (-1.0, 1, 1, 1, 1), (1.0, 1.0), 2.0, "witness")
    path = tmp_path / "ckpt.json"
    pieces = [[(0, (True, False)), (0, (False, False))]]
    save_checkpoint(path, problem=car_problem, basis=basis, seed=1, samples=[sample],
                    iterations=[], settings={}, pieces=pieces)
    samples, _, level, _, restored = load_checkpoint(path, problem=car_problem, basis=basis,
                                                     seed=1)
    assert samples == [sample] and level == 0
    assert restored == pieces
    d = json.loads(path.read_text())
    for bad in ([[["0", [True]]]], [[[True, [True]]]], [[[0, [1, 0]]]], [[[-1, []]]],
                [[[0, [True]]], [[0, [True]]]], [[[0]]], [7]):
        d["saturation_pieces"] = bad
        path.write_text(json.dumps(d))
        with pytest.raises(BadInput, match="malformed checkpoint"):
            load_checkpoint(path, problem=car_problem, basis=basis, seed=1)


def test_lazy_theta_rows_see_a_sample_no_theta_can_meet():
    # a linear policy at x = 0 outputs r = 0 whatever theta is (Phi = 0): a sample whose
    # set excludes r = 0 leaves no candidate, with all rows and with the rows held. Here
    # the row that excludes it is not the one active at u*: input 1's box is [-2, -1], so
    # sat(0) = -1 and the decrease row -u1 - u2 <= 0.5 fails at sat(0) = (-1, 0).
    from fpl_verify.learner import Learner, NoCandidate

    m = 2
    a = np.array([-1.0, -1.0])
    lo, hi = np.array([-2.0, -1.0]), np.array([-1.0, 1.0])
    A = np.vstack([a, np.eye(m), -np.eye(m)])
    b = np.concatenate([[0.5], hi, -lo])
    S = saturation_set(A, b, m, u_star=np.array([-1.0, 1.0]))
    assert not S.contains(np.zeros(m))
    assert np.all(np.clip(np.zeros(m), lo, hi) @ a > 0.5)
    for lazy in (True, False):
        rows = ThetaRows(Learner(4, theta_bound=10.0, min_radius=1e-3), lazy=lazy)
        rows.add(S, np.zeros((m, 4)))
        with pytest.raises(NoCandidate):
            rows.candidate()
