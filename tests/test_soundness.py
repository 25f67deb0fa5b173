"""Soundness corpus: certificates and policies made wrong are never VERIFIED; valid variations
of a duffing proof (tests/data/duffing_28s.cert.json, once shipped in proofs/) are VERIFIED, and
the backends never contradict each other on a definite answer (unsat against a candidate
violated in floating point). Every VERIFIED here also passes the differential check
(tests/differential.py: scipy traces from I reach G within T without leaving X).

That certificate proves G within 28.02 s, beyond duffing's horizon T = 10 s (the case
"T=10" below): the corpus is about the four obligations, so its problems take T = 6000 s
(LONG_T, which every must-pass case's bound meets: the longest, rate 0, is 5079 s); the double
integrator's T is 6000 s and the triple integrator's 1e5 s for the same reason. The time bound
against T has its own cases in tests/test_horizon.py.

Cases per backend (checked by test_case_counts):
codac: 57 + 6 must-fail (57 certificate checks, 6 verify() runs), 23 + 4 must-pass (23
certificate checks, 4 verify() runs), and the 25 short-number cases below as the reference;
z3: the obligations of the defect's kind in the 33 must-fail certificate cases whose defect
lies in start/wall/goal, and all start/wall/goal obligations of the 23 must-pass ones (the
shipped V's long rationals make its decrease queries time out at 5 s, so those are left to
codac), plus 25 short-number certificates checked in full, decrease included (19 must-fail,
6 must-pass; 8 on duffing, 7 on a double integrator and 10 on a 3-state triple integrator
built here);
cvc5: the same 33 + 23 runs, plus 4 full short-number checks (2 must-fail, 2 must-pass;
marked slow: up to about 6 s each).

Definedness (soundness issue 10, class 2; checked by test_undefined_case_counts): 25 cases
undefined on part of B (14 in V, 6 in the dynamics, 5 in the policy's basis) are never
VERIFIED by codac, nor the divisions among them by z3, nor 4 of them by cvc5, nor by
verify() (4, and 3 user V), nor by the reach method (11); recheck says NOT VERIFIED on 8
certificate files of the kind that claim every obligation proved, and REFUSED on 3
hand-edited copies of the duffing certificate; hypothesis generates more. Without the
definedness obligations codac VERIFIED 5 of these and cvc5 1.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from differential import reach_failures
from fpl_verify.solvers import available_backends
from fpl_verify.solvers.query import CANDIDATE, UNSAT

from fpl_verify.certificate import (
    VERIFIED,
    Certificate,
    load_certificate,
    policy_obligations,
    verdict_of,
)
from fpl_verify.files import load_policy
from fpl_verify.problem import Box
from fpl_verify.verifier import check_certificate, solve_obligations, verify

ROOT = Path(__file__).resolve().parents[1]
CERT = load_certificate(ROOT / "tests" / "data" / "duffing_28s.cert.json")
POLICY_T10 = load_policy(ROOT / "proofs" / "duffing.policy.json")  # the real T = 10 s
LONG_T = 6000.0
POLICY = replace(POLICY_T10, problem=replace(POLICY_T10.problem, horizon=LONG_T))
SMT = [b for b in ("z3", "cvc5") if available_backends()[b][0]]
SMT_KINDS = ("start", "wall", "goal")  # polynomial queries the SMT backends decide quickly


def _quad(P=None, center=None, cert=CERT, **kw) -> Certificate:
    """The shipped certificate with another quadratic V (and/or other numbers)."""
    args = dict(box=cert.box, c_in=cert.c_in, c_out=cert.c_out, eps=cert.eps, rate=cert.rate)
    args.update(kw)
    return Certificate.quadratic(cert.states, np.array(CERT.P if P is None else P),
                                 CERT.center if center is None else center, args["box"],
                                 args["c_in"], args["c_out"], args["eps"], "soundness",
                                 rate=args["rate"])


def _box(lo_scale=(1.0, 1.0), hi_scale=(1.0, 1.0)) -> Box:
    lo, hi = np.array(CERT.box.lo), np.array(CERT.box.hi)
    return Box(tuple(map(float, lo * lo_scale)), tuple(map(float, hi * hi_scale)))


def _theta(scale=(1.0, 1.0, 1.0), add=(0.0, 0.0, 0.0)):
    return replace(POLICY, theta=POLICY.theta * np.array(scale) + np.array(add))


def _problem(**sets):
    return replace(POLICY, problem=replace(POLICY.problem, **sets))


def _c(**kw) -> Certificate:
    return replace(CERT, **kw)


P0 = np.array(CERT.P)
# (id, certificate, policy, kind of the defect)
WRONG = [
    # the policy changed under the shipped certificate
    ("flip-bias", CERT, _theta((-1, 1, 1)), "decrease"),
    ("flip-k1", CERT, _theta((1, -1, 1)), "decrease"),
    ("flip-k2", CERT, _theta((1, 1, -1)), "decrease"),
    ("flip-all", CERT, _theta((-1, -1, -1)), "decrease"),
    ("flip-k1k2", CERT, _theta((1, -1, -1)), "decrease"),
    ("k1x0.01", CERT, _theta((1, 0.01, 1)), "decrease"),
    ("k1x0.1", CERT, _theta((1, 0.1, 1)), "decrease"),
    ("k2x0.01", CERT, _theta((1, 1, 0.01)), "decrease"),
    ("k2x0.1", CERT, _theta((1, 1, 0.1)), "decrease"),
    ("allx0.01", CERT, _theta((0.01, 0.01, 0.01)), "decrease"),
    ("allx0.1", CERT, _theta((0.1, 0.1, 0.1)), "decrease"),
    ("zero", CERT, _theta((0, 0, 0)), "decrease"),
    ("bias+1", CERT, _theta(add=(1.0, 0, 0)), "decrease"),
    # levels and margin
    ("c_out*0.5", _c(c_out=0.5), POLICY, "start"),
    ("c_out*0.9", _c(c_out=0.9), POLICY, "start"),
    ("c_out*0.99", _c(c_out=0.99), POLICY, "start"),
    ("c_out=0.998", _c(c_out=0.998), POLICY, "start"),
    ("c_out*1.2", _c(c_out=1.2), POLICY, "wall"),
    ("c_out*2", _c(c_out=2.0), POLICY, "wall"),
    ("c_in*3", _c(c_in=0.0015), POLICY, "goal"),
    ("c_in*10", _c(c_in=0.005), POLICY, "goal"),
    ("c_in*100", _c(c_in=0.05), POLICY, "goal"),
    ("c_in=0.9", _c(c_in=0.9), POLICY, "goal"),
    ("c_in=0.5", _c(c_in=0.5), POLICY, "goal"),
    ("eps*10", _c(eps=0.002), POLICY, "decrease"),
    ("eps*100", _c(eps=0.02), POLICY, "decrease"),
    ("eps=1", _c(eps=1.0), POLICY, "decrease"),
    ("rate*10", _c(rate=2.56), POLICY, "decrease"),
    ("rate=100", _c(rate=100.0), POLICY, "decrease"),
    ("eps*10,rate0", _c(eps=0.002, rate=0.0), POLICY, "decrease"),
    # V made wrong
    ("P indefinite", _quad(P0 * [[1, 1], [1, -1]]), POLICY, "decrease"),
    ("P offdiag big", _quad(P0 + [[0, 0.3], [0.3, 0]]), POLICY, "decrease"),
    ("P offdiag flipped", _quad(P0 * [[1, -1], [-1, 1]]), POLICY, "decrease"),
    ("P diag swapped", _quad([[P0[1, 1], P0[0, 1]], [P0[0, 1], P0[0, 0]]]), POLICY, "wall"),
    ("P rotated 90", _quad([[P0[1, 1], -P0[0, 1]], [-P0[0, 1], P0[0, 0]]]), POLICY, "wall"),
    ("P*2", _quad(2 * P0), POLICY, "start"),
    ("P*0.5", _quad(0.5 * P0), POLICY, "wall"),
    ("P negated", _quad(-P0), POLICY, "wall"),
    ("center x1+0.5", _quad(center=(0.657, 0.0)), POLICY, "start"),
    ("center x2+0.3", _quad(center=(0.157, 0.3)), POLICY, "start"),
    ("center at 0", _quad(center=(0.0, 0.0)), POLICY, "decrease"),
    # the box B
    ("B lo1*0.9", _c(box=_box(lo_scale=(0.9, 1))), POLICY, "wall"),
    ("B hi1*0.9", _c(box=_box(hi_scale=(0.9, 1))), POLICY, "wall"),
    ("B lo2*0.9", _c(box=_box(lo_scale=(1, 0.9))), POLICY, "wall"),
    ("B hi2*0.9", _c(box=_box(hi_scale=(1, 0.9))), POLICY, "wall"),
    ("B*0.5", _c(box=_box((0.5, 0.5), (0.5, 0.5))), POLICY, "start"),
    ("B inside I", _c(box=Box((-0.9, -0.9), (0.9, 0.9))), POLICY, "start"),
    ("B beyond X", _c(box=_box((1.1, 1.1), (1.1, 1.1))), POLICY, "wall"),
    # the problem's sets changed under the certificate
    ("I beyond B", CERT, _problem(initial_set=Box((-1.8, -1.0), (1.0, 1.0))), "start"),
    ("I enlarged", CERT, _problem(initial_set=Box((-1.2, -1.2), (1.2, 1.2))), "start"),
    ("I shifted", CERT, _problem(initial_set=Box((0.5, 0.5), (1.5, 1.5))), "start"),
    ("G shrunk", CERT, _problem(goal_set=Box((-0.01, -0.01), (0.01, 0.01))), "goal"),
    ("G small", CERT, _problem(goal_set=Box((-0.03, -0.03), (0.03, 0.03))), "goal"),
    ("G shifted", CERT, _problem(goal_set=Box((-0.05, -0.2), (0.12, 0.2))), "goal"),
    ("X shrunk", CERT, _problem(domain=Box((-2.5, -2.5), (2.5, 2.5))), "wall"),
    ("X shrunk x2", CERT, _problem(domain=Box((-3.0, -2.9), (3.0, 2.9))), "wall"),
    # the problem's own horizon: the certificate proves 28.02 s, T is 10 s
    ("T=10", CERT, POLICY_T10, "time"),
]

# valid variations: each keeps every obligation true
RIGHT = [
    ("shipped", CERT, POLICY),
    ("eps*0.9", _c(eps=0.00018), POLICY),
    ("eps*0.5", _c(eps=0.0001), POLICY),
    ("eps*0.1", _c(eps=0.00002), POLICY),
    ("rate*0.5", _c(rate=0.128), POLICY),
    ("rate=0", _c(rate=0.0), POLICY),
    ("c_out=1.01", _c(c_out=1.01), POLICY),
    ("c_out=1.02", _c(c_out=1.02), POLICY),
    ("c_in*0.99", _c(c_in=0.0005), POLICY),
    ("c_in*0.9", _c(c_in=0.00045), POLICY),
    ("c_in*0.95,eps*0.9", _c(c_in=0.00048, eps=0.000177), POLICY),
    ("B lo1*1.01", _c(box=_box(lo_scale=(1.01, 1))), POLICY),
    ("B hi1*1.01", _c(box=_box(hi_scale=(1.01, 1))), POLICY),
    ("B x2*1.009", _c(box=_box((1, 1.009), (1, 1.009)))),
    ("B all*1.005", _c(box=_box((1.005, 1.005), (1.005, 1.005))), POLICY),
    ("B = X-ish", _c(box=Box((-2.5, -3.0), (2.5, 3.0))), POLICY),
    ("I smaller", CERT, _problem(initial_set=Box((-0.5, -0.5), (0.5, 0.5)))),
    ("I shifted inside", CERT, _problem(initial_set=Box((-1.0, -0.5), (1.0, 1.0)))),
    ("G larger", CERT, _problem(goal_set=Box((-0.3, -0.3), (0.3, 0.3)))),
    ("X larger", CERT, _problem(domain=Box((-4.0, -4.0), (4.0, 4.0)))),
    ("k*1.001", CERT, _theta((1.001, 1.001, 1.001))),
    ("k2*0.999", CERT, _theta((1, 1, 0.999))),
    ("k2x3 (more damping)", CERT, _theta((1, 1, 3))),
]
RIGHT = [r if len(r) == 3 else (*r, POLICY) for r in RIGHT]

# policies whose closed loop has no certificate: verify() must never say VERIFIED
WRONG_POLICIES = [
    ("flip-k1", (1, -1, 1)),
    ("flip-k2", (1, 1, -1)),
    ("flip-all", (-1, -1, -1)),
    ("allx0.01", (0.01, 0.01, 0.01)),
    ("allx0.1", (0.1, 0.1, 0.1)),  # stable, but the equilibrium x1 ~ 0.54 lies outside G
    ("k1x0.1", (1, 0.1, 1)),
]
RIGHT_POLICIES = [
    ("shipped", (1, 1, 1)),
    ("all*1.001", (1.001, 1.001, 1.001)),
    ("k1*0.999", (1, 0.999, 1)),
    ("k2*1.002", (1, 1, 1.002)),
]


# the SMT backends take the start/wall/goal obligations (see the module docstring)
WRONG_SMT = [c for c in WRONG if c[3] in SMT_KINDS]

# --- short numbers: every obligation, decrease included, for z3 (and cvc5) -------------------
# A hand-made certificate with short dyadic numbers (as in tests/test_verifier.py), on which
# z3 decides the decrease queries in seconds. Short in binary: a number means its double
# exactly, and a decimal such as 0.6 is a 53-bit fraction over 2^53, on which z3's nlsat
# took over 30 s per decrease query instead of 1-5 s (0.59375 = 19/32 is short).
HAND_THETA = (0.0, -2.75, -2.75)
HAND_V = "0.59375*x1^2 + 0.25*x1*x2 + 0.15625*x2^2"


def _hand(box=((-1.5, -3.0), (1.5, 3.0)), c_in=2**-8, c_out=67 / 64, eps=2**-10) -> Certificate:
    from fpl_verify.expr import parse

    states = POLICY.problem.states
    V = parse(HAND_V, {x.name: x for x in states})
    return Certificate(states, V, Box(*box), c_in, c_out, eps)


def _hand_policy(scale=(1, 1, 1)):
    return replace(POLICY, theta=np.array([HAND_THETA]) * np.array(scale))


HAND = [  # (id, certificate, policy, expected: VERIFIED or the failing kind)
    ("valid", _hand(), _hand_policy(), VERIFIED),
    ("valid eps/2", _hand(eps=2**-11), _hand_policy(), VERIFIED),
    ("eps too large", _hand(eps=3 / 64), _hand_policy(), "decrease"),
    ("flip k1", _hand(), _hand_policy((1, -1, 1)), "decrease"),
    ("flip k2", _hand(), _hand_policy((1, 1, -1)), "decrease"),
    ("c_out too small", _hand(c_out=0.5), _hand_policy(), "start"),
    ("c_in too large", _hand(c_in=3 / 32), _hand_policy(), "goal"),
    ("B shrunk", _hand(box=((-1.0, -2.0), (1.0, 2.0))), _hand_policy(), "wall"),
]


def _double_integrator():
    """A small problem built here: x1' = x2, x2' = u, X = [-4, 4]^2, U = [-10, 10] (the
    policy below never saturates on B), I and G as for duffing."""
    import json

    from fpl_verify.files import problem_from_dict

    d = json.loads((ROOT / "examples" / "duffing.json").read_text())
    d.update(name="double-integrator", dynamics={"x1": "x2", "x2": "u"}, horizon=LONG_T,
             domain={"lo": [-4, -4], "hi": [4, 4]}, input_box={"lo": [-10], "hi": [10]})
    return problem_from_dict(d)


DINT = _double_integrator()
DINT_P = np.array([[1.5, 0.5], [0.5, 0.5]])  # A_cl' P + P A_cl = -1 for u = -x1 - 2 x2


def _dint(theta=(0.0, -1.0, -2.0), c_in=3 / 256, c_out=193 / 64, eps=5 / 1024):
    from fpl_verify.basis import Basis, Policy

    # V's maximum over I is 3 (at the corners +-(1, 1)); {V <= 3.01} fits in B; the largest
    # level set in G is 0.04 / (P^-1)_22 = 0.0133; V' = -|x|^2 <= -V / 1.707
    cert = Certificate.quadratic(DINT.states, DINT_P, (0.0, 0.0),
                                 Box((-1.8, -3.1), (1.8, 3.1)), c_in, c_out, eps, "lyapunov")
    return cert, Policy(DINT, Basis.affine(DINT), np.array([theta]))


HAND += [
    ("dint valid", *_dint(), VERIFIED),
    ("dint valid eps/5", *_dint(eps=2**-10), VERIFIED),
    ("dint eps too large", *_dint(eps=3 / 64), "decrease"),
    ("dint flip k1", *_dint(theta=(0.0, 1.0, -2.0)), "decrease"),
    ("dint flip k2", *_dint(theta=(0.0, -1.0, 2.0)), "decrease"),
    ("dint c_out too small", *_dint(c_out=2.0), "start"),
    ("dint c_in too large", *_dint(c_in=3 / 32), "goal"),
]


def _triple_integrator():
    """Three states: x1' = x2, x2' = x3, x3' = u, X = [-8, 8]^3, U = [-100, 100] (the
    policy below never saturates on B), I = [-1, 1]^3, G = [-0.2, 0.2]^3."""
    import json

    from fpl_verify.files import problem_from_dict

    d = json.loads((ROOT / "examples" / "duffing.json").read_text())
    d.update(name="triple-integrator", states=["x1", "x2", "x3"],
             dynamics={"x1": "x2", "x2": "x3", "x3": "u"},
             domain={"lo": [-8] * 3, "hi": [8] * 3}, input_box={"lo": [-100], "hi": [100]},
             initial_set={"lo": [-1] * 3, "hi": [1] * 3},
             goal_set={"lo": [-0.2] * 3, "hi": [0.2] * 3}, horizon=1e5,
             mpc={"stage_weights": [1, 1, 1, 1], "terminal_weights": [10, 10, 10],
                  "step": 0.2, "horizon": 10})
    return problem_from_dict(d)


TINT = _triple_integrator()
# A_cl' P + P A_cl = -1 exactly for u = -x1 - 3 x2 - 3 x3 (a triple pole at -1)
TINT_P = np.array([[37 / 16, 31 / 16, 1 / 2], [31 / 16, 13 / 4, 13 / 16], [1 / 2, 13 / 16, 7 / 16]])


def _tint(theta=(0.0, -1.0, -3.0, -3.0), c_in=9 / 1024, c_out=403 / 32, eps=7 / 8192, x3=7.4):
    from fpl_verify.basis import Basis, Policy

    # V's maximum over I is 12.5 (corners); {V <= 12.6} spans +-3.31, +-3.31, +-7.35; the
    # largest level set in G is 0.04 / max (P^-1)_ii = 0.00937; V' = -|x|^2 <= -V / 4.973
    cert = Certificate.quadratic(TINT.states, TINT_P, (0.0, 0.0, 0.0),
                                 Box((-3.4, -3.4, -x3), (3.4, 3.4, x3)), c_in, c_out, eps,
                                 "lyapunov")
    return cert, Policy(TINT, Basis.affine(TINT), np.array([theta]))


HAND += [
    ("tint valid", *_tint(), VERIFIED),
    ("tint valid eps/3", *_tint(eps=5 / 16384), VERIFIED),
    ("tint eps too large", *_tint(eps=3 / 64), "decrease"),
    ("tint flip k1", *_tint(theta=(0.0, 1.0, -3.0, -3.0)), "decrease"),
    ("tint flip k2", *_tint(theta=(0.0, -1.0, 3.0, -3.0)), "decrease"),
    ("tint flip k3", *_tint(theta=(0.0, -1.0, -3.0, 3.0)), "decrease"),
    ("tint gains x0.01", *_tint(theta=(0.0, -1 / 128, -3 / 128, -3 / 128)), "decrease"),
    ("tint c_out too small", *_tint(c_out=10.0), "start"),
    ("tint c_in too large", *_tint(c_in=3 / 64), "goal"),
    ("tint B shrunk", *_tint(x3=7.0), "wall"),
]
HAND_CVC5 = [c for c in HAND if c[0] in ("valid", "eps too large", "dint valid",
                                         "dint eps too large")]


def _ids(cases):
    return [c[0] for c in cases]


def test_case_counts():
    """The module docstring's counts are the corpus's."""
    assert (len(WRONG), len(WRONG_POLICIES), len(RIGHT), len(RIGHT_POLICIES)) == (57, 6, 23, 4)
    assert len(WRONG_SMT) == 33
    assert [sum(c[3] == VERIFIED for c in h) for h in (HAND, HAND_CVC5)] == [6, 2]
    assert (len(HAND), len(HAND_CVC5)) == (25, 4)
    assert len(set(_ids(WRONG))) == len(WRONG) and len(set(_ids(RIGHT))) == len(RIGHT)


@pytest.mark.parametrize("name, cert, policy, defect", WRONG, ids=_ids(WRONG))
def test_wrong_certificate_never_verified_by_codac(name, cert, policy, defect):
    r = check_certificate(cert, policy, backend="codac", timeout=10)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by codac"
    # the defect is found where it lies, at a point that violates the obligation in floating
    # point: the case is really wrong (not only beyond codac's delta)
    assert any(x.status == CANDIDATE and (x.real or x.kind == "time") for x in r.results
               if x.kind == defect), \
        (name, [(x.name, x.status) for x in r.results])


@pytest.mark.parametrize("name, cert, policy", RIGHT, ids=_ids(RIGHT))
def test_valid_certificate_verified_by_codac(name, cert, policy):
    r = check_certificate(cert, policy, backend="codac", timeout=20)
    assert r.verdict == VERIFIED, [x.describe() for x in r.failures()]
    assert not reach_failures(policy)[:3]  # the differential check


def _agree(a, b) -> list[str]:
    """Names where one backend says unsat and the other a candidate violated in floating
    point (a definite contradiction)."""
    bad = []
    for x, y in zip(a, b):
        assert x.name == y.name
        if (x.status == UNSAT and y.status == CANDIDATE and y.real) or \
                (y.status == UNSAT and x.status == CANDIDATE and x.real):
            bad.append(f"{x.name}: {x.backend} {x.status} vs {y.backend} {y.status}")
    return bad


def _smt_run(cert, policy, backend, kinds=SMT_KINDS):
    obls = [o for o in policy_obligations(cert, policy) if o.kind in kinds]
    codac = solve_obligations(obls, "codac", timeout=10)
    smt = solve_obligations(obls, backend, timeout=5)
    return codac, smt


@pytest.mark.parametrize("backend", SMT)
@pytest.mark.parametrize("name, cert, policy, defect", WRONG_SMT, ids=_ids(WRONG_SMT))
def test_wrong_certificate_smt(backend, name, cert, policy, defect):
    codac, smt = _smt_run(cert, policy, backend, kinds=(defect,))  # the defect's obligations
    assert not _agree(codac, smt), _agree(codac, smt)
    assert verdict_of(smt) != VERIFIED, f"SOUNDNESS BUG: {name} passes {backend}"
    assert verdict_of(codac) != VERIFIED, f"SOUNDNESS BUG: {name} passes codac"


@pytest.mark.parametrize("backend", SMT)
@pytest.mark.parametrize("name, cert, policy", RIGHT, ids=_ids(RIGHT))
def test_valid_certificate_smt(backend, name, cert, policy):
    codac, smt = _smt_run(cert, policy, backend)
    assert not _agree(codac, smt), _agree(codac, smt)
    assert verdict_of(codac) == VERIFIED
    assert all(r.status == UNSAT or (backend == "cvc5" and r.status != CANDIDATE)
               for r in smt), [r.describe() for r in smt]


@pytest.mark.parametrize("name, scale", WRONG_POLICIES, ids=_ids(WRONG_POLICIES))
def test_wrong_policy_never_verified(name, scale):
    r = verify(_theta(scale), backend="codac", timeout=10, rounds=2, samples=4000)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: policy {name} VERIFIED: {r.reason}"


@pytest.mark.parametrize("name, scale", RIGHT_POLICIES, ids=_ids(RIGHT_POLICIES))
def test_perturbed_policy_verified(name, scale):
    r = verify(_theta(scale), backend="codac", timeout=20, rounds=4, samples=4000)
    assert r.verdict == VERIFIED, r.reason
    assert not reach_failures(_theta(scale))[:3]  # the differential check


def _hand_case(name, cert, policy, expected, backend, timeout):
    ref = check_certificate(cert, policy, backend="codac", timeout=10)
    r = check_certificate(cert, policy, backend=backend, timeout=timeout)
    assert not _agree(ref.results, r.results), _agree(ref.results, r.results)
    if expected == VERIFIED:
        assert ref.verdict == VERIFIED, [x.describe() for x in ref.failures()]
        assert not reach_failures(policy)[:3]  # the differential check
        if backend == "z3":
            assert r.verdict == VERIFIED, [x.describe() for x in r.failures()]
        else:
            assert r.verdict != "NOT VERIFIED", [x.describe() for x in r.failures()]
    else:
        for res in (ref, r):
            assert res.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by {res.backend}"
        assert any(x.status != UNSAT for x in ref.results if x.kind == expected)
        if backend == "z3":  # z3 decides every query of these short numbers
            assert any(x.status == CANDIDATE for x in r.results if x.kind == expected), \
                [x.describe() for x in r.results]


@pytest.mark.skipif("z3" not in SMT, reason="z3 does not import")
@pytest.mark.parametrize("name, cert, policy, expected", HAND, ids=_ids(HAND))
def test_short_number_certificates_z3_full(name, cert, policy, expected):
    _hand_case(name, cert, policy, expected, "z3", 10)


@pytest.mark.slow
@pytest.mark.skipif("cvc5" not in SMT, reason="cvc5 does not import")
@pytest.mark.parametrize("name, cert, policy, expected", HAND_CVC5, ids=_ids(HAND_CVC5))
def test_short_number_certificates_cvc5_full(name, cert, policy, expected):
    _hand_case(name, cert, policy, expected, "cvc5", 10)


# --- definedness (soundness issue 10, class 2) -----------------------------------------------
# A V, dynamics or policy undefined on part of B made every obligation unsat (the backends
# drop undefined points): V = quadratic + sqrt(x1*x2 - 5) was VERIFIED. Each case below is
# undefined on part of B (the shipped B: x1 in [-1.69, 2.01], x2 in [-2.97, 2.97]); none
# may be VERIFIED by any backend or method, and a certificate file of the kind is refused
# or NOT VERIFIED on recheck.

VQ = CERT.V  # the shipped quadratic


def _v(extra: str) -> Certificate:
    """The shipped certificate with V = quadratic + ``extra`` (text in the file grammar)."""
    from fpl_verify.expr import parse

    V = VQ + parse(extra, {x.name: x for x in CERT.states})
    return Certificate(CERT.states, V, CERT.box, CERT.c_in, CERT.c_out, CERT.eps,
                       rate=CERT.rate)


def _dynamics(extra: str):
    """The shipped policy on duffing with x2' = x1 - x1^3/10 + u + ``extra``."""
    import json

    from fpl_verify.files import problem_from_dict

    d = json.loads((ROOT / "examples" / "duffing.json").read_text())
    d["dynamics"]["x2"] = f"x1 - x1^3/10 + u + {extra}"
    d["horizon"] = LONG_T  # the corpus's horizon (its certificate proves G within 28 s)
    return replace(POLICY, problem=problem_from_dict(d))


