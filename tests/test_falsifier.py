"""The falsifier: phases, determinism, replayable counterexamples, the example policies."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fpl_verify import cli
from fpl_verify.basis import Policy
from fpl_verify.errors import BadInput
from fpl_verify.falsifier import (
    corner_states,
    face_states,
    falsify,
    lqr_policy,
)
from fpl_verify.files import load_policy, save_policy
from fpl_verify.problem import Box
from fpl_verify.simulate import simulate

# From the corners (-2, 2, -1, -1) and (2, 2, 1, 1) of I no input keeps |y| <= 10 (full
# braking and steering back reach |y| = 10.75), so car.json bounds |y| by 30.
NARROW_Y = 10.0


@pytest.fixture(scope="module")
def example(examples_dir):
    return load_policy(examples_dir / "car.policy.json")


@pytest.fixture(scope="module")
def narrow(example):
    lo, hi = list(example.problem.domain.lo), list(example.problem.domain.hi)
    lo[0], hi[0] = -NARROW_Y, NARROW_Y
    return dataclasses.replace(example.problem, domain=Box(tuple(lo), tuple(hi)))


@pytest.fixture(scope="module")
def good(example):
    return example


@pytest.fixture(scope="module")
def flipped(good):
    theta = np.array(good.theta)
    theta[1, 3] = -theta[1, 3]
    return good.with_theta(theta)


def test_example_policy_file(example, examples_dir):
    assert example.basis.describe() == "affine" and example.theta.shape == (2, 5)
    assert np.all(example.theta[:, 0] == 0)  # the constant column
    # the file is the documented LQR, so it can be regenerated when car.json changes
    np.testing.assert_allclose(example.theta, lqr_policy(example.problem, [1, 9, 1, 1]).theta,
                               atol=1e-9)
    flipped_file = load_policy(examples_dir / "car_flipped.policy.json")
    diff = np.flatnonzero(flipped_file.theta != example.theta)
    assert list(diff) == [8] and flipped_file.theta[1, 3] == -example.theta[1, 3]


def test_example_policy_survives_falsification(good):
    r = falsify(good, samples=20_000, searches=2, iterations=200, seed=0)
    assert not r.found, r.summary()
    n_boundary = 16 + 8 * 33
    # every iterate of the searches and their optima are simulated too
    assert r.simulations == n_boundary + 20_000 + r.iterations + r.searches and r.searches == 2
    assert 0 < r.iterations <= 200
    assert r.summary() == f"no counterexample in {r.simulations} simulations and 2 searches"
    d = r.to_json()
    assert d["found"] is False and d["counterexample"] is None and d["seed"] == 0
    json.dumps(d)


def test_corner_phase_finds_what_no_policy_can_avoid(example, narrow):
    """With |y| <= 10 every policy fails from two corners of I; the corners are tried first."""
    assert example.problem.domain.hi[0] >= 10.75  # car.json itself leaves room
    r = falsify(Policy(narrow, example.basis, example.theta), samples=10**6, searches=0)
    assert r.found and r.simulations <= 16  # found before any face or random state
    cx = r.counterexample
    assert cx.source == "corner" and "(y = " in cx.reason and "outside [-10, 10]" in cx.reason
    assert list(cx.x0) in ([-2, 2, -1, -1], [2, 2, 1, 1])


def test_flipped_counterexample_replays(flipped, tmp_path, capsys):
    r = falsify(flipped, samples=1000, searches=0, seed=0)
    assert r.found and r.counterexample.source in ("corner", "face", "random")
    cx = r.counterexample
    assert flipped.problem.initial_set.contains(cx.x0)
    assert not cx.trace.ok and cx.reason == cx.trace.reason
    assert not simulate(flipped, cx.x0).ok  # replayed by the reference integrator
    f = tmp_path / "flipped.policy.json"
    save_policy(flipped, f)
    assert cli.main(["falsify", str(f), "--samples", "1000", "--searches", "0", "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "FALSIFIED" in out
    replay = next(ln for ln in out.splitlines() if ln.startswith("replay: "))
    argv = replay.removeprefix("replay: fpl-verify ").split()
    assert argv[0] == "simulate" and argv[2].startswith("--x0=")
    assert cli.main(argv) == 1  # the pasted x0 fails in `simulate` too
    assert "FAILS" in capsys.readouterr().out


def test_random_phase_is_deterministic(flipped):
    kw = dict(samples=3000, searches=0, boundary=False)
    a = falsify(flipped, seed=3, chunk=64, **kw)
    b = falsify(flipped, seed=3, chunk=1000, **kw)
    c = falsify(flipped, seed=3, chunk=700, backend="numpy", **kw)
    d = falsify(flipped, seed=4, **kw)
    assert a.found and a.counterexample.source == "random"
    np.testing.assert_array_equal(a.counterexample.x0, b.counterexample.x0)
    np.testing.assert_array_equal(a.counterexample.x0, c.counterexample.x0)
    assert not np.array_equal(a.counterexample.x0, d.counterexample.x0)


def test_adversarial_search_finds_what_few_samples_miss(car_problem):
    # The LQR with the MPC's weights fails only near two corners of I (it overturns the car).
    lqr = lqr_policy(car_problem)
    kw = dict(samples=50, seed=0, boundary=False)
    assert not falsify(lqr, searches=0, **kw).found
    r = falsify(lqr, searches=2, iterations=300, **kw)
    assert r.found and r.counterexample.source == "adversarial", r.summary()
    assert r.iterations > 0 and not simulate(lqr, r.counterexample.x0).ok
    assert falsify(lqr, samples=0, searches=0).counterexample.source == "corner"


def test_boundary_points(car_problem):
    I = car_problem.initial_set
    rng = np.random.default_rng(0)
    C = corner_states(I, rng)
    assert C.shape == (16, 4) and np.all(np.abs(C) == I.upper)
    F = face_states(I, rng, 5)
    assert F.shape == (8 * 6, 4) and I.contains(F).all()
    on_face = np.isclose(np.abs(F), I.upper).sum(axis=1)
    assert np.all(on_face >= 1)
    big = Box((-1.0,) * 20, (1.0,) * 20)
    assert corner_states(big, rng, limit=100).shape == (100, 20)


def test_bad_arguments(good, capsys, examples_dir):
    for kw in (dict(samples=-1), dict(searches=1.5), dict(seed=-2), dict(chunk=0)):
        with pytest.raises(BadInput):
            falsify(good, **kw)
    path = str(examples_dir / "car.policy.json")
    assert cli.main(["falsify", path, "--samples", "many"]) == 3
    assert cli.main(["falsify", path, "--horizon", "-3", "--quiet"]) == 3
    capsys.readouterr()


def test_cli_falsify_json_exit_0(good, tmp_path, capsys):
    f = tmp_path / "good.policy.json"
    save_policy(good, f)
    code = cli.main(["falsify", str(f), "--samples", "2e3", "--searches", "1",
                     "--iterations", "50", "--json", "--quiet"])
    d = json.loads(capsys.readouterr().out)
    assert code == 0 and d["found"] is False and d["searches"] == 1
    assert d["summary"].startswith("no counterexample in ")


def test_the_step_is_calibrated_so_coarse_rk4_cannot_hide_a_failure():
    """A ducted-fan policy learned before calibration: RK4 at delta/4 = 0.075 s reports its
    traces reaching G, but the continuous closed loop settles just outside G from some
    states of I. The calibrated falsifier refines the step and finds one."""
    from pathlib import Path

    from fpl_verify.files import load_policy
    from fpl_verify.simulate import batch_simulate, calibrated_step, default_step, simulate

    policy = load_policy(Path(__file__).parent / "data" / "fan_coarse_step.policy.json")
    choice = calibrated_step(policy)
    assert choice.step < default_step(policy.problem) and choice.changed > 0
    assert "changed" in choice.note
    r = falsify(policy, samples=4000, searches=0)
    assert r.found and r.step == choice.step
    x0 = r.counterexample.x0
    assert not simulate(policy, x0, step=r.step).ok
    assert not simulate(policy, x0, step=r.step / 4).ok  # a finer step agrees
    coarse = batch_simulate(policy, x0[None, :], step=default_step(policy.problem))
    assert coarse.reached[0]  # what the old default step said


def test_a_search_whose_trust_region_method_crashes_goes_on_with_gradients(car_problem,
                                                                          monkeypatch):
    """scipy's trust-exact can raise UnboundLocalError (seen on the car and the fan); the
    search restarts from the same point with L-BFGS-B and still finds the LQR's failure."""
    import scipy.optimize

    real = scipy.optimize.minimize

    def flaky(fun, x0, *a, method=None, **kw):
        if method == "trust-exact":
            raise UnboundLocalError("cannot access local variable 'p'")
        return real(fun, x0, *a, method=method, **kw)

    monkeypatch.setattr(scipy.optimize, "minimize", flaky)
    lqr = lqr_policy(car_problem)
    r = falsify(lqr, samples=50, seed=0, boundary=False, searches=2, iterations=300)
    assert r.found and r.counterexample.source == "adversarial", r.summary()
    assert not simulate(lqr, r.counterexample.x0).ok


