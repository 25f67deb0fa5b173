"""VERIFIED bounds the time by the horizon T (soundness issue 10, class 5).

A certificate proves "G within its bound"; it is VERIFIED only when that bound, computed in
exact rationals from the certificate's own numbers, is at most the problem's T; a re-check
recomputes it and never reads the file's reach_time. Cases: bounds beyond T by a lot and by a
hair, exactly T, the rate form (a logarithm, enclosed rigorously), a slow closed loop that
really reaches G only after T (no method may verify it, the falsifier finds it), hand-edited
files, and generated certificates.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from fractions import Fraction
from pathlib import Path

import mpmath
import numpy as np
import pytest
from differential import reach_failures
from fpl_verify.solvers.query import CANDIDATE, UNSAT
from hypothesis import given, settings
from hypothesis import strategies as st

from fpl_verify.basis import Basis, Policy
from fpl_verify.certificate import (
    NOT_VERIFIED,
    VERIFIED,
    Certificate,
    ln_bounds,
    load_certificate,
    meets_horizon,
    reach_time_bound,
    time_obligation,
    upward_float,
)
from fpl_verify.expr import parse
from fpl_verify.files import load_policy, problem_from_dict
from fpl_verify.problem import Box
from fpl_verify.verifier import check_certificate, recheck, verify

ROOT = Path(__file__).resolve().parents[1]
OLD = ROOT / "tests" / "data" / "duffing_28s.cert.json"  # proves 28.02 s; duffing's T is 10 s


def _problem(**changes):
    d = json.loads((ROOT / "examples" / "duffing.json").read_text())
    d.update(changes)
    return problem_from_dict(d)


# --- the double integrator of the soundness corpus, with dyadic numbers --------------------------
# c_out - c_in = 3 and eps = 2^-8 exactly (in every reading of the decimals): bound 768 s.
DINT_P = np.array([[1.5, 0.5], [0.5, 0.5]])  # A_cl' P + P A_cl = -1 for u = -x1 - 2 x2


def _dint(horizon: float, c_in=0.0078125, c_out=3.0078125, eps=0.00390625, rate=0.0):
    pr = _problem(name="double-integrator", dynamics={"x1": "x2", "x2": "u"},
                  domain={"lo": [-4, -4], "hi": [4, 4]}, input_box={"lo": [-10], "hi": [10]},
                  horizon=horizon)
    cert = Certificate.quadratic(pr.states, DINT_P, (0.0, 0.0), Box((-1.8, -3.1), (1.8, 3.1)),
                                 c_in, c_out, eps, "lyapunov", rate=rate)
    return cert, Policy(pr, Basis.affine(pr), np.array([[0.0, -1.0, -2.0]]))


def test_bound_exactly_T_is_verified():
    cert, policy = _dint(768.0)
    assert reach_time_bound(cert) == (Fraction(768), Fraction(768))
    r = check_certificate(cert, policy, backend="codac", timeout=20)
    assert r.verdict == VERIFIED, [x.describe() for x in r.failures()]
    t = [x for x in r.results if x.kind == "time"]
    assert len(t) == 1 and t[0].status == UNSAT
    assert t[0].reason.startswith("proves G within 768 s, the horizon T is 768 s")
    assert not reach_failures(policy)[:3]  # the differential check of this VERIFIED


@pytest.mark.parametrize("horizon", [768 / (1 + 1e-12), math.nextafter(768.0, 0.0), 767.0, 10.0])
def test_bound_beyond_T_by_a_hair_or_a_lot_is_not_verified(horizon):
    cert, policy = _dint(horizon)
    assert reach_time_bound(cert)[0] > Fraction(horizon)
    r = check_certificate(cert, policy, backend="codac", timeout=20)
    assert r.verdict == NOT_VERIFIED
    bad = [x for x in r.results if x.status != UNSAT]
    assert [x.kind for x in bad] == ["time"] and bad[0].status == CANDIDATE  # the only defect
    # both numbers, the bound never printed as T
    assert "proves G within 768 s" in bad[0].reason
    assert f"the horizon T is {horizon!r}".removesuffix(".0") in bad[0].reason


def test_rate_form_is_bounded_rigorously_at_the_double_next_to_the_bound():
    # V' = -|x|^2 <= -V / 1.707 on the double integrator: rate 0.5, eps 0.005
    cert, _ = _dint(10.0, c_in=0.012, c_out=3.01, eps=0.005, rate=0.5)
    lo, hi = reach_time_bound(cert)
    assert 0 < hi - lo < Fraction(1, 10**30)
    mpmath.mp.dps = 60
    # the numbers as the proof reads them: the doubles 3.01, 0.012, 0.005, exactly
    exact = mpmath.log1p(mpmath.mpf(1) / 2 * (mpmath.mpf(3.01) - mpmath.mpf(0.012))
                         / mpmath.mpf(0.005)) * 2
    tol = mpmath.mpf(10) ** -50
    assert mpmath.mpf(lo.numerator) / lo.denominator <= exact + tol
    assert mpmath.mpf(hi.numerator) / hi.denominator >= exact - tol
    above = upward_float(hi)
    below = math.nextafter(float(lo), 0.0)
    while Fraction(below) >= lo:
        below = math.nextafter(below, 0.0)
    assert meets_horizon(cert, above) is True
    assert meets_horizon(cert, below) is False
    pr = _dint(below)[1].problem
    assert time_obligation(cert, pr).decided == CANDIDATE
    assert time_obligation(cert, replace(pr, horizon=above)).decided == UNSAT


@given(st.fractions(min_value=1, max_value=10**12, max_denominator=10**9))
@settings(max_examples=200, deadline=None)
def test_ln_bounds_enclose_the_logarithm(z):
    lo, hi = ln_bounds(z)
    mpmath.mp.dps = 80
    exact = mpmath.log(mpmath.mpf(z.numerator) / z.denominator)
    tol = mpmath.mpf(10) ** -60
    assert mpmath.mpf(lo.numerator) / lo.denominator <= exact + tol
    assert mpmath.mpf(hi.numerator) / hi.denominator >= exact - tol
    assert hi - lo < Fraction(1, 10**25)


# --- a slow closed loop: x' = -0.01 x reaches G = [-0.1, 0.1] from x = 1 only after 230 s --------


def _slow(gain=0.01, horizon=10.0):
    pr = problem_from_dict({
        "format": "fpl-verify/problem/1", "name": "slow", "states": ["x"], "inputs": ["u"],
        "dynamics": {"x": "u"}, "domain": {"lo": [-2], "hi": [2]},
        "input_box": {"lo": [-1], "hi": [1]}, "initial_set": {"lo": [0.9], "hi": [1]},
        "goal_set": {"lo": [-0.1], "hi": [0.1]}, "horizon": horizon,
        "mpc": {"stage_weights": [1, 1], "terminal_weights": [10], "step": 0.2, "horizon": 10},
        "basis": "affine"})
    return Policy(pr, Basis.affine(pr), np.array([[0.0, -gain]]))


def _slow_certificate(policy, gain=0.01):
    # V = x^2, V' = -2 gain V: every obligation but the time holds (rate gain, eps tiny)
    x = policy.problem.states[0]
    return Certificate((x,), parse("x^2", {"x": x}), Box((-1.5,), (1.5,)), 0.0081, 1.0201,
                       0.0001, rate=gain)


def test_slow_loop_lyapunov_certificate_is_not_verified():
    policy = _slow()
    r = check_certificate(_slow_certificate(policy), policy, backend="codac", timeout=20)
    assert r.verdict == NOT_VERIFIED
    bad = [x for x in r.results if x.status != UNSAT]
    assert [x.kind for x in bad] == ["time"], [x.describe() for x in bad]
    assert "the horizon T is 10 s" in bad[0].reason
    # with a horizon past its bound the same certificate is VERIFIED, and then the closed loop
    # really does reach G within that T
    long = _slow(horizon=500.0)  # the bound is 462 s, the slowest trace 230 s
    assert check_certificate(_slow_certificate(long), long, backend="codac",
                             timeout=20).verdict == VERIFIED
    assert not reach_failures(long, samples=50)[:3]
    assert reach_failures(policy, samples=20)  # ... but not within 10 s


def test_slow_loop_is_verified_by_no_method_and_falsified():
    from fpl_verify import reach
    from fpl_verify.falsifier import falsify

    policy = _slow()
    v = verify(policy, backend="codac", timeout=10, rounds=1, samples=2000)
    assert v.verdict != VERIFIED, v.summary()
    r = reach.prove(policy, max_seconds=20, max_leaves=4, workers=1)
    assert r.verdict != reach.VERIFIED, r.reason
    f = falsify(policy, samples=64, searches=0, progress=False)
    assert f.found


@given(gain=st.floats(1e-3, 0.08), goal=st.floats(0.01, 0.3))
@settings(max_examples=40, deadline=None)
def test_generated_slow_loops_whose_bound_exceeds_T_are_never_verified(gain, goal):
    """x' = -gain x from [0.9, 1] into [-goal, goal]: V = x^2 with the fastest valid margin
    (V' = -2 gain V: rate 2 gain, eps = 2 gain c_in) proves ln(c_out / c_in) / (2 gain);
    whenever that exceeds T = 10 s the time obligation fails, and it holds when it meets it."""
    policy = _slow(gain)
    pr = replace(policy.problem, goal_set=Box((-goal,), (goal,)))
    x = pr.states[0]
    c_in, c_out = 0.9 * goal**2, 1.0201
    cert = Certificate((x,), parse("x^2", {"x": x}), Box((-1.5,), (1.5,)), c_in, c_out,
                       2 * gain * c_in, rate=2 * gain)
    bound = math.log(c_out / c_in) / (2 * gain)
    ob = time_obligation(cert, pr)
    if bound > 10 * (1 + 1e-9):
        assert ob.decided == CANDIDATE
    elif bound < 10 * (1 - 1e-9):
        assert ob.decided == UNSAT


# --- files: the recorded reach_time is never trusted --------------------------------------------


def _copy_proof(tmp_path: Path, cert_file: Path = OLD) -> Path:
    (tmp_path / "examples").mkdir()
    (tmp_path / "proofs").mkdir()
    shutil.copy(ROOT / "examples" / "duffing.json", tmp_path / "examples" / "duffing.json")
    shutil.copy(ROOT / "proofs" / "duffing.policy.json", tmp_path / "proofs")
    out = tmp_path / "proofs" / cert_file.name
    shutil.copy(cert_file, out)
    return out


@pytest.mark.parametrize("forge", ["reach_time", "time answer", "both"])
def test_forged_reach_time_in_a_certificate_file_is_not_verified(tmp_path, forge):
    path = _copy_proof(tmp_path)
    d = json.loads(path.read_text())
    if forge in ("reach_time", "both"):
        d["reach_time"] = 1
    if forge in ("time answer", "both"):
        d["obligations"].append({"kind": "time", "name": "time[bound <= T]", "answer": "unsat",
                                 "backend": "exact", "seconds": 0.0})
    path.write_text(json.dumps(d))
    assert load_certificate(path).reach_time > 28  # recomputed from the levels
    r = recheck(path)
    assert r.verdict == NOT_VERIFIED and r.exit_code == 1, r.line()
    assert "proves G within 28.02 s, the horizon T is 10 s" in r.reason


def test_recheck_line_states_the_bound_against_T(tmp_path):
    # the old file proves 28 s; on a copy of the problem with T = 30 s (hashes updated) it holds
    from fpl_verify.files import problem_to_dict, sha256_file, sha256_json

    path = _copy_proof(tmp_path)
    prob = tmp_path / "examples" / "duffing.json"
    pd = json.loads(prob.read_text())
    pd["horizon"] = 30
    prob.write_text(json.dumps(pd))
    pol = tmp_path / "proofs" / "duffing.policy.json"
    d = json.loads(pol.read_text())
    d["problem"]["sha256"] = sha256_file(prob)
    pol.write_text(json.dumps(d))
    c = json.loads(path.read_text())
    c["policy"]["sha256"] = sha256_file(pol)
    c["problem"]["sha256"] = sha256_json(problem_to_dict(load_policy(pol).problem))
    path.write_text(json.dumps(c))
    r = recheck(path)
    assert r.verdict == VERIFIED, r.line()
    assert r.line().endswith("proves G within 28.02 s, the horizon T is 30 s")
    assert not reach_failures(load_policy(pol))[:3]


def test_shipped_proofs_policy_passes_the_differential_check():
    """The policy of every shipped proof in proofs/ (recheck: tests/test_verifier.py's CI test
    and .ci/run) is simulated independently from I: within T, inside X."""
    policies = {json.loads(p.read_text())["policy"]["path"] for p in (ROOT / "proofs").glob("*.json")
                if '"fpl-verify/' in p.read_text()[:200] and "certificate" in p.read_text()[:200]}
    assert policies
    for name in sorted(policies):
        assert not reach_failures(load_policy(ROOT / "proofs" / name))[:3], name


# --- the synthesis searches for a bound within T --------------------------------------------------


def test_synthesis_meets_T_when_it_can_and_says_why_not_otherwise():
    """The double integrator's identity-Q Lyapunov V proves 13.35 s with half the sampled
    decrease in reserve, 11.13 s with less (T = 12 s: that one); for T = 10 s only the
    fastest-decrease SDP's V does (8.78 s); at T = 3 s nothing does (4.6 s at best), and
    verify() says so with the bound and T."""
    for T, origin in ((12.0, "lyapunov"), (10.0, "fast-sdp")):
        _, policy = _dint(T)
        r = verify(policy, backend="codac", timeout=30)
        assert r.verdict == VERIFIED, r.reason
        assert r.certificate.origin.startswith(origin), r.certificate.origin
        assert meets_horizon(r.certificate, T) and r.certificate.reach_time <= T
        assert f"the horizon T is {T:g} s" in r.summary()
        assert not reach_failures(policy)[:3]  # the differential check of this VERIFIED
    _, policy = _dint(3.0)
    r = verify(policy, backend="codac", timeout=30)
    assert r.verdict != VERIFIED and "beyond the horizon T = 3 s" in r.reason, r.reason


def test_fastest_margin_prefers_the_rate_form_and_stays_below_the_samples():
    from fpl_verify.verifier import fastest_margin

    rng = np.random.default_rng(0)
    V = rng.uniform(0.01, 1.0, 500)
    Vdot = -(0.5 * V + 0.002)  # V' = -0.002 - 0.5 V
    eps, rate = fastest_margin(Vdot, V, 0.01, 1.0, fraction=1.0)
    assert rate > 0 and eps > 0
    assert np.all(eps + rate * (V - 0.01) <= -Vdot)  # feasible on every sample
    plain, zero = fastest_margin(Vdot, V, 0.01, 1.0, proportional=False, fraction=1.0)
    assert zero == 0.0
    with_rate = math.log1p(rate * 0.99 / eps) / rate
    assert with_rate < 0.99 / plain  # the rate form gives the shorter bound here


def test_learn_formal_success_says_once_what_was_established(monkeypatch, capsys, tmp_path):
    import fpl_verify.loop as loop
    from fpl_verify.cli import main

    reason = ("VERIFIED by codac (delta 0.001): quadratic V (x): every trace from I reaches G "
              "within T and never leaves X (proves G within 2.5 s, the horizon T is 10 s)")

    class Result:
        outcome, iterations, samples, seconds, policy = "SUCCESS", [], [], 1.0, None

        def __init__(self, why):
            self.reason = why

        def totals(self):
            return dict.fromkeys(("seconds_learner", "seconds_verifier", "seconds_witness"), 0.0)

    for verifier, why, first in (("formal", reason, f"SUCCESS: {reason}"),
                                 ("falsifier", "no counterexample in 10 runs",
                                  "SUCCESS: likely correct (the falsifier found no "
                                  "counterexample): no counterexample in 10 runs")):
        monkeypatch.setattr(loop, "learn", lambda *a, why=why, **k: Result(why))
        code = main(["learn", str(ROOT / "examples" / "duffing.json"), "-o",
                     str(tmp_path / "p.json"), "--verifier", verifier, "--quiet"])
        out = capsys.readouterr().out.splitlines()
        assert code == 0 and out[0] == first, out


@pytest.mark.slow
def test_forged_reach_certificate_times_are_recomputed(tmp_path):
    """A reach file's recorded times are never read: the re-check integrates every leaf
    again against the T of the problem file (two re-checks of the shipped proof, ~25 s each)."""
    from fpl_verify.files import problem_to_dict, sha256_file, sha256_json

    path = _copy_proof(tmp_path, ROOT / "proofs" / "duffing.reach.json")
    d = json.loads(path.read_text())
    d["reach_time"] = 1
    for leaf in d["leaves"]:
        leaf["time"] = 0.1
    path.write_text(json.dumps(d))
    r = recheck(path)
    assert r.verdict == VERIFIED, r.line()
    assert r.line().endswith("proves G within 2.271 s, the horizon T is 10 s"), r.line()
    # T = 2 s in the problem file (hashes updated): the leaves need 2.271 s
    prob = tmp_path / "examples" / "duffing.json"
    pd = json.loads(prob.read_text())
    pd["horizon"] = 2
    prob.write_text(json.dumps(pd))
    pol = tmp_path / "proofs" / "duffing.policy.json"
    p = json.loads(pol.read_text())
    p["problem"]["sha256"] = sha256_file(prob)
    pol.write_text(json.dumps(p))
    d["policy"]["sha256"] = sha256_file(pol)
    d["problem"]["sha256"] = sha256_json(problem_to_dict(load_policy(pol).problem))
    path.write_text(json.dumps(d))
    r = recheck(path)
    assert r.verdict == NOT_VERIFIED and "horizon" in r.reason, r.line()