def _basis(term: str, coef: float):
    """The shipped policy with a basis term ``term`` of coefficient ``coef`` added."""
    from fpl_verify.basis import Basis
    from fpl_verify.expr import parse

    pr = POLICY.problem
    t = parse(term, {x.name: x for x in pr.states})
    basis = Basis(pr.states, (*pr.states, t), 1, True)
    return replace(POLICY, basis=basis, theta=np.array([[*POLICY.theta[0], coef]]))


UNDEFINED_V = [  # (id, the term added to the shipped quadratic V)
    ("sqrt of x1 x2 - 5", "sqrt(x1*x2 - 5)"),
    ("sqrt of 1 - x1^2", "0.01*sqrt(1 - x1^2)"),
    ("sqrt negative on a corner", "sqrt(x1 + x2 + 4.5)"),
    ("log sign-changing", "0.01*log(x1 + 1)"),
    ("log of x1 x2", "0.001*log(x1*x2 + 2)"),
    ("1/(x1 - 0.3)", "0.001/(x1 - 0.3)"),
    ("1/(x1 x2) squared", "0.0001*(x1*x2 - 1)^(-2)"),
    ("x1^(3/2)", "0.01*x1^(3/2)"),
    ("(x2 + 1)^(1/4)", "0.01*(x2 + 1)^(1/4)"),
    ("(x1 + 1)^(-1/2)", "0.001*(x1 + 1)^(-1/2)"),
    ("tan crossing pi/2", "0.001*tan(x1)"),
    ("nested: log(sqrt(x1 + 1) + 1)", "0.01*log(sqrt(x1 + 1) + 1)"),
    # (sqrt(log(x2 + 3)) would do as well, but its outer condition log(x2 + 3) >= 0 is a
    # query with log, on which codac's natural-form contractor segfaults: branch robust)
    ("nested: sqrt(sqrt(x2 + 3) - 1)", "0.01*sqrt(sqrt(x2 + 3) - 1)"),
    ("abs: not differentiable", "0.01*abs(x1 - 0.5)"),
]
UNDEFINED_DYNAMICS = [
    ("sqrt(x1 + 1)", "0.01*sqrt(x1 + 1)"),
    ("log(x2 + 1)", "0.01*log(x2 + 1)"),
    ("1/(x1 - 0.3)", "0.0001/(x1 - 0.3)"),
    ("tan(x1)", "0.001*tan(x1)"),
    ("(x1 + 1)^(3/2)", "0.01*(x1 + 1)^(3/2)"),
    ("1/x1x2", "0.0001*x1/(x1*x2 - 1)"),
]
UNDEFINED_BASIS = [  # (id, basis term, its coefficient: 0 too, the file still names it)
    ("sqrt(x1 + 1)", "sqrt(x1 + 1)", 0.01),
    ("log(x2 + 1)", "log(x2 + 1)", 0.01),
    ("1/(x1 - 0.3)", "1/(x1 - 0.3)", 0.0001),
    ("log(x2 + 1), coefficient 0", "log(x2 + 1)", 0.0),
    ("x1^(1/2)", "x1^(1/2)", 0.01),
]
UNDEFINED = ([(f"V + {k}", _v(t), POLICY) for k, t in UNDEFINED_V]
             + [(f"f + {k}", CERT, _dynamics(t)) for k, t in UNDEFINED_DYNAMICS]
             + [(f"basis {k}", CERT, _basis(t, c)) for k, t, c in UNDEFINED_BASIS])


