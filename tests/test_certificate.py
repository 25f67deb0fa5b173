"""Certificates: the obligations as queries, the saturation split, the file format."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import sympy as sp
from fpl_verify.solvers.query import CANDIDATE, UNSAT

from fpl_verify.basis import Basis, Policy
from fpl_verify.certificate import (
    CERTIFICATE_FORMAT,
    Certificate,
    certificate_from_dict,
    obligations,
    policy_obligations,
    quadratic_form,
    saturation_pieces,
)
from fpl_verify.errors import BadInput
from fpl_verify.problem import Box


@pytest.fixture()
def duffing_policy(duffing_problem):
    # dyadic gains: short exact rationals
    return Policy(duffing_problem, Basis.affine(duffing_problem), np.array([[0.0, -2.75, -2.75]]))


def _cert(problem, P=((0.6, 0.125), (0.125, 0.15)), box=((-1.5, -2.9), (1.5, 2.9)),
          c_in=0.004, c_out=1.0, eps=0.001):
    return Certificate.quadratic(problem.states, np.array(P), (0.0, 0.0),
                                 Box(*box), c_in, c_out, eps, "test")


def test_quadratic_form_is_the_quadratic(duffing_problem):
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    V = quadratic_form(duffing_problem.states, P, (0.25, -0.5))
    x1, x2 = duffing_problem.states
    expected = 2 * (x1 - sp.Rational(1, 4)) ** 2 + 2 * sp.Rational(1, 2) * (x1 - sp.Rational(1, 4)) * \
        (x2 + sp.Rational(1, 2)) + (x2 + sp.Rational(1, 2)) ** 2
    assert sp.expand(V - expected) == 0


def test_obligation_list_and_names(duffing_problem, duffing_policy):
    cert = _cert(duffing_problem)
    obls = policy_obligations(cert, duffing_policy)
    names = [o.name for o in obls]
    n, m = 2, 1
    assert names[:2] == ["start[I in B]", "start"]
    assert sum(o.kind == "wall" for o in obls) == 1 + 2 * n
    assert sum(o.kind == "goal" for o in obls) == 2 * n
    assert [o.name for o in obls if o.kind == "decrease"] == [
        "decrease[u=lo]", "decrease[u=free]", "decrease[u=hi]"]
    assert len(obls) == 2 + 1 + 2 * n + 2 * n + 3**m + 1
    assert obls[-1].kind == "time" and obls[-1].query is None  # the bound against T, exact
    # a wall face is a degenerate box at that bound
    face = next(o for o in obls if o.name == "wall[x2=hi]").query
    assert face.lower[1] == face.upper[1] == 2.9


def test_queries_mean_what_the_obligations_say(duffing_problem, duffing_policy):
    """Each query holds exactly where its obligation is violated (checked at points)."""
    cert = _cert(duffing_problem)
    obls = {o.name: o.query for o in policy_obligations(cert, duffing_policy)}
    V = lambda x: float(cert.value(np.array([x]))[0])  # noqa: E731
    # start: a point of I with V > c_out would satisfy it; corners of I have V <= 1?
    corner = (1.0, 1.0)
    assert obls["start"].satisfied_at(corner) == (V(corner) > cert.c_out)
    # goal: a point outside G with V <= c_in
    p = (0.05, 0.21)
    assert obls["goal[x2>hi]"].satisfied_at(p) == (V(p) <= cert.c_in)
    assert not obls["goal[x2>hi]"].satisfied_at((0.05, 0.19))  # inside G: never
    # decrease on the free piece: compare with a numeric derivative of V along f
    f = lambda x: duffing_policy.problem.rhs(np.array([x]), duffing_policy(np.array([x])))[0]  # noqa
    rng = np.random.default_rng(3)
    for x in rng.uniform([-1.5, -2.9], [1.5, 2.9], size=(200, 2)):
        h = 1e-6
        grad = np.array([(V(x + h * e) - V(x - h * e)) / (2 * h) for e in np.eye(2)])
        vdot = grad @ f(x)
        inside = cert.c_in <= V(x) <= cert.c_out
        holds = any(obls[k].satisfied_at(tuple(x)) for k in
                    ("decrease[u=lo]", "decrease[u=free]", "decrease[u=hi]"))
        if abs(vdot + cert.eps) > 1e-6 and abs(V(x) - cert.c_in) > 1e-9:
            assert holds == (inside and vdot > -cert.eps)


def test_saturation_pieces_cover_and_agree(car_problem):
    """At random states exactly the pieces whose region holds give the closed loop."""
    rng = np.random.default_rng(0)
    K = np.array([[0.1, -3.0, 0.2, 0.1, 0.0], [0.3, -1.0, 0.1, -6.4, -6.6]])
    policy = Policy(car_problem, Basis.affine(car_problem), K)
    pieces = saturation_pieces(policy)
    assert len(pieces) == 9
    xs = car_problem.states
    fns = [(sp.lambdify([xs], p.f), [sp.lambdify([xs], c.expr) for c in p.region]) for p in pieces]
    X = rng.uniform(car_problem.domain.lower, car_problem.domain.upper, size=(300, 4))
    truth = car_problem.rhs(X, policy(X))
    for x, ft in zip(X, truth):
        hits = [np.array(f(x), float) for f, reg in fns if all(r(x) <= 1e-12 for r in reg)]
        assert hits, "the regions must cover the box"
        for h in hits:
            assert np.allclose(h, ft, atol=1e-9)


def test_exact_checks_on_the_bounds(duffing_problem):
    # B smaller than I: start[I in B] fails exactly with a witness; B beyond X: wall fails
    cert = _cert(duffing_problem, box=((-0.5, -2.9), (1.5, 3.5)))
    obls = {o.name: o for o in obligations(cert, duffing_problem, (sp.Integer(0),) * 2)}
    s = obls["start[I in B]"]
    assert s.query is None and s.decided == CANDIDATE and s.witness[0] == -1.0
    w = obls["wall[B in X]"]
    assert w.query is None and w.decided == CANDIDATE and w.witness[1] == 3.5
    # G covering B in a direction decides that goal half-space exactly
    cert = _cert(duffing_problem, box=((-0.2, -2.9), (0.5, 2.9)))
    obls = {o.name: o for o in obligations(cert, duffing_problem, (sp.Integer(0),) * 2)}
    assert obls["goal[x1<lo]"].decided == UNSAT
    assert obls["goal[x1>hi]"].query is not None


def test_certificate_validation(duffing_problem):
    with pytest.raises(BadInput, match="c_in < c_out"):
        _cert(duffing_problem, c_in=1.0, c_out=0.5)
    with pytest.raises(BadInput, match="eps"):
        _cert(duffing_problem, eps=0.0)
    with pytest.raises(BadInput, match="finite"):
        _cert(duffing_problem, c_out=float("nan"))


def _file_dict(problem):
    cert = _cert(problem).bound_to("p.json", "a" * 64, "b" * 64)
    cert = cert.with_results([], backend="codac", backend_version="codac 2", delta=1e-3,
                             timeout=10.0)
    return json.loads(json.dumps(cert.to_dict()))


def test_file_round_trip(duffing_problem):
    d = _file_dict(duffing_problem)
    assert d["format"] == CERTIFICATE_FORMAT
    back = certificate_from_dict(d, "c.json")
    orig = _cert(duffing_problem)
    assert sp.expand(back.V.xreplace(dict(zip(back.states, orig.states))) - orig.V) == 0
    assert np.array_equal(back.P, orig.P) and back.box == orig.box
    assert (back.c_in, back.c_out, back.eps) == (orig.c_in, orig.c_out, orig.eps)
    assert back.policy_path == "p.json" and back.policy_sha256 == "a" * 64


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(format="fpl-verify/certificate/9"), "schema"),
    (lambda d: d.pop("box"), "schema"),
    (lambda d: d.update(c_in=2.0), "c_in < c_out"),
    (lambda d: d.update(eps=-1.0), "schema"),
    (lambda d: d["V"].update(text="__import__('os').system('true')"), "unexpected character"),
    (lambda d: d["V"].update(text="x1^2 + y"), "unknown symbol"),
    (lambda d: d["V"].update(text="x1^2 + x2^2"), "not the quadratic form"),
    (lambda d: d["V"].update(P=[[1.0, 0.5], [0.0, 1.0]]), "symmetric"),
    (lambda d: d.update(states=["x1", "x1"]), "distinct"),
    (lambda d: d.update(states=["x1", "sin"]), "reserved"),
    (lambda d: d["obligations"].append({"kind": "start", "name": "s", "answer": "maybe",
                                        "backend": "z3", "seconds": 0}), "schema"),
])
def test_bad_certificate_files_are_refused(duffing_problem, mutate, message):
    d = copy.deepcopy(_file_dict(duffing_problem))
    mutate(d)
    with pytest.raises(BadInput, match=message):
        certificate_from_dict(d, "c.json")


# --- numbers: every certificate number enters exactly as its double ------------------------

from fractions import Fraction  # noqa: E402

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from fpl_verify.expr import exact_value  # noqa: E402

_entries = st.one_of(
    st.sampled_from([10.0000001, 0.33333333, 2.718281828459045, 3.14159265358979, 1 / 7,
                     1e-200, 4.4e299, 0.1]),
    st.floats(min_value=-1e100, max_value=1e100, allow_nan=False).filter(
        lambda v: v == 0 or abs(v) > 1e-100),
)


@settings(max_examples=60, deadline=None)
@given(_entries, _entries, _entries, _entries, _entries)
def test_certificate_numbers_round_trip_exactly(a, b, c, c1, c2):
    """V written as text and read back is the same rational function as the quadratic form
    of the exact doubles P and centre; the levels enter as their doubles."""
    x1, x2 = sp.symbols("x1 x2", real=True)
    P = np.array([[a, b], [b, c]])
    try:
        cert = Certificate.quadratic((x1, x2), P, (c1, c2), Box((-1.0, -1.0), (1.0, 1.0)),
                                     0.33333333, 10.0000001, 1 / 7)
    except BadInput:  # a product beyond the grammar's 1e300: refused, never altered
        return
    want = sum(exact_value(P[i, j]) * (v - exact_value(ci)) * (w - exact_value(cj))
               for i, (v, ci) in enumerate(((x1, c1), (x2, c2)))
               for j, (w, cj) in enumerate(((x1, c1), (x2, c2))))
    assert sp.expand(cert.V - want) == 0
    back = certificate_from_dict(json.loads(json.dumps(cert.to_dict())))
    assert sp.expand(back.V - cert.V) == 0
    assert (back.c_in, back.c_out, back.eps) == (0.33333333, 10.0000001, 1 / 7)


def test_levels_enter_as_their_doubles(duffing_problem):
    cert = _cert(duffing_problem, c_in=0.0040000001, c_out=0.99999999, eps=0.001)
    obs = obligations(cert, duffing_problem, (duffing_problem.states[1], sp.Integer(0)))
    start = next(o for o in obs if o.name == "start").query
    (con,) = start.constraints
    const = con.expr.as_coeff_Add()[0]
    assert const == -exact_value(0.99999999) and Fraction(int(-const.p), int(const.q)) == \
        Fraction(0.99999999)
    dec = next(o for o in obs if o.kind == "decrease").query
    assert any(cn.expr.has(exact_value(0.0040000001)) for cn in dec.constraints)


def test_constants_past_the_double_range_inside_the_tool_are_never_unsat(duffing_problem):
    """Large P entries times large gains: the expanded shell form of the decrease query
    holds exact constants past the double range (2e150 * 1e160). Codac refuses that form
    (with the reason) instead of enclosing the constant by (inf, inf), which made it call
    the query unsat; the verifier then asks the plain form, whose products overflow only
    inside codac's outward-rounded evaluation (sound): never unsat here."""
    from fpl_verify.solvers import get_backend

    from fpl_verify.verifier import check_certificate

    policy = Policy(duffing_problem, Basis.affine(duffing_problem),
                    np.array([[0.0, -1e160, -1e160]]))
    cert = Certificate.quadratic(duffing_problem.states, np.eye(2) * 1e150, (0.0, 0.0),
                                 Box((-1.5, -1.5), (1.5, 1.5)), 1e148, 2.1e150, 1e140, "big")
    ob = next(o for o in policy_obligations(cert, policy) if o.name == "decrease[u=free]")
    codac = get_backend("codac", processes=1)
    assert "beyond the double range" in codac.accepts(ob.shell_query)
    assert codac.solve(ob.shell_query, timeout=10).status == "unknown"
    r = check_certificate(cert, policy, backend="codac", timeout=10)
    assert r.verdict != "VERIFIED"
    free = next(x for x in r.results if x.name == "decrease[u=free]")
    assert free.status != UNSAT, free


