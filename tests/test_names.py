"""User names never collide with internal ones (soundness issue 10, class 4).

A file may name its states, inputs and constants with any identifier the grammar
allows, including the names the toolkit's own machinery uses or prints: the reach
chord slopes (``_lambda0``), the certificate shell's variables (``_z0``, ``_s``), the
numba kernels' placeholders and locals (``x_0``, ``t_0``, ``out``, ``math``, ...),
what lambdify prints for exp(1) (``e``), sympy's own constants (``E``, ``I``, ``oo``),
Python keywords and builtins, SMT-LIB's reserved words, the backends' positional names
(``x0``, ``x1``). Each model here is a small duffing-like system (with exp(1) in it)
whose names are such a set; every computation on it must give the numbers of the same
model with innocent names (x1, x2, u, k), and no verdict may differ.
"""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest
import sympy as sp

from fpl_verify.basis import Basis, Policy
from fpl_verify.errors import BadInput
from fpl_verify.files import problem_from_dict, save_policy

HAVE_CVC5 = importlib.util.find_spec("cvc5") is not None  # (an optional backend)
INNOCENT = ("x1", "x2", "u", "k")
# (state a, state b, input, constant): each set shadows something internal
SHADOWS = [
    ("e", "E", "I", "S"),  # lambdify prints exp(1) as e; sympy's E, I, S
    ("E", "e", "N", "Q"),
    ("_lambda0", "_lambda1", "lambda", "gamma"),  # reach's chord slopes; keywords
    ("_lambda1", "_lambda0", "beta", "Lambda"),
    ("_z0", "_s", "z0", "s"),  # the certificate shell's variables
    ("s", "_z1", "_z0", "z1"),
    ("x_1", "x_0", "u_0", "t_0"),  # the kernels' placeholders, swapped, and cse temps
    ("t_0", "t_1", "x_0", "u_0"),
    ("out", "math", "numba", "np"),  # names of the generated kernel module
    ("X", "U", "prange", "i"),
    ("phi", "theta", "kernel", "rhs_into"),
    ("x1", "x0", "x2", "x3"),  # the backends' positional names, shifted
    ("sum", "range", "len", "float"),  # Python builtins
    ("int", "None", "def", "class"),  # keywords and constants of Python
    ("numpy", "builtins", "__builtins__", "_lambdifygenerated"),  # lambdify's namespace
    ("Dummy_0", "_Dummy_1", "Dummy", "dummy"),  # what lambdify prints for its Dummies
    ("ite", "let", "fpl_pi1", "fpl_t1"),  # SMT-LIB reserved words, our auxiliary names
    ("v_ite_0", "ite", "assert", "Real"),  # a renamed reserved word, and what it becomes
    ("oo", "nan", "zoo", "O"),  # sympy's infinities
]
IDS = ["-".join(s) for s in SHADOWS]
THETA = np.array([[0.0, -2.75, -2.75]])  # u = sat(-2.75 (a + b)): saturates near I's corners


def model(names=INNOCENT, dynamics: str | None = None) -> dict:
    """A softening duffing oscillator with exp(1) and a constant, its names ``names``."""
    a, b, u, k = names
    if dynamics is None:
        dynamics = "{a} - {k}*{a}^3 + {u}*exp(1)/2.718281828459045 + sin({b})/50"
    return {
        "format": "fpl-verify/problem/1",
        "name": "shadow",
        "states": [a, b],
        "inputs": [u],
        "constants": {k: "1/10"},
        "dynamics": {a: b, b: dynamics.format(a=a, b=b, u=u, k=k)},
        "domain": {"lo": [-3, -3], "hi": [3, 3]},
        "input_box": {"lo": [-4], "hi": [4]},
        "initial_set": {"lo": [-1, -1], "hi": [1, 1]},
        "goal_set": {"lo": [-0.2, -0.2], "hi": [0.2, 0.2]},
        "horizon": 10,
        "mpc": {"stage_weights": [0.5, 1, 1], "terminal_weights": [10, 10], "step": 0.2,
                "horizon": 10},
        "basis": "affine",
    }