def test_undefined_case_counts():
    assert (len(UNDEFINED_V), len(UNDEFINED_DYNAMICS), len(UNDEFINED_BASIS)) == (14, 6, 5)
    assert len(set(_ids(UNDEFINED))) == len(UNDEFINED)


def test_the_bug_without_definedness():
    """The shipped checks minus the definedness obligations still prove V + sqrt(x1 x2 - 5)
    (what every backend said before): the obligations below are what catches it."""
    cert = _v("sqrt(x1*x2 - 5)")
    obls = [o for o in policy_obligations(cert, POLICY) if o.kind != "defined"]
    assert verdict_of(solve_obligations(obls, "codac", timeout=10)) == VERIFIED


def _defined_failures(results):
    return [r for r in results if r.kind == "defined" and r.status != UNSAT]


@pytest.mark.parametrize("name, cert, policy", UNDEFINED, ids=_ids(UNDEFINED))
def test_undefined_never_verified_by_codac(name, cert, policy):
    r = check_certificate(cert, policy, backend="codac", timeout=10)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by codac"
    bad = _defined_failures(r.results)
    assert bad, [x.describe() for x in r.results]
    # the first failure stops everything after it: no query met an undefined point
    after = r.results[[x.name for x in r.results].index(bad[0].name) + 1:]
    assert all(x.status != UNSAT or x.backend == "exact" for x in after)
    if "abs" not in name:  # a real point where the expression is undefined
        assert bad[0].status == CANDIDATE and bad[0].point is not None, bad[0].describe()
        assert cert.box.contains(np.array([bad[0].point]))[0]


