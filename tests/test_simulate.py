"""Closed-loop simulation: trace semantics, the numba kernel against the numpy reference."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fpl_verify import cli
from fpl_verify import simulate as sim
from fpl_verify.basis import Basis, Policy
from fpl_verify.errors import BadInput
from fpl_verify.files import load_policy
from fpl_verify.simulate import (
    LEFT_DOMAIN,
    REACHED,
    TIMEOUT,
    batch_outcome,
    batch_simulate,
    default_step,
    simulate,
)


@pytest.fixture(scope="module")
def car_policy(examples_dir):
    return load_policy(examples_dir / "car.policy.json")


@pytest.fixture(scope="module")
def flipped(car_policy):
    theta = np.array(car_policy.theta)
    theta[1, 3] = -theta[1, 3]  # u2's gain on the heading a: destabilising
    return car_policy.with_theta(theta)


def test_default_step_and_grid(car_problem, fan_problem):
    assert default_step(car_problem) == pytest.approx(0.05)
    assert default_step(fan_problem) == pytest.approx(0.075)
    h, steps = sim.resolve_grid(car_problem, None, None)
    assert steps == 200 and h * steps == pytest.approx(10.0)
    h, steps = sim.resolve_grid(car_problem, 0.3, 1.0)  # h <= step, steps * h = T
    assert steps == 4 and h == pytest.approx(0.25)
    with pytest.raises(BadInput):
        sim.resolve_grid(car_problem, -0.1, None)


def test_trace_reaches_goal_at_first_step_in_G(car_policy, car_problem):
    tr = simulate(car_policy, [1.0, 1.0, 0.5, 0.5])
    assert tr.ok and tr.reason is None and tr.left_domain_at is None
    n_rows = len(tr.times)
    assert tr.states.shape == (n_rows, 4) and tr.inputs.shape == (n_rows, 2)
    assert tr.times[-1] == pytest.approx(car_problem.horizon)  # runs on after reaching G
    inside = car_problem.goal_set.contains(tr.states)
    first = int(np.flatnonzero(inside)[0])
    assert tr.reached_goal_at == pytest.approx(tr.times[first])
    assert 0 < tr.reached_goal_at < car_problem.horizon
    U = car_problem.input_box
    assert np.all(tr.inputs >= U.lower) and np.all(tr.inputs <= U.upper)
    # the inputs are the saturated policy at the recorded states
    np.testing.assert_allclose(tr.inputs, car_policy(tr.states))


def test_trace_edge_cases(car_policy, car_problem):
    tr = simulate(car_policy, [0.05, 0.0, -0.05, 0.0])  # starts in G
    assert tr.ok and tr.reached_goal_at == 0.0
    y_out = car_problem.domain.hi[0] + 1
    tr = simulate(car_policy, [y_out, 0.0, 0.0, 0.0])  # starts outside X
    assert not tr.ok and tr.left_domain_at == 0.0 and len(tr.times) == 1
    assert f"y = {y_out:.4g} outside" in tr.reason
    tr = simulate(car_policy, [1.0, 1.0, 0.5, 0.5], horizon=0.5)  # too short to reach G
    assert not tr.ok and tr.reached_goal_at is None and "within the horizon" in tr.reason
    for bad in ([1.0, 2.0], [np.nan, 0, 0, 0], "abc"):
        with pytest.raises(BadInput):
            simulate(car_policy, bad)


def test_numba_kernel_agrees_with_numpy_reference(car_policy, flipped, car_problem):
    rng = np.random.default_rng(11)
    X0 = np.vstack([car_problem.initial_set.sample(rng, 400), car_problem.initial_set.corners()])
    for policy in (car_policy, flipped):
        a = batch_simulate(policy, X0, backend="numba")
        b = batch_simulate(policy, X0, backend="numpy")
        assert a.backend == "numba" and b.backend == "numpy"
        np.testing.assert_array_equal(a.status, b.status)
        np.testing.assert_array_equal(a.steps, b.steps)
        ok = a.status == REACHED
        np.testing.assert_allclose(a.cost[ok], b.cost[ok], rtol=1e-9)
        assert np.all(np.isinf(a.cost[~ok]))
    # both outcomes occur: the comparison is not vacuous
    fl = batch_simulate(flipped, X0)
    assert (fl.status == REACHED).any() and (fl.status == LEFT_DOMAIN).any()


def test_batch_agrees_with_single_traces(flipped, car_problem):
    rng = np.random.default_rng(5)
    X0 = car_problem.initial_set.sample(rng, 12)
    r = batch_simulate(flipped, X0)
    for x0, status, steps in zip(X0, r.status, r.steps):
        tr = simulate(flipped, x0)
        assert tr.ok == (status == REACHED)
        if status == REACHED:
            assert tr.reached_goal_at == pytest.approx(steps * r.step)
        elif status == LEFT_DOMAIN:
            assert tr.left_domain_at == pytest.approx(steps * r.step)


def test_cost_is_the_terminal_cost_in_G_and_inf_on_failure(car_policy, car_problem):
    x_in = np.array([[0.05, -0.05, 0.02, 0.0]])
    reached, cost = batch_outcome(car_policy, x_in, step=0.05, horizon=10)
    H = np.asarray(car_problem.mpc.terminal_weights)
    assert reached[0] and cost[0] == pytest.approx(float(H @ x_in[0] ** 2))
    far = np.array([[1.0, 1.0, 0.5, 0.5], [1.5, 1.5, 0.8, 0.8]])
    reached, cost = batch_outcome(car_policy, far, step=0.05, horizon=10)
    assert reached.all() and cost[1] > cost[0] > float(H @ far[0] ** 2)
    reached, cost = batch_outcome(car_policy, far, step=0.05, horizon=0.2)  # timeouts
    assert not reached.any() and np.all(np.isinf(cost))


def test_non_finite_and_outside_states_fail(car_policy):
    X0 = np.array([[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [0, 0, 0, 7.0]])  # |b| <= 6 in X
    for backend in ("numba", "numpy"):
        r = batch_simulate(car_policy, X0, backend=backend)
        assert list(r.status) == [LEFT_DOMAIN] * 3 and list(r.steps) == [0, 0, 0]


def test_ducted_fan_batch_semantics(fan_problem):
    basis = Basis.affine(fan_problem)
    policy = Policy(fan_problem, basis, np.zeros((fan_problem.m, basis.size)))
    rng = np.random.default_rng(2)
    X_in = fan_problem.goal_set.sample(rng, 5) * 0.9
    reached, cost = batch_outcome(policy, X_in, step=default_step(fan_problem), horizon=15)
    assert reached.all()
    np.testing.assert_allclose(cost, (X_in**2) @ np.asarray(fan_problem.mpc.terminal_weights))
    X0 = fan_problem.initial_set.sample(rng, 60)
    a = batch_simulate(policy, X0, backend="numba")
    b = batch_simulate(policy, X0, backend="numpy")
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_array_equal(a.steps, b.steps)
    # h is an integrator: with no control the fan drifts; some runs time out or leave X
    assert set(np.unique(a.status)) <= {REACHED, TIMEOUT, LEFT_DOMAIN}


def test_numpy_fallback_when_numba_fails(duffing_problem, monkeypatch):
    def broken(self):
        raise RuntimeError("cannot lower this")

    monkeypatch.setattr(sim, "_KERNELS", {})
    monkeypatch.setattr(sim._Kernel, "_build", broken)
    basis = Basis.affine(duffing_problem)
    policy = Policy(duffing_problem, basis, [[0.0, -3.0, -3.0]])
    info = sim.backend_for(policy)
    assert info.name == "numpy" and "cannot lower this" in info.note
    r = batch_simulate(policy, np.array([[0.5, 0.5], [-1.0, 1.0]]))
    assert r.backend == "numpy" and r.reached.all()
    from fpl_verify.falsifier import falsify

    res = falsify(policy, samples=200, searches=0)
    assert res.backend == "numpy" and "numba failed" in res.note and not res.found


def test_cli_simulate(tmp_path, capsys, examples_dir):
    good = str(examples_dir / "car.policy.json")
    assert cli.main(["simulate", good, "--x0", "1,1,0.5,0.5"]) == 0
    out = capsys.readouterr().out
    assert "reached G at t =" in out and "final state" in out
    png = tmp_path / "trace.png"
    code = cli.main(["simulate", good, "--x0=-2,2,-1,-1", "--json", "--plot", str(png)])
    d = json.loads(capsys.readouterr().out)
    assert code == 0 and d["ok"] and 0 < d["reached_goal_at"] < 10
    assert d["x0"] == [-2, 2, -1, -1] and png.read_bytes()[:4] == b"\x89PNG"
    bad_policy = str(examples_dir / "car_flipped.policy.json")
    assert cli.main(["simulate", bad_policy, "--x0", "0.5,0.5,0.5,0.5"]) == 1
    assert "FAILS: left the domain X" in capsys.readouterr().out
    for bad in (["--x0", "1,2,3"], ["--x0", "1,2,x,4"], ["--x0", "1,2,3,inf"],
                ["--x0", "1,1,1,1", "--horizon", "-1"]):
        assert cli.main(["simulate", good] + bad) == 3
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_generated_code_uses_placeholders_only():
    import sympy as sp

    out_, math_ = sp.symbols("out math", real=True)  # user names that clash with the code's
    f = sim.generated_function("f", [("x", (out_, math_))],
                               [sp.sin(out_) * math_ + sp.Rational(1, 3), sp.Integer(2),
                                sp.Min(sp.Max(out_, -1), 1) + sp.Abs(math_) ** 2])
    res = np.zeros(3)
    f(np.array([0.5, -2.0]), res)
    np.testing.assert_allclose(res, [np.sin(0.5) * -2.0 + 1 / 3, 2.0, 0.5 + 4.0])
    with pytest.raises(ValueError, match="gamma"):  # outside the grammar: no code, numpy fallback
        sim.generated_function("g", [("x", (out_,))], [sp.gamma(out_)])


def test_result_does_not_depend_on_threads(flipped, car_problem, monkeypatch):
    X0 = car_problem.initial_set.sample(np.random.default_rng(8), 3000)
    outs = []
    for threads in (1, 2, 5):
        monkeypatch.setattr(sim, "_threads", lambda t=threads: t)
        r = batch_simulate(flipped, X0)
        outs.append((r.status, r.steps, r.cost))
    for status, steps, cost in outs[1:]:
        np.testing.assert_array_equal(status, outs[0][0])
        np.testing.assert_array_equal(steps, outs[0][1])
        np.testing.assert_array_equal(cost, outs[0][2])


def test_calibrated_step_keeps_delta_over_4_where_the_outcomes_agree(car_problem):
    from fpl_verify.files import load_policy
    from fpl_verify.simulate import calibrated_step

    policy = load_policy(Path(__file__).resolve().parents[1] / "examples" / "car.policy.json")
    choice = calibrated_step(policy, samples=512)
    assert choice.step == default_step(car_problem) and choice.halvings == 0
    assert choice.changed == 0 and choice.note == ""


def test_simulate_command_refines_a_step_that_changes_the_outcome(capsys):
    path = Path(__file__).parent / "data" / "fan_coarse_step.policy.json"
    x0 = "0.39042888,-0.06519261,-0.42605264,-0.26717664,0.45702104"
    assert cli.main(["simulate", str(path), "--x0", x0]) == 1  # the continuous loop fails
    out = capsys.readouterr().out
    assert "did not reach G" in out and "note: integration step" in out
    assert cli.main(["simulate", str(path), "--x0", x0, "--step", "0.075"]) == 0  # too coarse


def test_kernels_are_cached_on_disk_and_a_tampered_module_is_rewritten(tmp_path, monkeypatch,
                                                                       car_problem):
    policy = load_policy(Path(__file__).resolve().parents[1] / "examples" / "car.policy.json")
    monkeypatch.setenv("FPL_VERIFY_CACHE", str(tmp_path))
    X = car_problem.initial_set.sample(np.random.default_rng(0), 64)
    ref = sim._numpy_batch(policy, X, *sim.resolve_grid(car_problem, None, None))
    k = sim._Kernel(car_problem, policy.basis)
    assert k.ensure() and k.on_disk
    files = list(tmp_path.glob("fpl_verify_kernel_*.py"))
    assert len(files) == 1
    src = sim.kernel_module_source(car_problem, policy.basis, cache=True)
    assert files[0].read_text() == src
    status, _, _ = k.run(policy, X, *sim.resolve_grid(car_problem, None, None))
    assert np.array_equal(status, ref[0])
    # a file that says anything else is rewritten before it is imported
    import sys

    sys.modules.pop(files[0].stem, None)
    files[0].write_text("raise SystemExit('tampered')\n")
    k2 = sim._Kernel(car_problem, policy.basis)
    assert k2.ensure() and k2.error is None
    assert files[0].read_text() == src
    # no cache directory: compiled in memory, same answers
    monkeypatch.setenv("FPL_VERIFY_CACHE", "")
    k3 = sim._Kernel(car_problem, policy.basis)
    assert k3.ensure() and not k3.on_disk
    status3, _, _ = k3.run(policy, X, *sim.resolve_grid(car_problem, None, None))
    assert np.array_equal(status3, ref[0])


def test_the_loop_form_of_the_kernel_agrees_with_the_scalar_form(monkeypatch, car_problem):
    # past SCALAR_TERMS policy terms the kernel is generated in its loop form: same answers
    policy = load_policy(Path(__file__).resolve().parents[1] / "examples" /
                         "car.learned.policy.json")
    X = car_problem.initial_set.sample(np.random.default_rng(2), 256)
    grid = sim.resolve_grid(car_problem, None, None)
    scalar = sim._Kernel(car_problem, policy.basis)
    assert scalar.ensure()
    monkeypatch.setattr(sim, "SCALAR_TERMS", 0)
    monkeypatch.setenv("FPL_VERIFY_CACHE", "")
    assert "policy_into" in sim.kernel_module_source(car_problem, policy.basis, cache=False)
    loop = sim._Kernel(car_problem, policy.basis)
    assert loop.ensure() and not loop.on_disk
    a, b = scalar.run(policy, X, *grid), loop.run(policy, X, *grid)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    np.testing.assert_allclose(a[2], b[2], rtol=1e-12)