def policy_of(names=INNOCENT, theta=THETA, **kw) -> Policy:
    p = problem_from_dict(model(names, **kw))
    return Policy(p, Basis.affine(p), np.asarray(theta, float))


def same(a, b):
    np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-12,
                               atol=1e-12)


RNG = np.random.default_rng(7)
POINTS = RNG.uniform(-3, 3, (64, 2))
INPUTS = RNG.uniform(-4, 4, (64, 1))


@pytest.fixture(scope="module")
def innocent():
    return policy_of()


@pytest.mark.parametrize("names", SHADOWS, ids=IDS)
def test_rhs_basis_and_casadi_are_those_of_the_innocent_model(names, innocent):
    pol = policy_of(names)
    p, q = pol.problem, innocent.problem
    assert [s.name for s in p.states] == list(names[:2])
    same(p.rhs(POINTS, INPUTS), q.rhs(POINTS, INPUTS))
    same(pol.raw(POINTS), innocent.raw(POINTS))
    same(pol(POINTS), innocent(POINTS))
    for x, w in zip(POINTS[:8], INPUTS[:8]):
        same(np.array(p.casadi_rhs(x, w)).ravel(), np.array(q.casadi_rhs(x, w)).ravel())
    # the exact dynamics are the innocent ones with the symbols renamed
    ren = dict(zip(p.states + p.inputs, q.states + q.inputs))
    assert tuple(e.xreplace(ren) for e in p.f) == q.f
    assert p.linearization()[0].tolist() == q.linearization()[0].tolist()


@pytest.mark.parametrize("names", SHADOWS, ids=IDS)
def test_generated_kernel_source_computes_the_innocent_model(names, innocent):
    """The numba kernels' functions (run here as plain Python: the same source)."""
    from fpl_verify.simulate import generated_function, generated_source

    p, q = policy_of(names).problem, innocent.problem
    # the code is printed from placeholders only: the very text of the innocent model's
    src = generated_source("rhs_into", [("x", p.states), ("u", p.inputs)], p.f)
    assert src == generated_source("rhs_into", [("x", q.states), ("u", q.inputs)], q.f)
    fp = generated_function("rhs_into", [("x", p.states), ("u", p.inputs)], p.f)
    fq = generated_function("rhs_into", [("x", q.states), ("u", q.inputs)], q.f)
    for x, w in zip(POINTS, INPUTS):
        a, b = np.zeros(2), np.zeros(2)
        fp(x, w, a)
        fq(x, w, b)
        same(a, b)
        same(a, q.rhs(x[None], w[None])[0])


@pytest.mark.parametrize("names", SHADOWS, ids=IDS)
def test_simulated_traces_are_those_of_the_innocent_model(names, innocent):
    from fpl_verify.simulate import batch_simulate, simulate

    pol = policy_of(names)
    for x0 in ([0.9, -0.8], [-1.0, 1.0], [0.3, 0.7]):
        a, b = simulate(pol, x0), simulate(innocent, x0)
        same(a.states, b.states)
        same(a.inputs, b.inputs)
        assert (a.reached_goal_at, a.left_domain_at) == (b.reached_goal_at, b.left_domain_at)
    X0 = pol.problem.initial_set.corners()
    a = batch_simulate(pol, X0, backend="numpy")
    b = batch_simulate(innocent, X0, backend="numpy")
    assert a.status.tolist() == b.status.tolist() and a.steps.tolist() == b.steps.tolist()
    same(a.cost, b.cost)


@pytest.mark.parametrize("names", [("e", "E", "I", "S"), ("x_1", "x_0", "u_0", "t_0"),
                                   ("out", "math", "numba", "np")],
                         ids=["e-E", "placeholders", "module-names"])
def test_numba_kernel_runs_the_innocent_model(names, innocent):
    from fpl_verify.simulate import batch_simulate

    pol = policy_of(names)
    X0 = np.vstack([pol.problem.initial_set.corners(), RNG.uniform(-1, 1, (12, 2))])
    a = batch_simulate(pol, X0, backend="numba")
    b = batch_simulate(innocent, X0, backend="numba")
    c = batch_simulate(innocent, X0, backend="numpy")
    assert a.status.tolist() == b.status.tolist() == c.status.tolist()
    assert a.steps.tolist() == b.steps.tolist()
    same(a.cost, b.cost)