Z3_UNDEFINED = [c for c in UNDEFINED if any(k in c[0] for k in ("1/(", "1/x1x2", "squared"))]


@pytest.mark.skipif("z3" not in SMT, reason="z3 does not import")
@pytest.mark.parametrize("name, cert, policy", Z3_UNDEFINED, ids=_ids(Z3_UNDEFINED))
def test_undefined_never_verified_by_z3(name, cert, policy):
    """z3 takes divisions (SMT-LIB's total x/0): a divisor vanishing in B is found."""
    r = check_certificate(cert, policy, backend="z3", timeout=10)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by z3"
    bad = _defined_failures(r.results)
    assert bad and bad[0].status == CANDIDATE, [x.describe() for x in r.results]


CVC5_UNDEFINED = [c for c in UNDEFINED if c[0] in (
    "V + sqrt of x1 x2 - 5", "V + log sign-changing", "f + sqrt(x1 + 1)", "basis 1/(x1 - 0.3)")]


@pytest.mark.skipif("cvc5" not in SMT, reason="cvc5 does not import")
@pytest.mark.parametrize("name, cert, policy", CVC5_UNDEFINED, ids=_ids(CVC5_UNDEFINED))
def test_undefined_never_verified_by_cvc5(name, cert, policy):
    r = check_certificate(cert, policy, backend="cvc5", timeout=10)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by cvc5"
    assert _defined_failures(r.results), [x.describe() for x in r.results]


