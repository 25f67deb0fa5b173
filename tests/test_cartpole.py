"""The cart-pole example (examples/cartpole.py, cartpole.json): the file is the builder's,
the demonstrator's terminal cost is the Riccati diagonal it claims, the learned loop has
the damping the cost was designed for, the shipped proof (proofs/cartpole.*) rechecks
and wrong variants of it do not, wrong policies are caught."""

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


def test_the_terminal_cost_is_the_riccati_diagonal(builder):
    exact = builder.riccati_terminal()
    assert all(abs(t - r) <= 0.5 for t, r in zip(builder.TERMINAL, exact)), (builder.TERMINAL,
                                                                            exact)


def test_the_learned_loop_damps_the_cart_and_does_not_saturate_on_I(learned, problem):
    """What the demonstrator's cost was changed for: the first version's learned loop had a
    cart mode at -0.239 +- 0.95i (no Lyapunov proof within T); this one's slowest poles
    are -1.36 +- 0.59i."""
    A, B = problem.linearization()
    K = np.array(learned.theta, float)
    eig = np.linalg.eigvals(np.array(A, float) + np.array(B, float) @ K)
    assert eig.real.max() < -1.0
    slow = eig[np.argmax(eig.real)]
    assert abs(slow.imag) < 2 * abs(slow.real)  # damping ratio above 0.44
    # the largest |F| on I (at a corner) stays below the limit
    assert np.abs(K).sum() * 0.05 < problem.input_box.hi[0]


def test_the_shipped_proof_is_the_learned_policy_on_this_problem(learned):
    from fpl_verify.certificate import load_certificate

    shipped = load_policy(ROOT / "proofs" / "cartpole.policy.json")
    assert np.array_equal(np.array(shipped.theta), np.array(learned.theta))
    cert = load_certificate(ROOT / "proofs" / "cartpole.cert.json")
    assert cert.verdict == VERIFIED and cert.reach_time <= shipped.problem.horizon


def test_wrong_versions_of_the_shipped_certificate_are_not_verified():
    """The shipped certificate with its inner level raised (so {V <= c_in} leaves G), or
    with a margin that gives a bound beyond T: not VERIFIED (the goal and time obligations
    only, which decide these in seconds)."""
    from fpl_verify.certificate import load_certificate, policy_obligations
    from fpl_verify.proving.scheduling import check_certificate

    cert = load_certificate(ROOT / "proofs" / "cartpole.cert.json")
    policy = load_policy(ROOT / "proofs" / "cartpole.policy.json")
    wide = dataclasses.replace(cert, c_in=cert.c_in * 1.5, results=())
    obls = [o for o in policy_obligations(wide, policy) if o.kind in ("defined", "goal")]
    r = check_certificate(wide, policy, backend="ivk", delta=cert.delta, timeout=30,
                          obligations=obls)
    assert any(x.status != "unsat" for x in r.results if x.kind == "goal"), r.results
    assert r.verdict != VERIFIED
    slow = dataclasses.replace(cert, eps=cert.eps / 100, rate=0.0, results=())
    obls = [o for o in policy_obligations(slow, policy) if o.kind == "time"]
    r = check_certificate(slow, policy, backend="ivk", obligations=obls)
    assert [x.status for x in r.results] != ["unsat"] and r.verdict != VERIFIED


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


@pytest.mark.slow
def test_the_shipped_proof_rechecks():
    """The whole proof again from its files (.ci/run does the same for proofs/)."""
    from fpl_verify.verifier import recheck

    r = recheck(ROOT / "proofs" / "cartpole.cert.json")
    assert r.verdict == VERIFIED, r.line()
