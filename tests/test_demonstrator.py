"""The MPC demonstrator (grad V*, U_lambda, failures, D2), its closed-loop runs, the LQR."""

from __future__ import annotations

import json

import numpy as np
import pytest
import sympy as sp

from fpl_verify.demonstrator import (
    Demonstration,
    Demonstrator,
    DemonstratorFailure,
    NoDecrease,
    SolveFailure,
)
from fpl_verify.errors import BadInput
from fpl_verify.lqr import lqr_design, lqr_gain, lqr_policy, simulate_policy, zoh
from fpl_verify.problem import Box, MPCSettings, Problem

# A car state where the MPC's own cost-to-go rises under u* (heading and steering both
# large and of one sign: a' = (10 + v) b / 3 is about 3.6 rad/s whatever the input).
CAR_NO_DECREASE = np.array([-1.54027, 0.91606, 0.854848, 0.935852])


@pytest.fixture(scope="module")
def car_dem(car_problem):
    with Demonstrator(car_problem) as d:
        yield d


@pytest.fixture(scope="module")
def fan_dem(fan_problem):
    with Demonstrator(fan_problem) as d:
        yield d


def _switches(sol, others, box) -> bool:
    """An active input bound of the plan at x differs from one at a perturbed x."""
    ref = sol.at_bound(box)
    return any(not np.array_equal(ref, o.at_bound(box)) for o in others)


@pytest.mark.parametrize("which", ["car", pytest.param("fan", marks=pytest.mark.slow)])
def test_grad_v_matches_central_differences(which, car_dem, fan_dem):
    """grad V* = -lam_p against central differences of V* (h = 1e-5), relative 1e-5.

    States where the set of stage inputs at a bound of U changes between x and some
    x +- h e_i are left out: V* is only piecewise smooth there (a switch of active input
    bounds), so a difference quotient across the switch measures nothing.
    """
    dem = car_dem if which == "car" else fan_dem
    P = dem.problem
    X = P.initial_set.sample(np.random.default_rng(7), 30)
    h = 1e-5
    sols = dem.solve_batch(X)
    pert = np.concatenate([np.stack([X + h * e, X - h * e], axis=1) for e in np.eye(P.n)], axis=1)
    psols = dem.solve_batch(pert.reshape(-1, P.n))
    kept, errors = 0, []
    for k, sol in enumerate(sols):
        others = psols[k * 2 * P.n:(k + 1) * 2 * P.n]
        assert not isinstance(sol, Exception) and not any(isinstance(o, Exception) for o in others)
        if _switches(sol, others, P.input_box):
            continue
        fd = np.array([(others[2 * i].value - others[2 * i + 1].value) / (2 * h)
                       for i in range(P.n)])
        errors.append(np.abs(fd - sol.grad).max() / np.abs(sol.grad).max())
        kept += 1
    assert kept >= 20, f"only {kept} of 30 states away from a switch of active bounds"
    assert max(errors) < 1e-5, max(errors)


def test_u_lambda_contains_u_star_and_is_the_decrease_set(car_problem, car_dem):
    x = np.array([1.0, -0.5, 0.3, -0.2])
    d = car_dem.query(x)
    assert isinstance(d, Demonstration) and d.lam == car_problem.learning.lam < 1
    assert d.A.shape == (5, 2) and d.b.shape == (5,)
    assert d.contains(d.u_star)
    assert d.A[0] @ d.u_star < d.b[0] - 1e-6  # strictly inside for lambda < 1
    assert d.vdot < 0
    # The rows mean what eq. (U-extraction) says: checked with the numpy rhs of F.
    U = car_problem.input_box
    us = U.sample(np.random.default_rng(1), 400)
    vd = car_problem.rhs(np.repeat(x[None], len(us), 0), us) @ d.grad
    vstar = float(car_problem.rhs(x[None], d.u_star[None])[0] @ d.grad)
    assert vstar == pytest.approx(d.vdot, rel=1e-9)
    clear = np.abs(vd - d.lam * vstar) > 1e-6
    member = np.array([d.contains(u) for u in us])
    assert np.array_equal(member[clear], (vd <= d.lam * vstar)[clear])
    assert 0 < member.sum() < len(us)  # the row cuts the box
    assert not d.contains(U.upper + 0.01)  # box rows


def test_u_lambda_row_is_tight_at_lambda_one(car_problem):
    with Demonstrator(car_problem, lam=1.0, processes=0) as dem:
        d = dem.query(np.array([-1.0, 0.5, -0.2, 0.4]))
    assert abs(d.A[0] @ d.u_star - d.b[0]) < 1e-9
    assert np.linalg.norm(d.A[0]) == pytest.approx(1.0)


