"""The verification backends: agreement on known answers, soundness corner cases, export."""

from __future__ import annotations

import math
import os
import random
import time
from fractions import Fraction

import pytest
import sympy as sp
from fpl_verify.solvers import (
    BACKENDS,
    CANDIDATE,
    UNKNOWN,
    UNSAT,
    Constraint,
    Query,
    available_backends,
    get_backend,
    to_smt2,
)
from fpl_verify.solvers.base import enclose, exact, run_isolated
from fpl_verify.solvers.codac_backend import Compiled
from fpl_verify.solvers.rounding import get_mode, import_codac, set_mode, upward, upward_mode

from fpl_verify.errors import BadInput, SolverFailure

R = sp.Rational
x, y, z, w = sp.symbols("x y z w")
AVAILABLE = available_backends()


def need(name: str):
    ok, why = AVAILABLE[name]
    if not ok:
        pytest.skip(f"{name} unavailable: {why}")


def codac(**opts):
    return get_backend("codac", **({"processes": 1} | opts))


# --- known answers -------------------------------------------------------------------
# Each query is robustly sat (a solution set with interior, or a point codac's leaf
# contains) or robustly unsat (an interval proof exists), so that a delta-complete
# backend and an exact one must agree.


def _lyapunov(eps):
    """Decrease query of x1' = x2, x2' = -x1 - x2 + x1^3/10 with V = x'Px, P from the
    Lyapunov equation A'P + PA = -I of the linear part: P = [[3/2, 1/2], [1/2, 1]]."""
    f = (y, -x - y + x**3 / 10)
    V = R(3, 2) * x**2 + x * y + y**2
    dV = sp.expand(sp.diff(V, x) * f[0] + sp.diff(V, y) * f[1])
    c_in, c_out = R(1, 10), R(1, 2)
    return Query((x, y), (-1, -1), (1, 1), (
        Constraint(V - c_in, ">="), Constraint(V - c_out, "<="), Constraint(dV + eps, ">")),
        name=f"lyapunov eps={eps}")


POLYNOMIAL = {
    # 1-D
    "cubic root": (Query((x,), (-2,), (2,), (Constraint(x**3 - x - R(1, 2), ">="),)), "sat"),
    "cubic none": (Query((x,), (0,), (1,), (Constraint(x**3 - x + 1, "<="),)), "unsat"),
    # saturation: Min/Max as the policy's sat_U
    "saturated reaches": (Query((x,), (-2,), (2,), (
        Constraint(sp.Min(sp.Max(3 * x, -1), 1) - R(9, 10), ">="),)), "sat"),
    "saturated bound": (Query((x,), (-2,), (2,), (
        Constraint(sp.Min(sp.Max(3 * x, -1), 1) - R(11, 10), ">="),)), "unsat"),
    "abs band": (Query((x, y), (-1, -1), (1, 1), (
        Constraint(sp.Abs(x - y) - R(1, 10), "<="), Constraint(x + y - R(3, 2), ">="))), "sat"),
    "abs gap": (Query((x, y), (-1, -1), (1, 1), (
        Constraint(sp.Abs(x) + sp.Abs(y) - R(1, 2), "<="), Constraint(x + y - 1, ">="))),
        "unsat"),
    # 2-D
    "disk meets line": (Query((x, y), (-1, -1), (1, 1), (
        Constraint(x**2 + y**2 - R(1, 4), "<="), Constraint(x - y - R(1, 2), ">="))), "sat"),
    "disk misses line": (Query((x, y), (-1, -1), (1, 1), (
        Constraint(x**2 + y**2 - R(1, 4), "<="), Constraint(x + y - 1, ">="))), "unsat"),
    "lyapunov decrease holds": (_lyapunov(R(1, 100)), "unsat"),
    "lyapunov decrease fails": (_lyapunov(R(1, 2)), "sat"),
    # 3-D and 4-D
    "sphere shell": (Query((x, y, z), (-1,) * 3, (1,) * 3, (
        Constraint(x**2 + y**2 + z**2 - R(1, 2), ">="),
        Constraint(x * y * z - R(1, 10), ">="))), "sat"),
    "product bound": (Query((x, y, z), (-1,) * 3, (1,) * 3, (
        Constraint(x**2 + y**2 + z**2 - R(3, 4), "<="),
        Constraint(x * y * z - R(1, 5), ">="))), "unsat"),
    "4-D ball and plane": (Query((x, y, z, w), (-1,) * 4, (1,) * 4, (
        Constraint(x**2 + y**2 + z**2 + w**2 - 1, "<="),
        Constraint(x + y + z + w - R(5, 2), ">="))), "unsat"),
    "4-D saturated sum": (Query((x, y, z, w), (-1,) * 4, (1,) * 4, (
        Constraint(sp.Min(sp.Max(x + y + z + w, -1), 1) - R(1, 2), ">="),
        Constraint(x * w - y * z - R(1, 2), ">="))), "sat"),
}