def test_fpl_verify_simulate_with_a_state_named_e(tmp_path, innocent, capsys):
    """The reported instance: ``e`` and exp(1) in one model, through the command."""
    from fpl_verify.cli import main

    out = {}
    for tag, pol in (("e", policy_of(("e", "E", "I", "S"))), ("x", innocent)):
        path = tmp_path / f"{tag}.policy.json"
        save_policy(pol, path)
        assert main(["simulate", str(path), "--x0", "0.9,-0.8", "--json"]) in (0, 1)
        out[tag] = json.loads(capsys.readouterr().out)
    a, b = out["e"], out["x"]
    assert a["step"] == b["step"]
    for key in a:
        if isinstance(a[key], list) and a[key] and isinstance(a[key][0], (list, float)):
            same(a[key], b[key])


@pytest.mark.parametrize("names", [("_lambda0", "_lambda1", "lambda", "gamma"),
                                   ("_lambda1", "_lambda0", "beta", "Lambda"),
                                   ("x1", "x0", "x2", "x3")],
                         ids=["lambda01", "lambda10", "x1-x0"])
def test_reach_integrates_the_innocent_model(names, innocent):
    """The chord slopes of reach's surrogate were Symbols named _lambda0.. (the reported
    instance): a state of that name was read as the slope."""
    from fpl_verify import reach

    pol = policy_of(names)
    runs = []
    for policy in (pol, innocent):
        loop = reach.ClosedLoop.of(policy)
        rec: list = []
        pr = policy.problem
        reach.integrate(loop, [0.55, 0.55], [0.75, 0.75], goal=pr.goal_set,
                        domain=pr.domain, horizon=1.5, record=rec)
        runs.append(rec)
    a, b = runs
    assert len(a) == len(b) and a
    assert {r[4] for r in a} >= {"kink"}  # the surrogate (chord slopes) was used
    for ra, rb in zip(a, b):
        assert ra[4] == rb[4]
        same(ra[1], rb[1])
        same(ra[2], rb[2])


@pytest.mark.parametrize("theta", [THETA, THETA * np.array([[1, -1, 1]])],
                         ids=["correct", "one-gain-flipped"])
def test_reach_verdicts_are_the_innocent_ones(theta):
    from fpl_verify import reach

    correct = theta is THETA
    verdicts = [reach.prove(policy_of(names, theta), workers=1,
                            max_seconds=60 if correct else 5, max_leaves=64).verdict
                for names in (INNOCENT, ("_lambda0", "_lambda1", "lambda", "gamma"))]
    assert (verdicts[0] == reach.VERIFIED) == correct
    assert (verdicts[1] == reach.VERIFIED) == correct


@pytest.mark.parametrize("names", [("_z0", "_s", "z0", "s"), ("s", "_z1", "_z0", "z1"),
                                   ("x1", "x0", "x2", "x3"), ("ite", "let", "fpl_pi1", "e")],
                         ids=["z0-s", "s-z1", "x1-x0", "smtlib"])
@pytest.mark.parametrize("theta", [THETA, THETA * np.array([[1, -1, 1]]), THETA * 0.01],
                         ids=["correct", "one-gain-flipped", "gains-scaled-0.01"])
def test_verify_verdicts_are_the_innocent_ones(names, theta):
    """The Lyapunov verifier (shell variables z, s; positional solver variables)."""
    from fpl_verify.verifier import VERIFIED, verify

    a = verify(policy_of(names, theta), workers=1)
    b = verify(policy_of(INNOCENT, theta), workers=1)
    assert a.verdict == b.verdict, (a.reason, b.reason)
    assert (a.verdict == VERIFIED) == (theta is THETA)
    if a.certificate is not None and b.certificate is not None:
        assert [r.status for r in a.certificate.results] == \
            [r.status for r in b.certificate.results]