def test_known_counterexamples_are_skipped_not_reported_again(example, narrow):
    # with |y| <= 10 two corners of I fail for every input: the first one is reported, then,
    # skipped, another state is (the learning loop passes the counterexamples that gave no
    # witness, so the same deterministic corner is not counted again)
    policy = Policy(narrow, example.basis, example.theta)
    first = falsify(policy, samples=0, searches=0, seed=0)
    assert first.found and first.counterexample.source in ("corner", "face", "random")
    x0 = first.counterexample.x0
    again = falsify(policy, samples=0, searches=0, seed=0, skip=[x0])
    assert again.found, again.summary()
    assert not np.array_equal(again.counterexample.x0, x0)
    both = falsify(policy, samples=0, searches=0, seed=0, skip=[x0, again.counterexample.x0])
    assert not both.found or not any(np.array_equal(both.counterexample.x0, y)
                                     for y in (x0, again.counterexample.x0))


def test_several_counterexamples_come_from_the_same_batch(flipped):
    """counterexamples=k: the first is the one k=1 reports; the others are distinct
    failing initial states of I that the reference simulator replays as failures."""
    one = falsify(flipped, samples=2000, searches=0, seed=4)
    many = falsify(flipped, samples=2000, searches=0, seed=4, counterexamples=5)
    assert one.found and len(one.counterexamples) == 1 and one.more == ()
    assert np.array_equal(many.counterexample.x0, one.counterexample.x0)
    assert 2 <= len(many.counterexamples) <= 5
    x0s = [tuple(c.x0) for c in many.counterexamples]
    assert len(set(x0s)) == len(x0s)
    for c in many.counterexamples:
        assert c.source == many.counterexample.source
        assert flipped.problem.initial_set.contains(c.x0)
        assert not simulate(flipped, c.x0, step=many.step).ok
    with pytest.raises(BadInput):
        falsify(flipped, samples=10, searches=0, counterexamples=0)