EXPECTED = {"sat": CANDIDATE, "unsat": UNSAT}


@pytest.mark.parametrize("name", sorted(POLYNOMIAL))
def test_codac_and_z3_agree_on_polynomial_queries(name):
    query, truth = POLYNOMIAL[name]
    a = codac().solve(query, timeout=30)
    b = get_backend("z3").solve(query, timeout=30)
    assert a.status == EXPECTED[truth], (a.status, a.reason)
    assert b.status == EXPECTED[truth], (b.status, b.reason)
    if truth == "sat":
        assert b.stats["real_point"] and query.satisfied_at(b.point)
        assert all(lo - 1e-12 <= p <= hi + 1e-12 for p, (lo, hi) in zip(a.point, a.box))
        assert all(hi - lo <= 1e-3 for lo, hi in a.box)
        assert a.stats["real_point"] == query.satisfied_at(a.point)


@pytest.mark.parametrize("name", sorted(POLYNOMIAL))
def test_cvc5_never_contradicts(name):
    need("cvc5")
    query, truth = POLYNOMIAL[name]
    a = get_backend("cvc5").solve(query, timeout=20)
    assert a.status in (EXPECTED[truth], UNKNOWN), (a.status, a.reason)
    if a.status == CANDIDATE:
        assert query.satisfied_at(a.point, tol=1e-9)


@pytest.mark.parametrize("name", sorted(POLYNOMIAL))
def test_smt2_export_read_back_by_z3(name):
    import z3

    query, truth = POLYNOMIAL[name]
    text = to_smt2(query)
    assert "(check-sat)" in text and "(set-logic QF_NRA)" in text
    solver = z3.Solver()
    solver.add(z3.parse_smt2_string(text))
    solver.set("timeout", 30_000)
    assert str(solver.check()) == truth


# --- transcendental queries ------------------------------------------------------------

TRIG = {
    "sin above chord": (Query((x,), (0,), (1,), (Constraint(sp.sin(x) - x / 2, ">"),)), "sat"),
    "sin below x": (Query((x,), (R(1, 10),), (1,), (Constraint(sp.sin(x) - x, ">="),)),
                    "unsat"),
    "circle via cos": (Query((x, y), (-2, -2), (2, 2), (
        Constraint(sp.cos(x) + sp.cos(y) - R(19, 10), ">="),
        Constraint(x - R(1, 5), ">="))), "sat"),
    "cos bounded": (Query((x, y), (-2, -2), (2, 2), (
        Constraint(sp.cos(x) * sp.sin(y) - R(11, 10), ">="),)), "unsat"),
    "pi": (Query((x,), (3,), (4,), (Constraint(sp.sin(x), ">="), Constraint(x - sp.pi, ">="),
                                     Constraint(x - sp.pi - R(1, 1000), "<="))), "sat"),
}


@pytest.mark.parametrize("name", sorted(TRIG))
def test_transcendental_codac_and_cvc5(name):
    query, truth = TRIG[name]
    a = codac().solve(query, timeout=30)
    assert a.status == EXPECTED[truth], (a.status, a.reason)
    if AVAILABLE["cvc5"][0]:
        b = get_backend("cvc5").solve(query, timeout=2)
        assert b.status in (EXPECTED[truth], UNKNOWN), (b.status, b.reason)