@pytest.mark.parametrize("names", SHADOWS, ids=IDS)
def test_certificates_evaluate_and_round_trip(names, innocent):
    from fpl_verify.certificate import Certificate, certificate_from_dict
    from fpl_verify.expr import parse, to_text
    from fpl_verify.problem import Box
    from fpl_verify.verifier import derivative_fn

    pol = policy_of(names)
    P, c = np.array([[2.0, 0.5], [0.5, 1.0]]), (0.01, -0.02)
    box = Box((-2.0, -2.0), (2.0, 2.0))
    certs = [Certificate.quadratic(x.problem.states, P, c, box, 0.01, 1.5, 0.001)
             for x in (pol, innocent)]
    same(certs[0].value(POINTS), certs[1].value(POINTS))
    same(derivative_fn(pol, certs[0].V)(POINTS), derivative_fn(innocent, certs[1].V)(POINTS))
    for cert in certs:
        syms = {s.name: s for s in cert.states}
        assert parse(to_text(cert.V), syms) == cert.V
        back = certificate_from_dict(json.loads(json.dumps(cert.to_dict())))
        assert back.V == cert.V and back.states == cert.states


def _solver_answers(names) -> list[str]:
    """z3's answers (on the exported SMT-LIB text, and through the backend), codac's and
    cvc5's to every obligation of a quadratic certificate, shell queries included."""
    import z3
    from fpl_verify.solvers import get_backend
    from fpl_verify.solvers.smtlib import to_smt2

    from fpl_verify.certificate import Certificate, policy_obligations
    from fpl_verify.problem import Box

    pol = policy_of(names, dynamics="{a} - {k}*{a}^3 + {u}")  # polynomial: z3 takes all
    P, c = np.array([[2.0, 0.5], [0.5, 1.0]]), (0.0, 0.0)
    box = Box((-1.5, -1.5), (1.5, 1.5))
    cert = Certificate.quadratic(pol.problem.states, P, c, box, 0.01, 1.5, 0.001)
    row = []
    for ob in policy_obligations(cert, pol):
        for q in (ob.query, ob.shell_query):
            if q is not None:
                s = z3.Solver()
                s.add(z3.parse_smt2_string(to_smt2(q)))
                row.append((q.name, str(s.check()),
                            get_backend("z3").solve(q, delta=1e-3, timeout=60.0).status,
                            get_backend("codac").solve(q, delta=1e-3, timeout=60.0).status,
                            # cvc5 where it is quick (it times out on some decrease queries)
                            get_backend("cvc5").solve(q, delta=1e-3, timeout=60.0).status
                            if ob.kind != "decrease" and HAVE_CVC5 else ""))
    return row


@pytest.fixture(scope="module")
def innocent_answers():
    return _solver_answers(INNOCENT)


@pytest.mark.parametrize("names", [("_z0", "_s", "z0", "s"), ("s", "_z1", "_z0", "z1"),
                                   ("x1", "x0", "x2", "x3"), ("ite", "let", "fpl_pi1", "e"),
                                   ("v_ite_0", "ite", "assert", "Real"), ("e", "E", "I", "S")],
                         ids=["z0-s", "s-z1", "x1-x0", "ite-let", "v_ite_0-ite", "e-E"])
def test_solver_queries_answer_as_the_innocent_ones(names, innocent_answers):
    """z3, cvc5, codac (variables named by position) and the SMT-LIB export (names
    unique, reserved ones renamed): the same answers, obligation by obligation (the names in the
    obligations' labels aside)."""
    answers = _solver_answers(names)
    assert [a[1:] for a in answers] == [a[1:] for a in innocent_answers]
    assert ("sat", "candidate", "candidate", "candidate" if HAVE_CVC5 else "") in \
        [a[1:] for a in answers]  # (the start obligation: V > c_out somewhere in I)
    assert [a[1] for a in answers].count("unsat") >= 10


def test_smt2_names_are_distinct_for_symbols_sharing_a_name():
    """A user's state and an internal Dummy of the same name are two SMT-LIB symbols."""
    import z3
    from fpl_verify.solvers import get_backend
    from fpl_verify.solvers.query import CANDIDATE, UNSAT, Constraint, Query
    from fpl_verify.solvers.smtlib import to_smt2

    x = sp.Symbol("z0", real=True)
    d = sp.Dummy("z0", real=True)
    q = Query((x, d), (0, 0), (1, 1), (Constraint(x - d - 1, ">="),))  # x = 1, d = 0
    q2 = Query((x, d), (0, 0), (1, 1), (Constraint(x - d - 1, ">"),))  # no point
    for query, truth, status in ((q, z3.sat, CANDIDATE), (q2, z3.unsat, UNSAT)):
        s = z3.Solver()
        s.add(z3.parse_smt2_string(to_smt2(query)))
        assert s.check() == truth
        assert get_backend("z3").solve(query, delta=1e-3, timeout=5.0).status == status