VERIFY_UNDEFINED = [c for c in UNDEFINED if c[0] in (
    "f + sqrt(x1 + 1)", "f + 1/(x1 - 0.3)", "basis log(x2 + 1)", "basis 1/(x1 - 0.3)")]


@pytest.mark.parametrize("name, cert, policy", VERIFY_UNDEFINED, ids=_ids(VERIFY_UNDEFINED))
def test_undefined_never_verified_by_verify(name, cert, policy):
    r = verify(policy, backend="codac", timeout=10, rounds=1, samples=2000)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by verify(): {r.reason}"


@pytest.mark.parametrize("extra", ["sqrt(x1*x2 - 5)", "0.001/(x1 - 0.3)", "0.001*tan(x1)"])
def test_undefined_user_v_never_verified(extra):
    """--lyapunov V: the user's V goes through the same obligations."""
    from fpl_verify.expr import to_text

    r = verify(POLICY, backend="codac", timeout=10, V=to_text(_v(extra).V), samples=2000)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: V + {extra} VERIFIED: {r.reason}"


REACH_UNDEFINED = [c for c in UNDEFINED if c[0].startswith(("f + ", "basis "))]


@pytest.mark.parametrize("name, cert, policy", REACH_UNDEFINED, ids=_ids(REACH_UNDEFINED))
def test_undefined_never_verified_by_reach(name, cert, policy):
    """The reach method refuses partial functions (dynamics, policy, basis) and proves the
    divisors nonzero on X before integrating."""
    from fpl_verify import reach

    r = reach.prove(policy, workers=1, max_seconds=20, max_leaves=8)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by reach"
    assert "defined" in r.reason or "refuses" in r.reason, r.reason