def test_z3_refuses_sin_with_the_reason():
    query = TRIG["sin above chord"][0]
    be = get_backend("z3")
    reason = be.accepts(query)
    assert reason and "sin" in reason
    a = be.solve(query)
    assert a.status == UNKNOWN and "sin" in a.reason
    assert be.accepts(POLYNOMIAL["saturated bound"][0]) is None


def test_cvc5_parses_a_transcendental_export():
    need("cvc5")
    import cvc5

    query = TRIG["sin above chord"][0]
    text = to_smt2(query)
    assert "(sin x)" in text and "QF_NRAT" in text
    tm = cvc5.TermManager()
    solver = cvc5.Solver(tm)
    solver.setOption("tlimit-per", "5000")
    sm = cvc5.SymbolManager(tm)
    parser = cvc5.InputParser(solver, sm)
    parser.setStringInput(cvc5.InputLanguage.SMT_LIB_2_6, text, "query")
    out = []
    while not (cmd := parser.nextCommand()).isNull():
        out.append(cmd.invoke(solver, sm).strip())
    assert [o for o in out if o] in (["sat"], ["unknown"]), out


# --- decimal constants -------------------------------------------------------------------


def test_enclose_is_exact_around_decimals():
    lo, hi = enclose(R(1, 10))
    assert Fraction(lo) < Fraction(1, 10) < Fraction(hi) and math.nextafter(lo, 1) == hi
    assert enclose(0.1) == (0.1, 0.1)  # a float is its exact double
    assert enclose(R(1, 4)) == (0.25, 0.25)
    assert enclose(sp.Float(0.1)) == (0.1, 0.1)
    assert exact(0.1) != Fraction(1, 10)
    lo, hi = enclose(R(-1, 3))
    assert Fraction(lo) < Fraction(-1, 3) < Fraction(hi)


def test_codac_encloses_decimal_constants():
    # The value of x - 1/10 at x = 0 must contain -1/10 itself, not the double 0.1.
    q = Query((x,), (0,), (1,), (Constraint(x - R(1, 10), "<="),))
    compiled = Compiled(q)
    codac = import_codac()

    from fpl_verify.solvers.rounding import upward

    (_, g, _), = compiled.functions
    with upward():  # codac computes in round-upward mode; the caller's mode comes back
        v = g.eval(codac.IntervalVector([[0.0, 0.0]]))
    assert Fraction(v.lb()) < Fraction(-1, 10) < Fraction(v.ub())


def test_decimal_box_bound_is_exact():
    # x in [1/10, 1/10] exactly and 10x - 1 > 0: unsat. With 0.1 read as the double
    # 0.1000000000000000055..., 10x - 1 > 0 would hold and an exact solver would say sat.
    q = Query((x,), (R(1, 10),), (R(1, 10),), (Constraint(10 * x - 1, ">"),))
    assert get_backend("z3").solve(q).status == UNSAT
    if AVAILABLE["cvc5"][0]:
        assert get_backend("cvc5").solve(q, timeout=10).status == UNSAT
    a = codac().solve(q)  # unsat would be right; delta-sat is allowed, a real point is not
    assert not (a.status == CANDIDATE and a.stats.get("certified_point"))
    import z3

    s = z3.Solver()
    s.add(z3.parse_smt2_string(to_smt2(q)))
    assert s.check() == z3.unsat
    # the float version of the same query is genuinely sat
    qf = Query((x,), (0.1,), (0.1,), (Constraint(10 * x - 1, ">"),))
    assert get_backend("z3").solve(qf).status == CANDIDATE


def test_exact_decimal_solution_is_not_refuted():
    # x >= 1/10 and 10x <= 1: the only solution is x = 1/10 (not a double).
    q = Query((x,), (0,), (1,), (Constraint(x - R(1, 10), ">="), Constraint(10 * x - 1, "<=")))
    a = get_backend("z3").solve(q)
    assert a.status == CANDIDATE and a.stats["real_point"] and a.point == (0.1,)
    assert codac().solve(q).status == CANDIDATE
    if AVAILABLE["cvc5"][0]:
        assert get_backend("cvc5").solve(q, timeout=10).status == CANDIDATE


