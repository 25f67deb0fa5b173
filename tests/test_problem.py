"""Problem construction checks, compilation, the examples and the basis."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp

from fpl_verify.basis import Basis, Policy, monomial_exponents
from fpl_verify.errors import BadInput
from fpl_verify.problem import Box, MPCSettings, Problem

x1, x2, u = sp.symbols("x1 x2 u", real=True)


def _problem(**overrides):
    kw = dict(
        name="t",
        states=(x1, x2),
        inputs=(u,),
        dynamics=(x2, -x1 + u),
        domain=Box.symmetric(3.0, 2),
        input_box=Box((-1.0,), (1.0,)),
        initial_set=Box.symmetric(1.0, 2),
        goal_set=Box.symmetric(0.1, 2),
        horizon=5.0,
        mpc=MPCSettings((1, 1, 1), (1, 1), 0.1, 5),
    )
    kw.update(overrides)
    return Problem(**kw)


@pytest.mark.parametrize(
    "overrides, path, fragment",
    [
        (dict(dynamics=(x2,)), "$.dynamics", "1 equations for 2 states"),
        (dict(dynamics=(x2, sp.Symbol("k") * x1)), "$.dynamics.x2", "undeclared symbol(s) k"),
        (dict(initial_set=Box.symmetric(4.0, 2)), "$.initial_set", "not inside the domain"),
        (dict(goal_set=Box((2.5, 2.5), (3.5, 3.5))), "$.goal_set", "not inside the domain"),
        (dict(goal_set=Box((0.5, 0.5), (0.6, 0.6))), "$.equilibrium", "not in the goal set"),
        (dict(input_box=Box.symmetric(1.0, 2)), "$.input_box", "dimension 2, expected 1"),
        (dict(mpc=MPCSettings((1, 1), (1, 1), 0.1, 5)), "$.mpc.stage_weights", "m + n = 3"),
        (dict(horizon=-1.0), "$.horizon", "positive"),
        (dict(inputs=(x1,), dynamics=(x2, -x1)), "$.states", "distinct"),
    ],
)
def test_checked_on_construction(overrides, path, fragment):
    with pytest.raises(BadInput) as info:
        _problem(**overrides)
    assert info.value.path == path
    assert fragment in str(info.value)


def test_empty_box_refused():
    with pytest.raises(BadInput, match="empty box"):
        Box((0.0, 1.0), (1.0, 0.5))
    with pytest.raises(BadInput, match="finite"):
        Box((0.0,), (float("nan"),))


def test_rhs_batches_and_casadi_agree():
    p = _problem()
    rng = np.random.default_rng(1)
    X, U = p.domain.sample(rng, 50), p.input_box.sample(rng, 50)
    np.testing.assert_allclose(p.rhs(X, U), np.c_[X[:, 1], -X[:, 0] + U[:, 0]])
    F = p.casadi_rhs
    for i in range(5):
        np.testing.assert_allclose(np.array(F(X[i], U[i])).ravel(), p.rhs(X[i:i + 1], U[i:i + 1])[0])


def test_examples_python_and_json_compile_to_the_same_dynamics(car_problem, fan_problem,
                                                               duffing_problem):
    from conftest import load_example

    car, ducted_fan, duffing = (load_example(n) for n in ("car", "ducted_fan", "duffing"))
    rng = np.random.default_rng(2)
    for from_json, module in ((car_problem, car), (fan_problem, ducted_fan),
                              (duffing_problem, duffing)):
        from_py = module.make_problem()
        X = from_json.domain.sample(rng, 200) * 0.9
        U = from_json.input_box.sample(rng, 200)
        np.testing.assert_allclose(from_json.rhs(X, U), from_py.rhs(X, U), rtol=1e-12, atol=1e-12)
        for field in ("domain", "input_box", "initial_set", "goal_set", "mpc", "learning"):
            assert getattr(from_json, field) == getattr(from_py, field), field
        assert from_json.horizon == from_py.horizon


def test_car_cars_parameter():
    from conftest import load_example

    car = load_example("car")

    p4 = car.make_problem(4)
    assert (p4.n, p4.m) == (16, 8)
    assert len(p4.mpc.stage_weights) == 24
    X = p4.domain.sample(np.random.default_rng(3), 10) * 0.5
    U = p4.input_box.sample(np.random.default_rng(4), 10)
    one = car.make_problem(1)
    full = p4.rhs(X, U)
    for i in range(4):
        np.testing.assert_allclose(full[:, 4 * i:4 * i + 4],
                                   one.rhs(X[:, 4 * i:4 * i + 4], U[:, 2 * i:2 * i + 2]))


def test_car_linearisation_is_controllable(car_problem):
    A, B = car_problem.linearization()
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(4)])
    assert np.linalg.matrix_rank(ctrb) == 4


def test_ducted_fan_trim_is_an_equilibrium(fan_problem):
    r = fan_problem.rhs(np.zeros((1, 5)), np.zeros((1, 2)))
    assert np.abs(r).max() < 1e-12
    # and in physical coordinates, at the paper's trim
    c = fan_problem.coordinates
    phys = fan_problem.dynamics
    sub = dict(zip(fan_problem.states, c.state_shift)) | dict(zip(fan_problem.inputs, c.input_shift))
    assert max(abs(float(e.xreplace(sub))) for e in phys) < 1e-12
    assert fan_problem.not_input_affine is None


def test_not_input_affine_detected():
    p = _problem(dynamics=(x2, -x1 + u**2))
    assert "not affine" in p.not_input_affine


def test_monomial_counts():
    assert len(monomial_exponents(7, 2)) == 36  # the ducted fan basis (paper)
    assert len(monomial_exponents(4, 1)) == 5
    assert len(monomial_exponents(4, 1, constant=False)) == 4


def test_policy_saturates_and_matches_expressions(fan_problem):
    basis = Basis.default(fan_problem)
    assert basis.size == 36
    rng = np.random.default_rng(5)
    theta = rng.normal(size=(2, 36))
    pol = Policy(fan_problem, basis, theta)
    X = fan_problem.initial_set.sample(rng, 20)
    U = pol(X)
    assert np.all(U <= 1) and np.all(U >= -1)
    exprs = pol.expressions()
    for i in range(3):
        sub = dict(zip(fan_problem.states, X[i]))
        np.testing.assert_allclose([float(e.xreplace(sub)) for e in exprs], U[i], rtol=1e-9)
    # block features reproduce Theta phi(x)
    Phi = basis.block_features(X[0], 2)
    np.testing.assert_allclose(Phi @ pol.flat, pol.raw(X[:1])[0])


def test_policy_theta_shape_checked(car_problem):
    with pytest.raises(BadInput, match="theta has shape"):
        Policy(car_problem, Basis.affine(car_problem), np.zeros((3, 5)))