def test_level_shell_box_is_per_axis_and_encloses_the_ellipsoid(duffing_problem, duffing_policy):
    """The shell's z-box: |z_i| <= sqrt((P^-1)_ii) on {z'Pz = 1}, per axis (a long thin V
    gets a box, not the cube of its largest semi-axis), and never smaller than that."""
    from fractions import Fraction

    P = np.array([[40.0, 11.5], [11.5, 3.5]])  # semi-axes about 0.15 and 3.6
    cert = _cert(duffing_problem, P=P)
    ob = next(o for o in policy_obligations(cert, duffing_policy) if o.kind == "decrease")
    q = ob.shell_query
    R = [float(h) for h in q.upper[:2]]
    assert [float(v) for v in q.lower[:2]] == [-r for r in R]
    Pinv = np.linalg.inv(P)
    exact_inv = sp.Matrix([[Fraction(v) for v in row] for row in P]).inv()
    for i in range(2):
        assert sp.Rational(Fraction(R[i])) ** 2 >= exact_inv[i, i]  # encloses, exactly
        assert R[i] < np.sqrt(Pinv[i, i]) * (1 + 1e-12)  # and tightly
    assert R[0] < 0.5 * R[1]  # per axis: not the cube of the largest semi-axis
    # points on the ellipsoid (the extreme ones included) lie in the box
    L = np.linalg.cholesky(Pinv)
    w = np.random.default_rng(0).normal(size=(2000, 2))
    Z = (w / np.linalg.norm(w, axis=1)[:, None]) @ L.T
    Z = np.vstack([Z, Pinv / np.sqrt(np.diag(Pinv))[:, None]])  # the maximisers of z_i
    assert np.all(np.abs(Z) <= np.array(R) * (1 + 1e-12))