# --- soundness on random queries ---------------------------------------------------------


def _random_query(rng: random.Random) -> Query:
    def poly():
        terms = [x, y, x * y, x**2, y**2, x**3, x * y**2, 1]
        return sum(R(rng.randint(-9, 9), rng.choice([1, 2, 3, 5, 10])) * t
                   for t in rng.sample(terms, 4))

    cons = tuple(Constraint(poly(), rng.choice(["<=", ">=", "<", ">"]))
                 for _ in range(rng.randint(1, 3)))
    return Query((x, y), (-1, -1), (1, 1), cons, name="random")


def test_codac_and_z3_never_contradict_on_random_queries():
    rng = random.Random(7)
    z3b, cb = get_backend("z3"), codac()
    decided = 0
    for _ in range(40):
        q = _random_query(rng)
        a, b = cb.solve(q, timeout=10), z3b.solve(q, timeout=10)
        if a.status == UNSAT:
            assert b.status != CANDIDATE, q
        if b.status == UNSAT and a.status == CANDIDATE:
            assert not a.stats["certified_point"], q  # delta-sat only, never a real point
        if a.status == CANDIDATE and a.stats["certified_point"]:
            assert b.status == CANDIDATE, q
        decided += a.status == UNSAT
    assert decided >= 5  # the sample exercises unsat proofs, not only candidates


def test_rounding_mode_is_upward_inside_codac_and_restored_after(monkeypatch):
    codac_module = import_codac()
    caller = get_mode()
    if caller is None or upward_mode() is None:
        pytest.skip("libm's fegetround is not reachable here")
    nearest = 0  # FE_TONEAREST in glibc
    seen = []
    original = Compiled.contract

    def probe(self, box):
        seen.append(get_mode())
        return original(self, box)

    monkeypatch.setattr(Compiled, "contract", probe)
    set_mode(nearest)
    try:
        # why it matters: in round-to-nearest, codac's 1/3 is one double, not an enclosure
        third = codac_module.Interval(1.0) / codac_module.Interval(3.0)
        assert not (Fraction(third.lb()) < Fraction(1, 3) < Fraction(third.ub()))
        with upward():
            third = codac_module.Interval(1.0) / codac_module.Interval(3.0)
        assert Fraction(third.lb()) < Fraction(1, 3) < Fraction(third.ub())
        # in this process (the probe is here; by default the search runs in a child)
        assert codac(isolate=False).solve(POLYNOMIAL["disk misses line"][0]).status == UNSAT
        assert seen and set(seen) == {upward_mode()}
        assert codac().solve(POLYNOMIAL["disk misses line"][0]).status == UNSAT  # isolated
        assert get_mode() == nearest  # the caller's mode, restored
    finally:
        set_mode(caller)


def test_codac_contraction_never_removes_a_solution():
    """Both contractor forms on non-smooth and transcendental constraints: every sampled
    point that satisfies the constraints survives the contraction of a box holding it."""
    import numpy as np

    codac = import_codac()
    cons = (Constraint(sp.Max(x, R(1, 2)) - y - R(1, 2), "<="),
            Constraint(sp.Min(x * y, x + R(3, 10)) + sp.Abs(y - x**2) - R(1, 5), ">="),
            Constraint(sp.sin(3 * x) * sp.cos(y) - R(1, 10), ">="))
    q = Query((x, y), (-1, -1), (1, 1), cons)
    compiled = Compiled(q)
    f = sp.lambdify((x, y), [c.expr for c in cons],
                    modules=[{"Min": np.minimum, "Max": np.maximum}, "numpy"])
    rng = np.random.default_rng(3)
    kept = 0
    for _ in range(300):
        lo = rng.uniform(-1, 1, 2)
        hi = np.minimum(lo + rng.uniform(0, 0.8, 2), 1)
        pts = rng.uniform(lo, hi, (200, 2))
        vals = np.array(f(pts[:, 0], pts[:, 1]))
        ok = (vals[0] <= -1e-12) & (vals[1] >= 1e-12) & (vals[2] >= 1e-12)
        box = codac.IntervalVector([[lo[0], hi[0]], [lo[1], hi[1]]])
        with upward():
            compiled.contract(box)
        for p in pts[ok]:
            assert not box.is_empty() and box.contains(codac.Vector(list(p)))
            kept += 1
    assert kept > 100  # the sample really exercised solutions


