"""The level shell in whitened coordinates (certificate._shell, from 3 states on) and its
slabs in s (scheduling.shell_slabs): the same set of states as the plain decrease query,
answers mapped back to states correctly, and false certificates never VERIFIED."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import sympy as sp
from conftest import EXAMPLES
from fpl_verify.solvers.query import CANDIDATE, Answer

from fpl_verify.basis import Basis, Policy
from fpl_verify.certificate import Certificate, policy_obligations
from fpl_verify.files import load_problem
from fpl_verify.problem import Box
from fpl_verify.proving.scheduling import _from_shell, check_certificate, shell_slabs

# a long, tilted 4-state V (semi-axes from about 0.06 to 2.4 at level 1)
P4 = np.array([[0.5, 0.3, 1.0, 0.2], [0.3, 0.6, 1.2, 0.3], [1.0, 1.2, 8.0, 1.5],
               [0.2, 0.3, 1.5, 0.9]])


@pytest.fixture(scope="module")
def cartpole():
    problem = load_problem(EXAMPLES / "cartpole.json")
    # dyadic gains near the shipped policy's
    return Policy(problem, Basis.linear(problem), np.array([[5.25, 7.75, 54.75, 12.75]]))


def _cert(problem, P=P4, c_in=4e-4, c_out=3e-3, eps=1e-5, rate=0.5, box=None):
    half = 1.02 * np.sqrt(c_out * np.diag(np.linalg.inv(P)))
    box = box or Box(tuple(-half), tuple(half))
    return Certificate.quadratic(problem.states, P, (0.0,) * 4, box, c_in, c_out, eps, "test",
                                 rate)


def _free(cert, policy):
    return next(o for o in policy_obligations(cert, policy) if o.name == "decrease[F=free]")


def test_the_shell_is_whitened_in_4_states_and_its_box_encloses_the_shell(cartpole):
    ob = _free(_cert(cartpole.problem), cartpole)
    q, L = ob.shell_query, np.array(ob.shell_map)
    assert L.shape == (4, 4) and np.allclose(L, np.tril(L))
    assert {v.name for v in q.variables[:4]} == {"u0", "u1", "u2", "u3"}
    R = np.array([float(v) for v in q.upper[:4]])
    assert np.all(np.array([float(v) for v in q.lower[:4]]) == -R)
    assert np.all(R < 1.1)  # nearly the unit sphere: L' P L is close to the identity
    # points of {z'Pz = 1}, the maximisers of each z_i among them: u = L^-1 z in the box,
    # and on the query's equality constraint
    Pinv = np.linalg.inv(P4)
    Lp = np.linalg.cholesky(Pinv)
    w = np.random.default_rng(0).normal(size=(500, 4))
    Z = np.vstack([(w / np.linalg.norm(w, axis=1)[:, None]) @ Lp.T,
                   Pinv / np.sqrt(np.diag(Pinv))[:, None]])
    U = np.linalg.solve(L, Z.T).T
    assert np.all(np.abs(U) <= R * (1 + 1e-9))
    s_mid = 0.5 * (float(q.lower[4]) + float(q.upper[4]))
    for u in U[:20]:
        assert abs(q.evaluate([*u, s_mid])[0]) < 1e-3  # Vz(L u) - 1 = 0 (P is rounded)


def test_the_whitened_shell_asks_the_same_condition_as_the_plain_query(cartpole):
    """At states of the annulus the shell's decrease expression is (V' + margin) / s^2 of
    the plain query, so both have the same sign, and (u, s) maps back to the state."""
    cert = _cert(cartpole.problem)
    ob = _free(cert, cartpole)
    q, plain, L = ob.shell_query, ob.query, np.array(ob.shell_map)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(400):
        if checked == 25:
            break
        x = rng.uniform(cert.box.lower, cert.box.upper)
        V = float(x @ P4 @ x)
        if not cert.c_in <= V <= cert.c_out or abs(x @ cartpole.theta[0]) >= 10:
            continue
        s = np.sqrt(V)
        u = np.linalg.solve(L, x / s)
        shell_value = q.evaluate([*u, s])[-1]
        plain_value = plain.evaluate(list(x))[-1]
        assert shell_value == pytest.approx(plain_value / V, rel=1e-6, abs=1e-9)
        back = _from_shell(Answer(CANDIDATE, "ivk", point=(*u, s)), ob.shell_center, ob.shell_map)
        np.testing.assert_allclose(back.point, x, rtol=1e-12, atol=1e-15)
        checked += 1
    assert checked > 20


def test_a_candidate_box_maps_to_a_state_box_that_holds_its_states(cartpole):
    ob = _free(_cert(cartpole.problem), cartpole)
    L = np.array(ob.shell_map)
    ub = [(-0.3, -0.1), (0.2, 0.25), (-0.05, 0.4), (0.6, 0.7)]
    sb = (0.03, 0.04)
    box = _from_shell(Answer(CANDIDATE, "ivk", point=(0, 0, 0, 0, 0.035),
                             box=(*ub, sb)), ob.shell_center, ob.shell_map).box
    rng = np.random.default_rng(2)
    for _ in range(2000):
        u = np.array([rng.uniform(a, b) for a, b in ub])
        x = rng.uniform(*sb) * (L @ u)
        assert all(lo <= v <= hi for v, (lo, hi) in zip(x, box))


def test_slabs_cover_the_range_of_s_exactly(cartpole):
    q = _free(_cert(cartpole.problem), cartpole).shell_query
    parts = shell_slabs(q, 4)
    assert len(parts) == 4
    assert parts[0].lower[-1] == q.lower[-1] and parts[-1].upper[-1] == q.upper[-1]
    for a, b in zip(parts, parts[1:]):
        assert a.upper[-1] == b.lower[-1]
    assert all(p.lower[:-1] == q.lower[:-1] and p.upper[:-1] == q.upper[:-1] for p in parts)
    assert shell_slabs(q, 1) == [q]


def test_the_2_state_shell_is_not_whitened(duffing_problem):
    policy = Policy(duffing_problem, Basis.affine(duffing_problem), np.array([[0.0, -2.75, -2.75]]))
    cert = Certificate.quadratic(duffing_problem.states, np.array([[0.6, 0.125], [0.125, 0.15]]),
                                 (0.0, 0.0), Box((-1.5, -2.9), (1.5, 2.9)), 0.004, 1.0, 0.001)
    ob = next(o for o in policy_obligations(cert, policy) if o.kind == "decrease")
    assert ob.shell_map is None


@pytest.mark.parametrize("wrong", ["eps", "rate", "unstable"])
def test_false_4_state_decrease_claims_are_never_unsat(wrong):
    """The shipped cart-pole certificate (true) made false: a decrease claimed too fast
    (eps or rate far above what the loop gives), or the same V for an unstable loop. The
    whitened, slabbed shell query is never unsat, and its candidate maps back to a real
    violation of the plain query."""
    from fpl_verify.certificate import load_certificate
    from fpl_verify.files import load_policy

    base = load_certificate(EXAMPLES.parent / "proofs" / "cartpole.cert.json")
    policy = load_policy(EXAMPLES.parent / "proofs" / "cartpole.policy.json")
    cert = base
    if wrong == "eps":
        cert = dataclasses.replace(base, eps=3000 * base.eps, results=())
    elif wrong == "rate":
        cert = dataclasses.replace(base, rate=20 * base.rate, results=())
    else:
        policy = Policy(policy.problem, policy.basis, np.array([[0.0, 0.0, 15.0, 2.0]]))
    # the free piece (and the definedness checks it rests on): where these claims fail
    obls = [o for o in policy_obligations(cert, policy)
            if o.kind == "defined" or o.name == "decrease[F=free]"]
    done = check_certificate(cert, policy, backend="ivk", timeout=20, obligations=obls)
    decrease = [r for r in done.results if r.kind == "decrease"]
    assert [r.status for r in decrease] == [CANDIDATE]
    for r in decrease:
        if r.status == CANDIDATE:
            assert r.real, r  # the mapped-back point violates the plain query
            ob = next(o for o in obls if o.name == r.name)
            assert ob.query.satisfied_at(r.point, tol=1e-9), r
    assert done.verdict != "VERIFIED"


def test_whitening_keeps_exact_numbers(cartpole):
    """L's entries are short dyadics: the shell's equality is an exact rational quadratic."""
    ob = _free(_cert(cartpole.problem), cartpole)
    eq = ob.shell_query.constraints[0].expr
    for c in sp.Poly(eq, *ob.shell_query.variables[:4]).coeffs():
        assert isinstance(c, sp.Rational)


def test_every_obligation_name_fits_the_certificate_schema(cartpole):
    """The whitened shell's definedness checks print long expressions; a name over 200
    characters made the written certificate fail its own schema on recheck."""
    names = [o.name for o in policy_obligations(_cert(cartpole.problem), cartpole)]
    assert max(map(len, names)) <= 200
    assert len(set(names)) == len(names)


def test_obligation_names_do_not_depend_on_the_process(cartpole):
    """Names are compared on recheck; a digest of srepr numbered the shell's Dummies by
    creation order, so the same certificate got other names in a later process."""
    import subprocess
    import sys

    code = ("import numpy as np, sympy as sp\n"
            "from fpl_verify.files import load_problem\n"
            "from fpl_verify.basis import Basis, Policy\n"
            "import test_shell_whitening as t\n"
            "sp.Dummy('x'); sp.Dummy('y')\n"
            "p = load_problem(t.EXAMPLES / 'cartpole.json')\n"
            "pol = Policy(p, Basis.linear(p), np.array([[5.25, 7.75, 54.75, 12.75]]))\n"
            "print('\\n'.join(o.name for o in t.policy_obligations(t._cert(p), pol)))\n")
    here = [o.name for o in policy_obligations(_cert(cartpole.problem), cartpole)]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=str(EXAMPLES.parent / "tests"), check=True).stdout.splitlines()
    assert out == here
    assert any("... [" in n for n in here)  # the digests are in play