@pytest.mark.parametrize("names", [("e", "E", "I", "S"), ("_lambda0", "lambda", "x_0", "s")],
                         ids=["e-E", "lambda"])
def test_mpc_step_is_the_innocent_one(names, innocent):
    from fpl_verify.demonstrator import Demonstrator

    x = np.array([0.8, -0.6])
    sols = []
    for pol in (policy_of(names), innocent):
        with Demonstrator(pol.problem, solver="ipopt", processes=0) as dem:
            sols.append(dem.solve(x))
    a, b = sols
    np.testing.assert_allclose(a.value, b.value, rtol=1e-8)
    np.testing.assert_allclose(a.u_star, b.u_star, rtol=1e-6, atol=1e-8)


def test_lqr_gain_is_the_innocent_one(innocent):
    from fpl_verify.falsifier import lqr_policy

    a = lqr_policy(policy_of(("e", "E", "lambda", "_lambda0")).problem)
    b = lqr_policy(innocent.problem)
    same(a.theta, b.theta)


@pytest.mark.parametrize("name", ["pi", "exp", "sin", "min", "max", "abs", "sqrt", "tanh",
                                  "1x", "x-y", "x y", "é", "", "a" * 65])
def test_names_the_grammar_cannot_mean_are_refused(name):
    d = model()
    d["states"][0] = name
    d["dynamics"] = {name: "x2", "x2": "u"}
    with pytest.raises(BadInput) as exc:
        problem_from_dict(d)
    assert str(exc.value).startswith("$.") and "\n" not in str(exc.value)


def test_python_api_names_are_checked_too():
    from dataclasses import replace

    p = policy_of().problem
    for bad in ("pi", "x y", "exp"):
        with pytest.raises(BadInput):
            replace(p, states=(sp.Symbol(bad, real=True), p.states[1]),
                    dynamics=(p.states[1], p.states[1]), basis=None)
    replace(p, states=(sp.Symbol("e", real=True), p.states[1]),  # a name it can mean
            dynamics=(p.states[1], p.states[1]), basis=None)


def test_private_symbols_equal_no_declared_symbol():
    from fpl_verify.expr import private_symbols

    zs = private_symbols("_z", 2, real=True)
    assert all(z != sp.Symbol(z.name, real=True) for z in zs)
    assert private_symbols("_z", 2, real=True) != zs  # fresh on every call
    assert math.isfinite(float(zs[0].subs(zs[0], 1)))


def test_check_recheck_and_export_with_shadowing_names(tmp_path, capsys):
    """End to end through the commands: a certificate over states named e and _s (exp(1)
    in the dynamics) is written, re-proved from its file, and exported as SMT-LIB."""
    import z3

    from fpl_verify.cli import main

    codes = {}
    for tag, names in (("shadow", ("e", "_s", "_z0", "s")), ("innocent", INNOCENT)):
        pol = policy_of(names)
        path, cert = tmp_path / f"{tag}.policy.json", tmp_path / f"{tag}.cert.json"
        save_policy(pol, path)
        a, b = names[:2]
        run = ["check", str(path), "--certificate", str(cert), "--samples", "2000",
               "--searches", "1", "--iterations", "20"]
        codes[tag] = [main(run), main(["check", "--certificate", str(cert)]),
                      main(run[:2] + ["--lyapunov", f"2*{a}^2 + {a}*{b} + {b}^2",
                                      "--samples", "2000", "--searches", "1",
                                      "--iterations", "20"])]
        d = json.loads(cert.read_text())
        assert d["states"] == [a, b]
        out = tmp_path / f"{tag}.smt"
        assert main(["export-smt2", str(path), "--certificate", str(cert), "-o", str(out)]) == 0
        index = json.loads((out / "index.json").read_text())
        for q in index["queries"]:
            if "file" in q and q["name"].startswith(("start", "wall", "goal")):
                s = z3.Solver()
                s.from_file(str(out / q["file"]))
                assert s.check() == z3.unsat, q["name"]
        capsys.readouterr()
    assert codes["shadow"] == codes["innocent"] == [0, 0, 0]