# --- budgets, parallel search, failures ---------------------------------------------------


def _toy_decrease(n: int) -> Query:
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    from solvers import toy_decrease

    return toy_decrease(n)


def test_codac_timeout_is_unknown_with_stats():
    a = codac().solve(_toy_decrease(5), timeout=0.2)
    assert a.status == UNKNOWN and "timeout after 0.2 s" in a.reason
    assert a.stats["boxes"] > 0 and a.stats["open_boxes"] > 0


def test_z3_timeout_is_unknown():
    q = _toy_decrease(5)
    a = get_backend("z3").solve(q, timeout=0.3)
    assert a.status == UNKNOWN and "timeout" in a.reason


def test_cvc5_timeout_is_unknown():
    need("cvc5")
    # a Lyapunov query with sin: cvc5's linearisation does not finish
    f = (y, -sp.sin(x) - y)
    V = R(3, 2) * x**2 + x * y + y**2
    dV = sp.diff(V, x) * f[0] + sp.diff(V, y) * f[1]
    q = Query((x, y), (-1, -1), (1, 1), (Constraint(V - R(1, 10), ">="),
                                           Constraint(V - R(1, 2), "<="),
                                           Constraint(dV + R(1, 100), ">=")))
    a = get_backend("cvc5").solve(q, timeout=1.0)
    assert a.status in (UNKNOWN, UNSAT)  # never a candidate: the property holds
    assert codac().solve(q, timeout=30).status == UNSAT


def test_codac_two_processes_same_answers():
    be = codac(processes=2, parallel_after=0.0, slice_seconds=0.05)
    q = _toy_decrease(3)
    a = be.solve(q, timeout=60)
    assert a.status == UNSAT and a.stats["processes"] == 2
    assert a.stats["boxes"] == codac().solve(q).stats["boxes"]  # the same tree, split
    sat_q = POLYNOMIAL["lyapunov decrease fails"][0]
    b = be.solve(sat_q, timeout=60)
    assert b.status == CANDIDATE and b.stats["certified_point"] and b.stats["real_point"]


def test_codac_several_candidates():
    q = POLYNOMIAL["disk meets line"][0]
    a = codac(max_candidates=3).solve(q)
    assert a.status == CANDIDATE and len(a.candidates) == 2
    boxes = {a.box} | {b for _, b in a.candidates}
    assert len(boxes) == 3


def test_constant_constraints():
    q = Query((x,), (0,), (1,), (Constraint(sp.Integer(1), "<="),))
    assert codac().solve(q).status == UNSAT
    assert get_backend("z3").solve(q).status == UNSAT
    q2 = Query((x,), (0,), (1,), (Constraint(sp.pi - 4, "<"), Constraint(x - R(1, 2), ">=")))
    assert codac().solve(q2).status == CANDIDATE


def test_backend_exception_becomes_unknown(monkeypatch):
    from fpl_verify.solvers import codac_backend, workers

    def broken(*args, **kwargs):
        raise RuntimeError("codac said something odd")

    monkeypatch.setattr(codac_backend, "Compiled", broken)
    workers.shutdown_isolated()  # the next isolated child is forked with the patch
    try:
        for a in (codac(isolate=False).solve(POLYNOMIAL["cubic none"][0]),
                  codac().solve(POLYNOMIAL["cubic none"][0])):
            assert a.status == UNKNOWN and a.reason.startswith("codac failed:")
            assert "something odd" in a.reason
    finally:
        workers.shutdown_isolated()


def test_codac_refuses_unbounded_box():
    q = Query((x,), (-math.inf,), (0,), (Constraint(x, "<="),))
    reason = codac().accepts(q)
    assert reason and "unbounded" in reason
    assert get_backend("z3").solve(q).status == CANDIDATE


def _sleep_long():
    time.sleep(30)


def _die():
    os._exit(7)


def _value():
    return {"answer": 42}