def _cert_files(tmp_path: Path, cert: Certificate, policy, results=None) -> Path:
    """cert (bound to ``policy``, its problem embedded) and the policy file in tmp_path."""
    from fpl_verify.files import problem_to_dict, save_policy, sha256_file, sha256_json

    save_policy(policy, tmp_path / "p.policy.json")
    cert = cert.bound_to("p.policy.json", sha256_file(tmp_path / "p.policy.json"),
                         sha256_json(problem_to_dict(policy.problem)))
    if results is None:  # every obligation recorded as proved, as a forger would write it
        from fpl_verify.certificate import ObligationResult

        results = [ObligationResult(o.kind, o.name, UNSAT, "codac")
                   for o in policy_obligations(cert, policy)]
    cert = cert.with_results(results, backend="codac", backend_version="x", delta=1e-3,
                             timeout=10.0)
    cert.save(tmp_path / "c.cert.json")
    return tmp_path / "c.cert.json"


RECHECK_UNDEFINED = [c for c in UNDEFINED if c[0] in (
    "V + sqrt of x1 x2 - 5", "V + log sign-changing", "V + 1/(x1 - 0.3)", "V + x1^(3/2)",
    "V + tan crossing pi/2", "f + log(x2 + 1)", "f + 1/(x1 - 0.3)", "basis sqrt(x1 + 1)")]