def test_solve_failure_names_the_state(fan_problem):
    # v = -2.4 in the fan's scaled coordinates is zero airspeed: F divides by zero there.
    bad = np.array([-2.4, 0.0, 0.0, 0.0, 0.0])
    with Demonstrator(fan_problem, solver="ipopt") as dem:
        with pytest.raises(SolveFailure) as info:
            dem.query(bad)
        exc = info.value
        assert isinstance(exc, DemonstratorFailure) and exc.kind == "solve"
        assert "x = [-2.4, 0, 0, 0, 0]" in str(exc) and "ipopt" in str(exc)
        assert np.array_equal(exc.state, bad) and exc.status
        out = dem.query_batch(np.array([[0.1, 0.0, 0.0, 0.0, 0.0], bad]))
    assert isinstance(out[0], Demonstration) and isinstance(out[1], SolveFailure)


def test_a_solver_that_does_not_answer_is_replaced(fan_problem, fan_dem):
    # fatrop was measured to loop forever from this state (outside I, inside X); the
    # worker is then killed after the timeout and ipopt answers. If fatrop answers, the
    # two must agree anyway.
    x = np.array([0.24996026608846922, 1.1096021811011898, -0.9079534056697088,
                  -2.37550178893179, -0.637648719793587])
    with Demonstrator(fan_problem, timeout=1.0, processes=1) as dem:
        sol = dem.solve(x)
        again = dem.solve(np.full(5, 0.1))  # the pool still works afterwards
    with Demonstrator(fan_problem, solver="ipopt") as ref:
        assert sol.value == pytest.approx(ref.solve(x).value, rel=1e-6)
    assert again.value == pytest.approx(fan_dem.solve(np.full(5, 0.1)).value, rel=1e-8)


def test_no_decrease_is_reported_not_turned_into_a_constraint(car_problem, car_dem):
    with pytest.raises(NoDecrease) as info:
        car_dem.query(CAR_NO_DECREASE)
    exc = info.value
    assert exc.kind == "no_decrease" and "D2" in str(exc) and "-1.54027" in str(exc)
    assert exc.vdot > 0
    F = car_problem.rhs(CAR_NO_DECREASE[None], exc.u_star[None])[0]
    assert exc.vdot == pytest.approx(float(F @ exc.grad), rel=1e-9)
    sol = car_dem.solve(CAR_NO_DECREASE)  # the MPC itself is fine there
    assert sol.value == pytest.approx(exc.value)
    out = car_dem.query_batch(np.vstack([CAR_NO_DECREASE, np.zeros(4) + 0.5]))
    assert isinstance(out[0], NoDecrease) and isinstance(out[1], Demonstration)


def test_not_input_affine_is_refused():
    x, u = sp.symbols("x u", real=True)
    p = Problem(name="sq", states=(x,), inputs=(u,), dynamics=(-x + u**2,),
                domain=Box.symmetric(2.0, 1), input_box=Box((-1.0,), (1.0,)),
                initial_set=Box.symmetric(1.0, 1), goal_set=Box.symmetric(0.1, 1),
                horizon=5.0, mpc=MPCSettings((1, 1), (1,), 0.1, 5))
    with pytest.raises(BadInput, match="affine in the inputs"):
        Demonstrator(p)


def test_bad_states_are_bad_input(car_dem):
    with pytest.raises(BadInput, match="4 entries"):
        car_dem.query([1.0, 2.0])
    with pytest.raises(BadInput, match="not finite"):
        car_dem.query([np.nan, 0, 0, 0])


def test_closed_loop_from_a_corner_reaches_goal(car_problem, car_dem):
    corner = car_problem.initial_set.corners()[0]  # warm starts turned the car round here
    tr = car_dem.trajectory(corner)
    k = len(tr.inputs)
    assert tr.reached_goal and tr.stop == "goal" and tr.decreasing
    assert tr.states.shape == (k + 1, 4) and tr.values.shape == (k + 1,)
    assert tr.inputs.shape == (k, 2) and car_problem.input_box.contains(tr.inputs).all()
    assert car_problem.goal_set.contains(tr.states[-1])
    assert tr.values[0] == pytest.approx(car_dem.solve(corner).value)
    both = car_dem.trajectories(np.vstack([corner, np.zeros(4) + 0.5]))
    assert np.allclose(both[0].states, tr.states) and both[1].reached_goal
    short = car_dem.trajectory(corner, steps=3)
    assert short.stop == "steps" and len(short.inputs) == 3 and not short.reached_goal