def test_run_isolated():
    assert run_isolated(_value, (), timeout=10) == {"answer": 42}
    with pytest.raises(TimeoutError):
        run_isolated(_sleep_long, (), timeout=0.2, grace=0.1)
    with pytest.raises(RuntimeError, match="died"):
        run_isolated(_die, (), timeout=10)


# --- registry and dReal ------------------------------------------------------------------


def test_registry_lists_every_backend_with_a_reason():
    assert set(AVAILABLE) == set(BACKENDS) == {"codac", "z3", "cvc5", "dreal", "ivk", "auto"}
    for name, (ok, why) in AVAILABLE.items():
        assert isinstance(ok, bool) and why, name
    assert AVAILABLE["codac"][0] and AVAILABLE["z3"][0] and AVAILABLE["ivk"][0]
    assert "codac" in AVAILABLE["codac"][1]
    with pytest.raises(BadInput, match="unknown backend"):
        get_backend("mathsat")
    be = get_backend("codac")
    assert be.sound and be.name == "codac" and be.version().startswith("codac")
    with pytest.raises(BadInput, match="delta"):
        be.solve(POLYNOMIAL["cubic none"][0], delta=0)
    with pytest.raises(BadInput, match="timeout"):
        be.solve(POLYNOMIAL["cubic none"][0], timeout=-1)


def test_unavailable_dreal_names_why():
    ok, why = AVAILABLE["dreal"]
    if ok:
        pytest.skip("dReal imports here")
    assert "dReal does not import" in why
    with pytest.raises(SolverFailure, match="not available"):
        get_backend("dreal")


def test_dreal_agrees_on_polynomial_queries():
    need("dreal")
    for name, (query, truth) in POLYNOMIAL.items():
        a = get_backend("dreal").solve(query, timeout=30)
        assert a.status in (EXPECTED[truth], UNKNOWN), name


def test_dreal_transcendental():
    need("dreal")
    for name, (query, truth) in TRIG.items():
        a = get_backend("dreal").solve(query, timeout=30)
        assert a.status == EXPECTED[truth], name


# --- SMT-LIB details ----------------------------------------------------------------------


def test_smt2_renames_reserved_names_and_keeps_strictness():
    import z3

    ite, let = sp.symbols("ite let")
    q = Query((ite, let), (0, 0), (1, 1), (Constraint(ite + let - 2, ">="),))
    text = to_smt2(q)
    # (|ite| would be ite itself in SMT-LIB: reserved names are renamed, not quoted)
    assert "(declare-fun v_ite_0 () Real)" in text and "(declare-fun v_let_1 () Real)" in text
    assert "|" not in text
    s = z3.Solver()
    s.add(z3.parse_smt2_string(text))
    assert s.check() == z3.sat  # ite = let = 1
    strict = Query((ite, let), (0, 0), (1, 1), (Constraint(ite + let - 2, ">"),))
    s = z3.Solver()
    s.add(z3.parse_smt2_string(to_smt2(strict)))
    assert s.check() == z3.unsat


def test_smt2_exports_everything_in_the_grammar():
    import z3

    q = Query((x, y), (0, 0), (1, 1), (
        Constraint(sp.sqrt(x) + sp.log(y + 1) + x ** R(2, 3) + sp.pi * y - 1, "<="),
        Constraint(sp.tanh(x) - sp.exp(-y) + sp.tan(x) * sp.cos(y), "<")))
    text = to_smt2(q)
    for word in ("exp", "tan", "cos", "fpl_pi", "QF_NRAT"):
        assert word in text
    # polynomial pieces (sqrt, fractional power) stay in z3's reach
    p = Query((x,), (0,), (4,), (Constraint(sp.sqrt(x) + x ** R(3, 2) - 10, ">="),))
    s = z3.Solver()
    s.add(z3.parse_smt2_string(to_smt2(p)))
    assert s.check() == z3.sat  # x = 4: 2 + 8 >= 10
    m = s.model()
    assert abs(float(m.eval(z3.Real("x")).as_fraction()) - 4) < 1e-9


# --- powers and algebraic models ---------------------------------------------------------


