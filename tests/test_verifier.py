"""The formal verifier: synthesis, proofs, wrong policies never VERIFIED, re-checks, export,
cross-backend agreement, CLI verdicts and exit codes."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fpl_verify.solvers import available_backends
from fpl_verify.solvers.query import CANDIDATE, UNKNOWN, UNSAT
from hypothesis import given, settings
from hypothesis import strategies as st

from fpl_verify.basis import Basis, Policy
from fpl_verify.certificate import (
    NOT_VERIFIED,
    VERIFIED,
    Certificate,
    load_certificate,
    policy_obligations,
)
from fpl_verify.cli import main
from fpl_verify.errors import SolverFailure
from fpl_verify.expr import parse
from fpl_verify.files import load_policy, save_policy
from fpl_verify.problem import Box
from fpl_verify.verifier import (
    check_certificate,
    recheck,
    round_sig,
    rounding_mode,
    simulate_tube,
    verify,
)

ROOT = Path(__file__).resolve().parents[1]
THETA = np.array([[0.0, -2.75, -2.75]])  # dyadic gains: short exact rationals for z3


# The synthesis and file tests below run on duffing with T = 2000 s: with T = 10 s no quadratic
# certificate of this policy's closed loop meets the horizon (test_duffing_at_its_own_horizon),
# and these tests are about the obligations. Their certificates prove at most 1046 s.
LONG_T = 2000.0


@pytest.fixture(scope="module")
def duffing_problem(duffing_problem):
    return replace(duffing_problem, horizon=LONG_T)


def test_duffing_at_its_own_horizon():
    """T = 10 s: this module's policy is VERIFIED within it (by the fastest-decrease SDP's V),
    the shipped proofs/ policy is not (15.7 s at best), with the reason."""
    from differential import reach_failures

    from fpl_verify.certificate import meets_horizon
    from fpl_verify.files import load_problem

    policy = _duffing(load_problem(ROOT / "examples" / "duffing.json"))
    r = verify(policy, backend="codac", timeout=30, rounds=2, samples=4000)
    assert r.verdict == VERIFIED and meets_horizon(r.certificate, 10.0), r.reason
    assert "the horizon T is 10 s" in r.summary()
    assert not reach_failures(policy)[:3]  # the differential check of this VERIFIED
    r = verify(load_policy(ROOT / "proofs" / "duffing.policy.json"), backend="codac",
               timeout=30, rounds=2, samples=4000)
    assert r.verdict != VERIFIED and "beyond the horizon T = 10 s" in r.reason, r.reason


def _duffing(problem, theta=THETA) -> Policy:
    return Policy(problem, Basis.affine(problem), np.asarray(theta, float))


def _files(tmp_path, policy) -> Path:
    """The problem and a policy file next to each other in tmp_path."""
    d = json.loads((ROOT / "examples" / "duffing.json").read_text())
    d["horizon"] = LONG_T
    (tmp_path / "duffing.json").write_text(json.dumps(d))
    path = tmp_path / "duffing.policy.json"
    save_policy(policy, path, problem_ref=tmp_path / "duffing.json")
    return path


@pytest.fixture(scope="module")
def proved(duffing_problem):
    """The duffing policy VERIFIED by codac (a module-wide result)."""
    return verify(_duffing(duffing_problem), backend="codac", timeout=60)


def _hand_certificate(problem, eps=2**-10, c_out=67 / 64) -> Certificate:
    """A certificate with short numbers, tight nowhere (so every backend can decide it).
    Short in binary (numbers mean their doubles exactly): 0.59375 = 19/32, not 0.6."""
    V = parse("0.59375*x1^2 + 0.25*x1*x2 + 0.15625*x2^2", {s.name: s for s in problem.states})
    return Certificate(problem.states, V, Box((-1.5, -3.0), (1.5, 3.0)), 2**-8, c_out, eps)


# --- synthesis and proofs --------------------------------------------------------------------


def test_duffing_policy_is_verified_with_a_meaningful_certificate(proved, duffing_problem):
    assert proved.verdict == VERIFIED, proved.reason
    c = proved.certificate
    assert all(r.status == UNSAT for r in c.results)
    assert {r.kind for r in c.results} == {"start", "wall", "goal", "decrease", "time"}
    assert c.backend == "codac" and c.backend_version.startswith("codac")
    # what the certificate claims, checked by simulation: traces from I stay in S and
    # reach G; V never exceeds c_out along them
    policy = _duffing(duffing_problem)
    tube = simulate_tube(policy, np.random.default_rng(5), traces=64)
    assert tube.left is None and tube.unreached == 0
    assert np.all(c.value(tube.points) <= c.c_out)
    assert c.box.contains(tube.points).all()
    assert c.reach_time > 0 and math.isfinite(c.reach_time)


def test_rounding_mode_is_left_as_it_was(proved):
    # codac's import switches to upward rounding; the verifier puts the mode back
    assert rounding_mode() in (0, None)
    assert repr(float("4251e-6")) == "0.004251"


@pytest.mark.parametrize("theta, why", [
    ([[0.0, 2.75, -2.75]], "sign flipped"),
    ([[0.0, -2.75, 2.75]], "sign flipped"),
    ((0.01 * THETA).tolist(), "gains shrunk"),
])
def test_wrong_policies_are_never_verified(duffing_problem, theta, why):
    r = verify(_duffing(duffing_problem, theta), backend="codac", timeout=30, rounds=2)
    assert r.verdict != VERIFIED, why


def test_car_policies_made_wrong_are_never_verified(car_problem):
    K = np.array([[0.0, 0.0, -3.0, 0.0, 0.0], [0.0, -1.0, 0.0, -6.368, -6.592]])
    for theta in (K * np.array([[1, 1, -1, 1, 1], [1, 1, 1, 1, 1]]), 0.01 * K):
        policy = Policy(car_problem, Basis.affine(car_problem), theta)
        assert verify(policy, backend="codac", timeout=20, rounds=1).verdict != VERIFIED


def test_given_certificate_with_wrong_levels_or_margin_fails(duffing_problem):
    policy = _duffing(duffing_problem)
    good = check_certificate(_hand_certificate(duffing_problem), policy, timeout=30)
    assert good.verdict == VERIFIED
    # c_out too small to cover I: the start obligation has a real counterexample
    small = check_certificate(_hand_certificate(duffing_problem, c_out=0.5), policy, timeout=30)
    bad = [r for r in small.results if r.status == CANDIDATE]
    assert small.verdict == NOT_VERIFIED and bad[0].name == "start" and bad[0].real
    # eps too large: the decrease fails near the inner level set
    big = check_certificate(_hand_certificate(duffing_problem, eps=0.05), policy, timeout=30)
    assert any(r.kind == "decrease" and r.status == CANDIDATE for r in big.results)


def test_user_supplied_v(duffing_problem):
    policy = _duffing(duffing_problem)
    r = verify(policy, V="0.6*x1^2 + 0.25*x1*x2 + 0.15*x2^2", timeout=30)
    assert r.verdict == VERIFIED, r.reason
    r = verify(policy, V="x1^2", timeout=30)  # no level set of x1^2 inside G
    assert r.verdict != VERIFIED


def test_backend_crash_is_a_solver_failure(duffing_problem, monkeypatch):
    from fpl_verify.solvers.codac_backend import CodacBackend

    def boom(self, query, delta, timeout):
        raise RuntimeError("simulated crash")

    monkeypatch.setattr(CodacBackend, "_solve", boom)
    with pytest.raises(SolverFailure, match="simulated crash"):
        check_certificate(_hand_certificate(duffing_problem), _duffing(duffing_problem),
                          backend="codac")  # auto: tests/test_auto_backend.py


# --- certificate files -------------------------------------------------------------------------


def test_check_writes_a_certificate_that_rechecks(tmp_path, duffing_problem, capsys):
    path = _files(tmp_path, _duffing(duffing_problem))
    cert = tmp_path / "proof.json"
    code = main(["check", str(path), "--samples", "500", "--searches", "1", "--quiet",
                 "--certificate", str(cert)])
    out = capsys.readouterr().out
    assert code == 0 and out.startswith("VERIFIED"), out
    c = load_certificate(cert)
    assert c.policy_path == "duffing.policy.json" and c.verdict == VERIFIED
    assert main(["validate", str(cert)]) == 0
    assert main(["check", "--certificate", str(cert)]) == 0
    assert main(["recheck", str(tmp_path)]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith(f"{cert}: VERIFIED (")

    # theta changed: refused (exit 3) with a message that the proof must be regenerated
    d = json.loads(path.read_text())
    d["theta"] = [[-v for v in row] for row in d["theta"]]
    path.write_text(json.dumps(d))
    r = recheck(cert)
    assert r.verdict == "REFUSED" and "regenerated" in r.reason and r.exit_code == 3
    assert main(["recheck", str(cert)]) == 3
    # ... and with the hash updated to match, the obligations themselves fail
    c_d = json.loads(cert.read_text())
    import hashlib

    c_d["policy"]["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    cert.write_text(json.dumps(c_d))
    r = recheck(cert)
    assert r.verdict == NOT_VERIFIED and r.exit_code != 0


def test_tampered_certificate_fails_recheck(tmp_path, duffing_problem, proved):
    policy = _duffing(duffing_problem)
    path = _files(tmp_path, policy)
    from fpl_verify.commands.check import bind_certificate

    cert_path = tmp_path / "proof.json"
    bind_certificate(proved.certificate, path, cert_path, load_policy(path)).save(cert_path)
    assert recheck(cert_path).verdict == VERIFIED
    d = json.loads(cert_path.read_text())
    d["c_out"] = d["c_out"] / 4  # no longer covers I
    cert_path.write_text(json.dumps(d))
    r = recheck(cert_path)
    assert r.verdict == NOT_VERIFIED and "start" in r.reason


def test_export_smt2_read_back_by_z3(tmp_path, duffing_problem):
    import z3

    from fpl_verify.commands.check import bind_certificate

    policy = _duffing(duffing_problem)
    path = _files(tmp_path, policy)
    for c_out, expected in ((1.05, "unsat"), (0.5, "sat")):
        cert = bind_certificate(_hand_certificate(duffing_problem, c_out=c_out), path,
                                tmp_path / "c.json", policy)
        cert = cert.with_results([], backend="z3", backend_version="", delta=1e-3, timeout=10)
        cert.save(tmp_path / "c.json")
        out = tmp_path / f"smt{c_out}"
        assert main(["export-smt2", str(path), "--certificate", str(tmp_path / "c.json"),
                     "-o", str(out)]) == 0
        index = json.loads((out / "index.json").read_text())
        files = {q["name"]: q["file"] for q in index["queries"] if "file" in q}
        assert len(files) == 1 + 4 + 4 + 3
        obls = {o.name: o for o in policy_obligations(cert, policy)}
        from fpl_verify.solvers import get_backend

        for name in ("start", "wall[x1=hi]", "goal[x2>hi]"):
            s = z3.Solver()
            s.from_file(str(out / files[name]))
            s.set("timeout", 20000)
            answer = str(s.check())
            ours = get_backend("z3").solve(obls[name].query, timeout=20).status
            assert (answer == "unsat") == (ours == UNSAT) and (answer == "sat") == (ours ==
                                                                                     CANDIDATE)
            if name == "start":
                assert answer == expected


# --- cross-backend agreement on a polynomial system -------------------------------------------


def _answers(cert, policy, backend, timeout):
    return {r.name: r.status for r in check_certificate(cert, policy, backend=backend,
                                                        timeout=timeout).results}


@pytest.mark.slow
def test_codac_and_z3_agree_on_every_duffing_obligation(duffing_problem):
    policy = _duffing(duffing_problem)
    for eps in (2**-10, 3 / 64):  # a valid certificate and one whose decrease fails
        cert = _hand_certificate(duffing_problem, eps=eps)
        a = _answers(cert, policy, "codac", 30)
        b = _answers(cert, policy, "z3", 30)
        assert UNKNOWN not in b.values(), b
        assert a == b, (a, b)


@pytest.mark.slow
@pytest.mark.skipif(not available_backends()["cvc5"][0], reason="cvc5 does not import here")
def test_cvc5_never_contradicts_codac(duffing_problem):
    policy = _duffing(duffing_problem)
    for eps in (0.001, 0.05):
        cert = _hand_certificate(duffing_problem, eps=eps)
        a = _answers(cert, policy, "codac", 30)
        c = _answers(cert, policy, "cvc5", 10)
        for name, status in c.items():
            assert status in (a[name], UNKNOWN), (name, status, a[name])


# --- CLI verdicts -------------------------------------------------------------------------------


def test_check_cli_falsified_and_bad_input(tmp_path, duffing_problem, capsys):
    path = _files(tmp_path, _duffing(duffing_problem, [[0.0, 2.75, 2.75]]))
    code = main(["check", str(path), "--samples", "200", "--searches", "0", "--quiet", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and out["verdict"] == "FALSIFIED" and len(out["x0"]) == 2
    assert main(["check", str(path), "--delta", "-1"]) == 3
    assert main(["check", str(tmp_path / "missing.json")]) == 3
    assert main(["recheck", str(tmp_path / "nothing-here")]) == 3
    # skip the falsifier: the formal verifier alone answers UNKNOWN for this policy (exit 2)
    assert main(["check", str(path), "--samples", "0", "--searches", "0", "--quiet",
                 "--rounds", "1", "--timeout", "10"]) == 2


# --- short numbers ------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-1e12, max_value=1e12, allow_nan=False).filter(lambda v: v != 0),
       st.integers(min_value=1, max_value=8))
def test_round_sig_rounds_in_the_asked_direction(x, digits):
    down, up, near = (round_sig(x, digits, d) for d in ("down", "up", "near"))
    assert down <= x <= up
    assert abs(near - x) <= abs(x) * 10.0 ** (1 - digits)
    from fractions import Fraction

    bits = int(3.33 * digits) + 2
    for v in (down, up, near):  # a short exact rational: at most `bits` significant bits
        q = Fraction(v)
        odd = q.numerator // (q.numerator & -q.numerator)
        assert abs(odd).bit_length() <= bits and q.denominator & (q.denominator - 1) == 0


def test_formal_loop_verifier(duffing_problem):
    from fpl_verify.verifier import FormalLoopVerifier

    v = FormalLoopVerifier(backend="codac", timeout=30, rounds=1)
    good = v(_duffing(duffing_problem), seed=0)
    assert good.accepted and good.kind == "trace"
    bad = v(_duffing(duffing_problem, [[0.0, 2.75, 2.75]]), seed=0)
    assert not bad.accepted and bad.kind == "abstract"
    assert bad.traces and all(t.shape == (1, 2) for t in bad.traces)
    # the hints lie near the equilibrium, inside the domain
    pts = np.vstack(bad.traces)
    assert duffing_problem.domain.contains(pts).all()


# --- the closed-loop equilibrium the candidates are centred at ----------------------------------


def test_car_equilibrium_is_found_where_newton_reports_no_progress():
    """The learned car policy's affine term moves the equilibrium off 0; scipy's hybr stops
    there with success=False at a residual of 1e-18: the residual decides, not the flag."""
    from fpl_verify.verifier import closed_loop_equilibrium, is_equilibrium

    policy = load_policy(ROOT / "examples" / "car.learned.policy.json")
    assert not is_equilibrium(policy, np.zeros(4))
    xe = closed_loop_equilibrium(policy)
    assert is_equilibrium(policy, xe) and np.max(np.abs(xe)) > 0.01
    assert policy.problem.goal_set.contains(xe[None])[0]


def test_fan_equilibrium_is_found_where_the_inputs_saturate_at_the_nominal_point():
    """At x = 0 the learned fan policy's inputs sit at their bounds and f(0) != 0; the
    equilibrium (inputs inside U) comes from a long closed-loop run polished by Newton."""
    from fpl_verify.verifier import closed_loop_equilibrium, closed_loop_rhs, is_equilibrium

    policy = load_policy(ROOT / "examples" / "ducted_fan.learned.policy.json")
    assert np.max(np.abs(closed_loop_rhs(policy)(np.zeros((1, 5))))) > 1.0
    xe = closed_loop_equilibrium(policy)
    assert is_equilibrium(policy, xe) and policy.problem.goal_set.contains(xe[None])[0]
    u, raw = policy(xe[None])[0], policy.raw(xe[None])[0]
    assert np.allclose(u, raw)  # no input saturated at the equilibrium


def test_a_policy_that_settles_outside_the_goal_is_not_verified_with_the_reason():
    """Its traces enter G only in passing (the falsifier at an accurate step finds nothing)
    and settle at h = -0.2027, outside |h| <= 0.2: the verifier says so instead of searching."""
    from fpl_verify.simulate import batch_simulate

    policy = load_policy(ROOT / "tests" / "data" / "fan_settles_outside_goal.policy.json")
    I = policy.problem.initial_set
    X0 = I.sample(np.random.default_rng(0), 64)
    assert batch_simulate(policy, X0, step=0.005).reached.all()
    r = verify(policy, backend="codac", timeout=10, rounds=1, samples=500)
    assert r.verdict == NOT_VERIFIED and "lies outside G" in r.reason, r.reason
    xe = r.abstract_states()[-1]  # the equilibrium, a state for the learner
    assert abs(xe[4]) > 0.2  # h, outside G
    # the helper `learn` uses for its note finds the same point; the shipped policies settle
    # inside G
    from fpl_verify.verifier import settles_outside_goal

    np.testing.assert_allclose(settles_outside_goal(policy), xe, atol=1e-9)
    for name in ("ducted_fan.learned.policy.json", "car.learned.policy.json"):
        assert settles_outside_goal(load_policy(ROOT / "examples" / name)) is None, name


def test_an_overflowing_model_is_unknown_not_an_internal_error(tmp_path, capsys):
    """Found by the fuzzer: exp(800) in the dynamics made the closed loop's Jacobian
    infinite and numpy's eigvals raised (exit 4, internal error); it is UNKNOWN, exit 2."""
    import json

    d = json.loads((ROOT / "examples" / "duffing.json").read_text())
    d["dynamics"]["x1"] = "x2*(1 + exp(800)*x1^2)"
    (tmp_path / "p.json").write_text(json.dumps(d))
    from fpl_verify.files import load_problem, save_policy
    from fpl_verify.verifier import lqr_policy

    pol = lqr_policy(load_problem(tmp_path / "p.json"))
    save_policy(pol, tmp_path / "pol.json")
    code = main(["check", str(tmp_path / "pol.json"), "--samples", "0", "--searches", "0",
                 "--quiet", "--rounds", "1", "--timeout", "10"])
    out = capsys.readouterr()
    assert code == 2, (out.out, out.err)
    assert out.out.startswith("UNKNOWN") and "not finite" in out.out, out.out
    assert "internal error" not in out.err