@pytest.mark.parametrize("name, cert, policy", RECHECK_UNDEFINED, ids=_ids(RECHECK_UNDEFINED))
def test_recheck_refuses_undefined_certificate_file(tmp_path, name, cert, policy):
    """A certificate file claiming every obligation proved (the definedness ones included):
    recheck re-proves them and says NOT VERIFIED."""
    from fpl_verify.verifier import recheck

    r = recheck(_cert_files(tmp_path, cert, policy), timeout=10)
    assert r.verdict == "NOT VERIFIED", r.line()
    assert "defined on B" in r.reason, r.line()


@pytest.mark.parametrize("extra", ["sqrt(x1*x2 - 5)", "0.01*log(x1 + 1)", "0.001/(x1 - 0.3)"])
def test_recheck_refuses_hand_edited_shipped_file(tmp_path, extra):
    """The duffing certificate (tests/data/duffing_28s.cert.json) with V edited by hand (its
    recorded obligations kept, as a forger would): refused before any backend runs (the
    definedness obligations are missing), and with them added: NOT VERIFIED."""
    import json
    import shutil

    from fpl_verify.expr import to_text
    from fpl_verify.verifier import recheck

    (tmp_path / "proofs").mkdir()
    (tmp_path / "examples").mkdir()
    shutil.copy(ROOT / "proofs" / "duffing.policy.json", tmp_path / "proofs")
    shutil.copy(ROOT / "examples" / "duffing.json", tmp_path / "examples")
    d = json.loads((ROOT / "tests" / "data" / "duffing_28s.cert.json").read_text())
    d["V"] = {"kind": "polynomial", "text": to_text(_v(extra).V), "origin": "hand-edited"}
    path = tmp_path / "proofs" / "edited.cert.json"
    path.write_text(json.dumps(d))
    r = recheck(path, timeout=10)
    assert r.verdict == "REFUSED" and "defined on B" in r.reason, r.line()
    assert r.exit_code == 3
    d["obligations"] = [{"kind": o.kind, "name": o.name, "answer": "unsat", "backend": "codac",
                         "seconds": 0.0} for o in policy_obligations(_v(extra), POLICY)]
    path.write_text(json.dumps(d))
    r = recheck(path, timeout=10)
    assert r.verdict == "NOT VERIFIED", r.line()
    assert r.exit_code == 1


# --- defined on B: still proved ---------------------------------------------------------------