def test_warm_start_matches_cold_on_an_ordinary_run(car_dem):
    d0 = car_dem.query(np.array([0.5, 0.2, -0.1, 0.1]))
    x1 = np.array(car_dem._plant(d0.x, d0.u_star)).ravel()
    warm, cold = car_dem.query(x1, warm=d0), car_dem.query(x1)
    assert warm.value == pytest.approx(cold.value, rel=1e-8)
    u, v = car_dem.optimal_inputs(x1)
    assert v == pytest.approx(cold.value) and np.allclose(u, cold.u_star, atol=1e-6)


@pytest.mark.parametrize("which", ["car", "fan"])
def test_lqr_solves_its_riccati_equation_and_stabilises(which, car_problem, fan_problem):
    P = car_problem if which == "car" else fan_problem
    A, B = P.linearization()
    h = P.mpc.step
    c = lqr_design(P)
    assert c.residual < 1e-9 and np.all(c.closed_loop_eigenvalues.real < 0) and c.stable
    d = lqr_design(P, discrete_step=h)
    assert d.residual < 1e-9 and np.all(np.abs(d.closed_loop_eigenvalues) < 1)
    from scipy.signal import cont2discrete

    Ad, Bd, *_ = cont2discrete((A, B, np.eye(P.n), np.zeros((P.n, P.m))), h, method="zoh")
    assert np.allclose(zoh(A, B, h)[0], Ad) and np.allclose(zoh(A, B, h)[1], Bd)
    assert np.allclose(lqr_gain(P), c.K)
    pol = lqr_policy(P)
    assert np.allclose(pol.theta, np.hstack([np.zeros((P.m, 1)), -c.K]))  # equilibrium 0
    # The saturated policy on the linearisation decays from small states.
    x = np.random.default_rng(0).uniform(-0.05, 0.05, size=(20, P.n))
    x0 = x.copy()
    for _ in range(4000):
        x = x + 0.005 * (x @ A.T + pol(x) @ B.T)
    assert np.abs(x).max() < 1e-3 * np.abs(x0).max()
    runs = simulate_policy(lqr_policy(P, discrete_step=h), x0, sample=h, hold=h,
                           horizon=P.horizon)
    assert runs.reached.all()  # and on the nonlinear plant, sampled as designed


def test_health_check_report(car_problem):
    from fpl_verify.commands.demonstrate import format_report, health_check

    rep = health_check(car_problem, samples=0, lqr_samples=0)
    assert rep["runs"] == rep["corners"] == 16
    assert rep["passed"] and rep["mpc_reached"] == 16 and rep["mpc_decreasing"] == 16
    corner0 = next(r for r in rep["run_details"] if r["label"] == "corner 0")
    v = corner0["first_d2_violation"]  # the corner itself: gradV*.F(x, u*) > 0
    assert v["step"] == 0 and v["state"] == [-2.0, -2.0, -1.0, -1.0] and v["vdot"] > 0
    assert rep["d2_violations"] >= 2 and rep["runs_with_d2_violations"] >= 2
    held = next(L for L in rep["lqr"] if "held" in L["name"])
    assert held["reached"] < 16  # the continuous gain held for 0.2 s fails from corners
    text = format_report(rep)
    assert "PASSED" in text and "D2" in text and "16/16" in text
    json.dumps(rep)


def test_cli_query_and_check(examples_dir, capsys):
    from fpl_verify.cli import main

    car = str(examples_dir / "car.json")
    assert main(["demonstrate", car, "--x0", "1,", "-0.5", "0.3", "-0.2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["A"]) == 5 and out["d2"] and out["vdot"] < 0
    assert main(["demonstrate", car, "--x0", *map(str, CAR_NO_DECREASE)]) == 2
    assert "D2 fails" in capsys.readouterr().out
    assert main(["demonstrate", car, "--x0", "1", "2"]) == 3
    assert main(["demonstrate", car]) == 3
    assert main(["demonstrate", car, "--check", "--samples", "2", "--lqr-samples", "0",
                 "--json", "--quiet"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["runs"] == 18 and rep["mpc_reached"] == 18


@pytest.mark.parametrize("solver", ["ipopt", "sqpmethod"])
def test_every_solver_finds_the_same_optimum(solver, car_problem, car_dem):
    X = car_problem.initial_set.sample(np.random.default_rng(3), 4)
    with Demonstrator(car_problem, solver=solver, processes=0) as dem:
        for x in X:
            a, b = dem.solve(x), car_dem.solve(x)
            assert a.value == pytest.approx(b.value, rel=1e-6)
            assert np.allclose(a.grad, b.grad, rtol=1e-4, atol=1e-6)