def test_float_and_fractional_powers_keep_their_domain():
    # x**2.0 is defined for x < 0 (a Float exponent must not become exp(2 log x))
    q = Query((x,), (-2,), (-1,), (Constraint(x ** sp.Float(2.0) - 3, ">="),))
    for name in ("codac", "z3", "cvc5"):
        if AVAILABLE[name][0]:
            assert get_backend(name, **({"processes": 1} if name == "codac" else {})
                               ).solve(q, timeout=10).status == CANDIDATE, name
    # x^(3/2) <= 0 on [0, 1]: the only solution is x = 0 (exp(r log x) would drop it)
    q0 = Query((x,), (0,), (1,), (Constraint(x ** R(3, 2), "<="),))
    assert codac().solve(q0).status == CANDIDATE
    # a power that is not p/2^k is refused by codac, with the reason
    q3 = Query((x,), (0,), (1,), (Constraint(x ** R(4, 3) - R(1, 2), ">="),))
    assert "fractional power" in codac().accepts(q3)
    if AVAILABLE["cvc5"][0]:  # exact rewriting r^3 = x^4
        a = get_backend("cvc5").solve(q3, timeout=10)
        assert a.status == CANDIDATE and a.point[0] ** (4 / 3) >= 0.5 - 1e-9


def test_algebraic_models_are_refined():
    q = Query((x,), (0,), (2,), (Constraint(x**2 - 2, "=="),))
    a = get_backend("z3").solve(q)
    assert a.status == CANDIDATE and abs(a.point[0] - math.sqrt(2)) < 1e-12
    assert a.stats["real_point"] and not a.stats["exact_point"]
    if AVAILABLE["cvc5"][0]:
        b = get_backend("cvc5").solve(q, timeout=10)
        assert b.status == CANDIDATE and abs(b.point[0] - math.sqrt(2)) < 1e-12
    assert codac().solve(q).status == CANDIDATE


# --- constants beyond the double range (soundness issue 10, class 3) ----------------------
# "Is there x in [0, 1] with c*x + 1 > 0?" is sat for EVERY c (x = 0). No backend may
# answer unsat, whatever the magnitude of c: beyond the double range, an enclosure
# (inf, inf) made codac evaluate the constraint as empty and discard the box.

from fpl_verify.solvers.base import DOUBLE_MAX, OutOfDoubleRange  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from fpl_verify.expr import exact_value  # noqa: E402

HUGE = R(2 * 10**309)
BIG = math.nextafter(math.inf, 0.0)


def test_enclose_refuses_what_no_double_pair_holds():
    for v in (HUGE, -HUGE, R(10**400), R(int(BIG)) + 1, -R(int(BIG)) - R(1, 2)):
        with pytest.raises(OutOfDoubleRange, match="beyond the double range"):
            enclose(v)
    assert enclose(BIG) == (BIG, BIG)
    assert enclose(-BIG) == (-BIG, -BIG)
    lo, hi = enclose(R(1, 10**400))  # nonzero below the smallest double: [0, 5e-324]
    assert lo == 0.0 and hi == 5e-324
    lo, hi = enclose(-R(1, 10**400))
    assert lo == -5e-324 and hi == 0.0


def _always_sat(c):
    """x in [0, 1] with c*x + 1 > 0: sat for every c (x = 0)."""
    return Query((x,), (0.0,), (1.0,), (Constraint(c * x + 1, ">"),), name="c*x+1>0")


def _backends():
    for name in BACKENDS:
        if AVAILABLE[name][0]:
            yield name, (codac() if name == "codac" else get_backend(name))


@pytest.mark.parametrize("c", [HUGE, -HUGE, R(10**400), R(int(BIG)) * 2, R(1, 10**400),
                               -R(1, 10**400), sp.Float("1e400"), sp.Float("-1e-400")])
def test_no_backend_refutes_a_satisfiable_query_with_an_extreme_constant(c):
    q = _always_sat(c)
    for name, be in _backends():
        a = be.solve(q, timeout=20)
        assert a.status != UNSAT, (name, c, a.reason)
        if name in ("codac", "dreal", "cvc5") and abs(exact(c)) > DOUBLE_MAX:
            assert a.status == UNKNOWN and "beyond the double range" in a.reason, (name, a)
    if abs(exact(c)) > DOUBLE_MAX or 0 < abs(exact(c)) < Fraction(5e-324):
        with pytest.raises(OutOfDoubleRange):
            to_smt2(q)


