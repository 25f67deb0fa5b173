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


# --- soundness issue 10, class 1: the model must not change before it is verified ----------
# (end-to-end: problem -> closed loop -> certificate obligations -> backends -> CLI)

from dataclasses import replace  # noqa: E402

from fpl_verify.solvers import available_backends  # noqa: E402
from fpl_verify.solvers.query import UNSAT  # noqa: E402

from fpl_verify.certificate import VERIFIED, Certificate  # noqa: E402
from fpl_verify.problem import Box  # noqa: E402
from fpl_verify.verifier import check_certificate  # noqa: E402

SMT = [b for b in ("z3", "cvc5") if available_backends()[b][0]]

# 1-D plant x' = c - x + u in physical units, working coordinates z = s (x - x0),
# w = u - u0, with x0 (or u0) a number within 1e-8..1e-17 of the simple constant c (a
# rounding of it, which sympy's nsimplify snapped back to c). The policy is w = 0. Then
# z' = s (c - x0 + u0) - z: the equilibrium sits at delta = s (c - x0 + u0), made about
# 1e-3..1e-2 by the scale s, outside G = [-5e-4, 5e-4], and I lies beyond it: no trace
# ever reaches G. V = z^2 with c_in = 2e-7 (inside G), c_out = 1.5 proves the SNAPPED
# system z' = -z; on the true one the decrease fails near the inner level.

NEAR = [  # (id, c as the dynamics spell it, x0 or u0, scale, which shift)
    ("10.0000001 for 10", "10", "10.0000001", 1e4, "state"),
    ("0.33333333 for 1/3", "1/3", "0.33333333", 1e6, "state"),
    ("e to 16 digits", "exp(1)", "2.718281828459045", 1e13, "state"),
    ("pi to 15 digits", "pi", "3.14159265358979", 1e12, "state"),
    ("1/7 to 17 digits", "1/7", repr(1 / 7), 1e15, "state"),
    ("input 0.33333333 for 1/3", "-1/3", "0.33333333", 1e6, "input"),
    ("input 10.0000001 for 10", "-10", "10.0000001", 1e4, "input"),
]


def _near_problem(c: str, shift: str, scale: float, which: str, I_side: int | None = None):
    import json

    import sympy as sp

    from fpl_verify.expr import exact_value, parse

    x0, u0 = (float(shift), 0.0) if which == "state" else (0.0, float(shift))
    delta = scale * (parse(c, {}) - exact_value(x0) + exact_value(u0))
    side = I_side if I_side is not None else (1 if sp.N(delta, 30) > 0 else -1)
    d = {"format": "fpl-verify/problem/1", "name": "near-simple", "states": ["x"],
         "inputs": ["u"], "dynamics": {"x": f"{c} - x + u"},
         "coordinates": {"state_shift": [x0], "state_scale": [scale], "input_shift": [u0]},
         "domain": {"lo": [-2], "hi": [2]}, "input_box": {"lo": [-1], "hi": [1]},
         "initial_set": {"lo": [0.5] if side > 0 else [-1], "hi": [1] if side > 0 else [-0.5]},
         "goal_set": {"lo": [-5e-4], "hi": [5e-4]}, "horizon": 20,
         "mpc": {"stage_weights": [1, 1], "terminal_weights": [1], "step": 0.1, "horizon": 10}}
    return json.loads(json.dumps(d)), delta


def _near_case(d, rate: float = 0.0):
    from fpl_verify.basis import Basis, Policy
    from fpl_verify.files import problem_from_dict

    problem = problem_from_dict(d)
    policy = Policy(problem, Basis.affine(problem), np.array([[0.0, 0.0]]))
    cert = Certificate.quadratic(problem.states, np.array([[1.0]]), (0.0,),
                                 Box((-1.3,), (1.3,)), 2e-7, 1.5, 1e-7, "hand", rate=rate)
    return problem, policy, cert


@pytest.mark.parametrize("name, c, shift, scale, which", NEAR, ids=[n[0] for n in NEAR])
def test_near_simple_shift_is_not_snapped(name, c, shift, scale, which):
    import sympy as sp

    from fpl_verify.expr import exact_value, parse

    d, delta = _near_problem(c, shift, scale, which)
    assert 9e-4 <= abs(float(sp.N(delta, 30))) <= 1e-2  # the true equilibrium is outside G
    problem, policy, cert = _near_case(d)
    (z,), (w,) = problem.states, problem.inputs
    # the working dynamics are the exact-double substitution, nothing snapped
    x0, u0 = (float(shift), 0.0) if which == "state" else (0.0, float(shift))
    s = exact_value(scale)
    F = parse(f"{c} - x + u", {"x": z, "u": w})
    want = s * F.xreplace({z: exact_value(x0) + z / s, w: exact_value(u0) + w})
    assert sp.expand(problem.f[0] - want) == 0
    assert sp.expand(problem.f[0] - (delta - z + s * w)) == 0
    assert sp.N(problem.f[0].xreplace({z: 0, w: 0}), 30) != 0  # 0 is no equilibrium
    # codac (and z3 where the model is polynomial) never proves the false claim
    for backend in ["codac"] + (["z3"] if "z3" in SMT and not problem.f[0].has(sp.pi, sp.E)
                                else []):
        r = check_certificate(cert, policy, backend=backend, timeout=20)
        assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by {backend}"
        assert any(x.status != UNSAT for x in r.results if x.kind == "decrease")