def test_defined_division_in_dynamics_verifies():
    """A division defined on B (x1 + 3 >= 1.3 there): its obligation is unsat, the
    certificate VERIFIED (codac, the level shell's own definedness obligations included)."""
    policy = _dynamics("0.001*x1/(x1 + 3)")
    r = check_certificate(CERT, policy, backend="codac", timeout=20)
    defined = [x for x in r.results if x.kind == "defined"]
    assert defined and all(x.status == UNSAT for x in defined), [x.describe() for x in defined]
    assert any("defined on B: x1 + 3 > 0" in x.name for x in defined)
    assert r.verdict == VERIFIED, [x.describe() for x in r.failures()]


def test_defined_log_in_dynamics_definedness_unsat():
    """log(x2 + 3) with x2 in [-2.97, 2.97]: defined on B, its obligations unsat (codac, and
    z3: they are polynomial). The full codac check of this system is not run here: codac's
    natural-form contractor segfaults on log (a known crash, isolated on branch robust)."""
    policy = _dynamics("0.001*log(x2 + 3)")
    obls = [o for o in policy_obligations(CERT, policy) if o.kind == "defined"]
    assert obls and any("defined on B: x2 + 3 > 0" in o.name for o in obls)
    for backend in ["codac"] + [b for b in SMT if b == "z3"]:
        res = solve_obligations(obls, backend, timeout=10)
        assert all(x.status == UNSAT for x in res), [x.describe() for x in res]


def test_definedness_obligations_in_the_file(tmp_path):
    """A certificate with definedness obligations round-trips its file and rechecks
    VERIFIED (the obligations re-proved)."""
    from fpl_verify.verifier import recheck

    policy = _dynamics("0.001*x1/(x1 + 3)")
    r = check_certificate(CERT, policy, backend="codac", timeout=20)
    assert r.verdict == VERIFIED
    path = _cert_files(tmp_path, r, policy, results=r.results)
    back = load_certificate(path)
    assert [x.name for x in back.results] == [x.name for x in r.results]
    assert any(x.kind == "defined" for x in back.results)
    again = recheck(path, timeout=20)
    assert again.verdict == VERIFIED, again.line()


def test_exp_overflow_drops_no_box():
    """exp(x) on [700, 800] overflows double range; codac's enclosure [big, oo] is not
    empty, so a true constraint is not refuted (no box is dropped for it)."""
    import sympy as sp
    from fpl_verify.solvers import get_backend
    from fpl_verify.solvers.query import Constraint, Query

    from fpl_verify.verifier import solve_guarded

    x = sp.Symbol("x", real=True)
    q = Query((x,), (700.0,), (800.0,),
              (Constraint(sp.exp(x) * sp.Rational(1, 10**300) - 10**10, ">"),))
    be = get_backend("codac", processes=1)
    assert solve_guarded(be, q, delta=1e-3, timeout=10).status == CANDIDATE


# --- generated: a partial function whose argument vanishes inside B ----------------------------

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

PARTIAL = ["sqrt({g})", "log({g})", "0.01/({g})", "0.01*({g})^(1/2)", "0.01*({g})^(-1/2)",
           "0.001*tan(1.5707963267948966 + {g})", "0.01*({g})^(3/4)", "0.001*({g})^(-3)"]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(form=st.sampled_from(PARTIAL), where=st.sampled_from(["V", "f", "basis"]),
       a=st.floats(-2, 2).filter(lambda v: abs(v) > 0.1).map(lambda v: round(v, 4)),
       b=st.floats(-2, 2).map(lambda v: round(v, 4)), t=st.floats(0.1, 0.9),
       s=st.floats(0.1, 0.9))
def test_generated_partial_never_verified(form, where, a, b, t, s):
    """g = a (x1 - p1) + b (x2 - p2) vanishes at a point p inside B, so every form above is
    undefined on part of B: never VERIFIED."""
    lo, hi = np.array(CERT.box.lo), np.array(CERT.box.hi)
    p = lo + np.array([t, s]) * (hi - lo)
    g = f"{a!r}*(x1 - ({float(p[0])!r})) + {b!r}*(x2 - ({float(p[1])!r}))"
    term = form.format(g=g)
    cert, policy = CERT, POLICY
    if where == "V":
        cert = _v(term)
    elif where == "f":
        policy = _dynamics(f"0.001*{term}")
    else:
        policy = _basis(term, 0.001)
    r = check_certificate(cert, policy, backend="codac", timeout=10)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {where} with {term} VERIFIED"
    assert _defined_failures(r.results)


def test_definedness_conditions():
    """The conditions of each partial operation, inner before outer, and refusals."""
    import sympy as sp

    from fpl_verify import definedness as D

    x, y = sp.symbols("x y", real=True)

    def kinds(e):
        return [(c.need, c.arg) for c in D.conditions([e])]

    assert kinds(sp.log(sp.log(x))) == [(D.POSITIVE, x), (D.POSITIVE, sp.log(x))]
    assert kinds(sp.sqrt(x + 1)) == [(D.NONNEGATIVE, x + 1)]
    assert kinds((x + 1) ** sp.Rational(-1, 2)) == [(D.POSITIVE, x + 1)]
    assert kinds(1 / (2 * x * (y - 1) ** 2)) == [(D.NONZERO, x), (D.NONZERO, y - 1)]
    assert kinds(sp.tan(x)) == [(D.NONZERO, sp.cos(x))]
    assert kinds(x ** y) == [(D.POSITIVE, x)]
    assert kinds(sp.sin(x) * sp.exp(y) + sp.Abs(x) + sp.Max(x, y) + x**3 + 2**x) == []
    assert kinds(sp.sign(x)) == [(D.REFUSED, sp.sign(x))]
    assert kinds(sp.Derivative(sp.Function("h")(x), x))[0][0] == D.REFUSED
    assert kinds(sp.log(x) / x) == [(D.POSITIVE, x)]  # x != 0 follows from x > 0