def test_codac_overflow_inside_evaluation_keeps_the_box():
    """Finite constants whose products overflow: outward rounding gives [big, inf], the
    box stays, the answer is a candidate (never unsat), or the folded constant is refused."""
    t = exact_value(1e300)

    def mul(*a):
        return sp.Mul(*a, evaluate=False)

    def add(*a):
        return sp.Add(*a, evaluate=False)

    cases = [
        (add(mul(t, t, x), 1), ">", (0.0, 1.0)),  # 1e300*1e300*x + 1 > 0
        (add(mul(t, mul(t, x)), 1), ">", (0.0, 1.0)),
        (mul(t, t, add(x, -R(1, 2))), "==", (0.0, 1.0)),  # x = 1/2
        (add(x**3, mul(-1, x**3), 1), ">", (1e300, 1e301)),
        (add(sp.exp(1000 * x), mul(-1, sp.exp(1000 * x)), 1), ">", (0.0, 1.0)),
        (add(mul(t, x, x, t), mul(-1, t, t, x), 1), ">=", (0.0, 1.0)),
        (add(mul(exact_value(BIG), 2, x), 1), ">", (0.0, 1.0)),
    ]
    for expr, rel, (lo, hi) in cases:
        q = Query((x,), (lo,), (hi,), (Constraint(expr, rel),))
        a = codac().solve(q, timeout=20)
        # never unsat; an unevaluated product that sympy folds on its way to the isolated
        # codac process (1e300*1e300 -> 1e600) is refused instead, which is also sound
        assert a.status == CANDIDATE or (a.status == UNKNOWN and "beyond the double range"
                                         in a.reason), (expr, a.status, a.reason)


def test_codac_refuses_bounds_beyond_the_double_range():
    for lo, hi in ((0, 10**400), (-R(10**400), 0), (0.0, math.inf)):
        a = codac().solve(Query((x,), (lo,), (hi,), (Constraint(x + 1, ">"),)))
        assert a.status == UNKNOWN and "refused" in a.reason


def test_codac_handles_a_half_infinite_enclosure_soundly():
    """[1.797e308, inf] (what overflow gives) is a nonempty interval to codac."""
    c = import_codac()
    with upward():
        k = c.Interval(BIG, math.inf)
        assert not k.is_empty()
        X = c.VectorVar(1)
        g = c.AnalyticFunction([X], k * X[0] + c.Interval(1.0))
        for centred in (False, True):
            box = c.IntervalVector([[0.0, 1.0]])
            c.CtcInverse(g, c.Interval(0.0, c.oo), centred).contract(box)
            assert not box.is_empty()


_magnitudes = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from([BIG, -BIG, 5e-324, -5e-324, 2.2250738585072014e-308, 1e308, 1e-308]),
    st.integers(-1100, 1100).map(lambda e: R(2) ** e),
    st.tuples(st.integers(1, 10**6), st.integers(300, 320)).map(lambda t: R(t[0] * 10 ** t[1])),
    st.tuples(st.integers(1, 10**6), st.integers(300, 340)).map(lambda t: R(1, t[0] * 10 ** t[1])),
)


@settings(max_examples=60, deadline=None)
@given(_magnitudes, st.booleans())
def test_extreme_constants_never_give_unsat(c, negate):
    c = exact_value(c) * (-1 if negate else 1)
    q = _always_sat(c)
    a = codac().solve(q, timeout=10)
    assert a.status != UNSAT, (c, a.reason)
    if abs(exact(c)) > DOUBLE_MAX:
        assert a.status == UNKNOWN and "beyond the double range" in a.reason
    # a second shape: c (x - 1/2) = 0 has the solution x = 1/2 for every c
    q2 = Query((x,), (0.0,), (1.0,), (Constraint(c * (x - R(1, 2)), "=="),))
    assert codac().solve(q2, timeout=10).status != UNSAT
    assert get_backend("z3").solve(q, timeout=10).status == CANDIDATE
