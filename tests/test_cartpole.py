"""The cart-pole example (examples/cartpole.py, cartpole.json): the file is the builder's,
the shipped policy survives a modest falsification, wrong variants are caught."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import sympy as sp
from conftest import EXAMPLES, ROOT, load_example

from fpl_verify import cli
from fpl_verify.basis import Policy
from fpl_verify.falsifier import falsify
from fpl_verify.files import load_policy, load_problem
from fpl_verify.problem import Box
from fpl_verify.verifier import VERIFIED, verify


@pytest.fixture(scope="module")
def builder():
    return load_example("cartpole")


@pytest.fixture(scope="module")
def problem():
    return load_problem(EXAMPLES / "cartpole.json")


@pytest.fixture(scope="module")
def learned():
    return load_policy(EXAMPLES / "cartpole.learned.policy.json")


def test_the_file_is_what_the_builder_writes(builder):
    assert (EXAMPLES / "cartpole.json").read_text() == builder.file_text()
    assert cli.main(["validate", str(EXAMPLES / "cartpole.json")]) == 0


def test_file_and_builder_are_the_same_problem(builder, problem):
    from_py = builder.make_problem()
    for field in ("states", "inputs", "domain", "input_box", "initial_set", "goal_set",
                  "horizon", "mpc", "learning", "basis"):
        assert getattr(problem, field) == getattr(from_py, field), field
    # the same equations, exactly: the file's texts (parsed under the number rule) minus
    # the builder's sympy expressions vanish at rational points, in 60-digit arithmetic
    rng = np.random.default_rng(0)
    syms = problem.states + problem.inputs
    for a, b in zip(problem.dynamics, from_py.dynamics):
        assert a.free_symbols <= set(syms) and b.free_symbols <= set(syms)
        for _ in range(5):
            point = {s: sp.Rational(int(rng.integers(-400, 400)), 1000) for s in syms}
            assert abs(sp.N((a - b).xreplace(point), 60)) < 1e-50
    X = problem.domain.sample(rng, 500)
    U = problem.input_box.sample(rng, 500)
    np.testing.assert_allclose(problem.rhs(X, U), from_py.rhs(X, U), rtol=1e-13, atol=1e-13)


def test_upright_is_an_unstable_equilibrium_the_force_can_balance(problem):
    assert np.abs(problem.rhs(np.zeros((1, 4)), np.zeros((1, 1)))).max() == 0.0
    A, B = problem.linearization()
    assert np.max(np.linalg.eigvals(A).real) > 3.0  # the pole falls (about 3.97 / s)
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(4)])
    assert np.linalg.matrix_rank(ctrb) == 4
    # pushing the cart forward tips the pole backwards (theta > 0 leans towards +x)
    assert B[1, 0] > 0 and B[3, 0] < 0


def test_the_learned_policy_is_not_falsified(learned):
    r = falsify(learned, samples=4000, searches=1, iterations=100, seed=1)
    assert not r.found, r


def _variant(policy: Policy, *, theta=None, fmax=None) -> Policy:
    problem = policy.problem
    if fmax is not None:
        problem = dataclasses.replace(problem, input_box=Box((-fmax,), (fmax,)))
    gains = np.array(policy.theta if theta is None else theta, float)
    return Policy(problem, policy.basis, gains)


def test_the_angle_gain_flipped_is_falsified_and_never_verified(learned):
    theta = np.array(learned.theta, float)
    theta[0, 2] = -theta[0, 2]  # push the cart away from the lean
    wrong = _variant(learned, theta=theta)
    assert falsify(wrong, samples=200, searches=0, seed=0).found
    r = verify(wrong, backend="ivk", timeout=20)
    assert r.verdict != VERIFIED, r.summary()


def test_a_force_limit_too_small_is_falsified_and_never_verified(learned):
    # from a corner of I with theta = omega = 0.05 the pole needs more than
    # (mc + mp) g theta = 0.54 N just to stop accelerating; 0.3 N cannot balance it
    wrong = _variant(learned, fmax=0.3)
    assert falsify(wrong, samples=200, searches=0, seed=0).found
    r = verify(wrong, backend="ivk", timeout=20)
    assert r.verdict != VERIFIED, r.summary()


def test_the_shipped_proof_rechecks():
    from fpl_verify.verifier import recheck

    cert = ROOT / "proofs" / "cartpole.cert.json"
    if not cert.exists():
        pytest.skip("no cart-pole proof shipped")
    r = recheck(cert)
    assert r.verdict == VERIFIED, r.line()