@pytest.mark.parametrize("theta", [THETA, THETA * 0.01], ids=["correct", "gains-scaled-0.01"])
def test_falsifier_finds_what_it_finds_on_the_innocent_model(theta):
    """The falsifier (numba kernel, cost function, adversarial search) on a model with a
    state named e and exp(1) in its dynamics, and shadowed kernel placeholders."""
    from fpl_verify.falsifier import falsify

    runs = [falsify(policy_of(names, theta), samples=3000, searches=1, iterations=30, seed=3)
            for names in (INNOCENT, ("e", "x_0", "u_0", "out"))]
    a, b = runs
    assert a.found == b.found == (theta is not THETA)
    assert a.simulations == b.simulations and a.step == b.step
    if a.found:
        same(a.counterexample.x0, b.counterexample.x0)
        assert a.counterexample.reason == b.counterexample.reason.replace("(e =", "(x1 =")


def test_smt2_writes_exp_1():
    """sympy evaluates exp(1) to the constant E, which the SMT-LIB writer now spells
    (export-smt2 of a model with exp(1) was an internal error)."""
    from fpl_verify.solvers.query import Constraint, Query
    from fpl_verify.solvers.smtlib import to_smt2

    x = sp.Symbol("e", real=True)
    text = to_smt2(Query((x,), (0,), (1,), (Constraint(x * sp.E - 3, ">="),)))
    assert "(exp 1.0)" in text and "(set-logic QF_NRAT)" in text
    assert "(declare-fun e " not in text  # a user's e is not a solver's e


def test_numpy_functions_take_no_symbol_that_is_not_an_argument():
    """A free symbol would be printed by its name (``e`` would read numpy's e)."""
    from fpl_verify.terms import numpy_function

    e, x = sp.symbols("e x", real=True)
    with pytest.raises(ValueError, match="not arguments"):
        numpy_function(((x,),), e + x)
    f = numpy_function(((e,),), [e * sp.E, sp.Integer(2)])
    assert f((np.array([1.0]),))[0][0] == math.e


def test_python_api_symbols_without_assumptions_shadowing_placeholders(innocent):
    """States built in Python as plain Symbols named like the kernels' placeholders
    (equal to them as sympy objects), swapped: the kernel source is still exact."""
    from dataclasses import replace

    from fpl_verify.simulate import generated_function

    q = innocent.problem
    new = sp.symbols("x_1 x_0 u_0")  # no assumptions: equal to the placeholder Symbols
    ren = dict(zip(q.states + q.inputs, new))
    p = replace(q, states=new[:2], inputs=new[2:], basis=None,
                dynamics=tuple(e.xreplace(ren) for e in q.dynamics))
    same(p.rhs(POINTS, INPUTS), q.rhs(POINTS, INPUTS))
    fp = generated_function("rhs_into", [("x", p.states), ("u", p.inputs)], p.f)
    for x, w in zip(POINTS[:16], INPUTS[:16]):
        out = np.zeros(2)
        fp(x, w, out)
        same(out, q.rhs(x[None], w[None])[0])


def test_plot_legends_show_names_starting_with_an_underscore(tmp_path, monkeypatch):
    """matplotlib leaves out automatic legend labels starting with _ (_lambda0, _s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fpl_verify.commands.simulate import _plot
    from fpl_verify.simulate import simulate

    pol = policy_of(("_lambda0", "_s", "_u", "k"))
    seen = []
    monkeypatch.setattr(plt, "close", lambda fig: seen.append(
        [[t.get_text() for t in ax.get_legend().get_texts()] for ax in fig.axes]))
    _plot(simulate(pol, [0.9, -0.8]), pol.problem, str(tmp_path / "p.png"))
    assert seen == [[["_lambda0", "_s", "G"], ["_u"]]]