@pytest.mark.parametrize("shift", ["10.0000001", "0.33333333", repr(1 / 7)])
def test_near_simple_twin_with_the_true_equilibrium_verifies(shift):
    """The valid twin: the dynamics spell the same number as the shift, so z' = -z
    exactly, and the same certificate is VERIFIED (the wrong cases fail only through the
    true equilibrium)."""
    d, delta = _near_problem(shift, shift, 1e6, "state", I_side=-1)
    assert delta == 0
    # V = z^2, V' = -2 V: the rate form (rate 1) proves G within ln(1.5e7) = 16.5 s < T = 20
    problem, policy, cert = _near_case(d, rate=1.0)
    for backend in ["codac"] + (["z3"] if "z3" in SMT else []):
        r = check_certificate(cert, policy, backend=backend, timeout=20)
        assert r.verdict == VERIFIED, [x.describe() for x in r.failures()]


def test_near_simple_shift_not_verified_from_files(tmp_path, capsys):
    """The same attack through the files: `recheck` of a certificate claiming VERIFIED,
    and `check --lyapunov`, never say VERIFIED."""
    import json

    from fpl_verify.cli import main
    from fpl_verify.files import problem_to_dict, save_policy, sha256_file, sha256_json

    d, _ = _near_problem("10", "10.0000001", 1e4, "state")
    (tmp_path / "p.json").write_text(json.dumps(d))
    problem, policy, cert = _near_case(d)
    save_policy(policy, tmp_path / "pol.json", problem_ref=tmp_path / "p.json")
    forged = check_certificate(cert, policy, backend="codac", timeout=20)
    forged = forged.with_results([replace(r, status=UNSAT) for r in forged.results],
                                 backend="codac", backend_version="?", delta=1e-3, timeout=20)
    forged = forged.bound_to("pol.json", sha256_file(tmp_path / "pol.json"),
                             sha256_json(problem_to_dict(policy.problem)))
    forged.save(tmp_path / "c.json")
    assert json.loads((tmp_path / "c.json").read_text())["verdict"] == VERIFIED  # the claim
    assert main(["recheck", str(tmp_path / "c.json")]) != 0
    assert "NOT VERIFIED" in capsys.readouterr().out
    code = main(["check", str(tmp_path / "pol.json"), "--lyapunov", "x^2", "--samples", "0",
                 "--searches", "0", "--timeout", "20"])
    assert code != 0
    assert "VERIFIED" not in capsys.readouterr().out.replace("NOT VERIFIED", "")


@pytest.mark.parametrize("scale, shift, ushift", [
    ("0.33333333", "10.0000001", "2.718281828459045"),
    ("2.718281828459045", "3.14159265358979", repr(1 / 7)),
    ("3.14159265358979", "0.1", "0.33333333"),
    (repr(1 / 7), "1e-12", "10.0000001"),
])
def test_scales_and_shifts_enter_as_exact_doubles(scale, shift, ushift):
    """Nonlinear dynamics (the scale does not cancel): the working-coordinate f is the
    exact-double substitution, and differs from what snapping would give."""
    import json

    from fpl_verify.expr import exact_value
    from fpl_verify.files import problem_from_dict

    d = {"format": "fpl-verify/problem/1", "name": "scaled", "states": ["x"], "inputs": ["u"],
         "dynamics": {"x": "x^2/10 - x + sin(x) + u*x"},
         "coordinates": {"state_shift": [float(shift)], "state_scale": [float(scale)],
                         "input_shift": [float(ushift)]},
         "domain": {"lo": [-2], "hi": [2]}, "input_box": {"lo": [-1], "hi": [1]},
         "initial_set": {"lo": [-1], "hi": [1]}, "goal_set": {"lo": [-0.5], "hi": [0.5]},
         "horizon": 5, "mpc": {"stage_weights": [1, 1], "terminal_weights": [1], "step": 0.1,
                              "horizon": 10}}
    problem = problem_from_dict(json.loads(json.dumps(d)))
    (z,), (w,) = problem.states, problem.inputs
    s, x0, u0 = (exact_value(float(t)) for t in (scale, shift, ushift))
    F = problem.dynamics[0]
    want = s * F.xreplace({z: x0 + z / s, w: u0 + w})
    assert sp.expand(problem.f[0] - want) == 0
    snapped = sp.nsimplify(float(scale)) * F.xreplace(
        {z: sp.nsimplify(float(shift)) + z / sp.nsimplify(float(scale)),
         w: sp.nsimplify(float(ushift)) + w})
    assert sp.expand(problem.f[0] - snapped) != 0
    # and the numeric right-hand side agrees with the exact one
    val = float(want.xreplace({z: sp.Rational(1, 4), w: sp.Rational(1, 8)}).evalf(30))
    assert problem.rhs(np.array([[0.25]]), np.array([[0.125]]))[0, 0] == pytest.approx(val)


def test_working_dynamics_beyond_the_double_range_refused(examples_dir, tmp_path, capsys):
    import json

    from fpl_verify import cli

    d = json.loads((examples_dir / "duffing.json").read_text())
    d["coordinates"] = {"state_shift": [0, 0], "state_scale": [1e200, 1], "input_shift": [0]}
    d["dynamics"]["x1"] = "x2 + 1e200"  # z1' = 1e200 (x2 + 1e200): a constant of 1e400
    f = tmp_path / "p.json"
    f.write_text(json.dumps(d))
    assert cli.main(["validate", str(f)]) == 3
    err = capsys.readouterr().err
    assert str(f) in err and "$.coordinates" in err and "beyond the double range" in err
    d["dynamics"]["x1"] = "x2 + 1e100"  # 1e300: within range, accepted
    f.write_text(json.dumps(d))
    assert cli.main(["validate", str(f)]) == 0
