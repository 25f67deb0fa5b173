"""The reach method (fpl_verify/reach.py): validated flowpipes over a cover of I.

Soundness is tested against accurate simulation: every simulated trace from a box lies
in the integrator's enclosures at every step (through saturation kinks included)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from fpl_verify.solvers.rounding import import_codac, upward
from scipy.integrate import solve_ivp

from fpl_verify import reach
from fpl_verify.basis import Basis, Policy
from fpl_verify.cli import main
from fpl_verify.files import save_policy
from fpl_verify.problem import Box
from fpl_verify.verifier import closed_loop_rhs, recheck

ROOT = Path(__file__).resolve().parents[1]
THETA = np.array([[0.0, -2.75, -2.75]])  # u = sat(-2.75 (x1 + x2)): saturates near I's corners


def _duffing(problem, theta=THETA, I: Box | None = None) -> Policy:
    if I is not None:
        problem = dataclasses.replace(problem, initial_set=I)
    return Policy(problem, Basis.affine(problem), np.asarray(theta, float))


def _simulate(policy, x0, times):
    f = closed_loop_rhs(policy)
    sol = solve_ivp(lambda t, x: f(x[None, :])[0], (0.0, times[-1]), x0, t_eval=times,
                    rtol=1e-10, atol=1e-12, max_step=0.005)
    return sol.y.T


def _check_enclosures(policy, lo, hi, horizon, n_points=40, seed=0):
    """Integrate from [lo, hi] recording every step; simulate traces from random points
    and the corners; assert each lies in the enclosures. Returns the step kinds seen."""
    pr = policy.problem
    loop = reach.ClosedLoop.of(policy)
    rec: list = []
    pipe = reach.integrate(loop, lo, hi, goal=pr.goal_set, domain=pr.domain, horizon=horizon,
                           record=rec)
    assert rec, pipe
    times = np.array([r[1] for r in rec])
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array(np.meshgrid(*zip(lo, hi))).reshape(len(lo), -1).T
    starts = np.vstack([corners, lo + rng.random((n_points, len(lo))) * (hi - lo)])
    tol = 1e-7  # the ODE solver's error, far below the enclosures' widths
    for x0 in starts:
        xs = _simulate(policy, x0, times)
        for (_t0, t1, (elo, ehi), _apriori, _), x in zip(rec, xs):
            assert np.all(x >= np.array(elo) - tol) and np.all(x <= np.array(ehi) + tol), \
                (x0, t1, x, elo, ehi)
        # the a priori enclosure of the first step holds the trace on all of [0, h]
        t0, t1, _, (alo, ahi), _ = rec[0]
        mid = _simulate(policy, x0, np.linspace(t0, t1, 5)[1:])
        assert np.all(mid >= np.array(alo) - tol) and np.all(mid <= np.array(ahi) + tol)
    return pipe, {r[4] for r in rec}


def test_enclosures_hold_every_simulated_duffing_trace_through_saturation(duffing_problem):
    policy = _duffing(duffing_problem)
    pipe, kinds = _check_enclosures(policy, [0.55, 0.55], [0.75, 0.75], horizon=1.5)
    assert "kink" in kinds and "smooth" in kinds  # both step kinds were exercised


def test_enclosures_hold_every_simulated_car_trace(car_problem):
    """Four states, sin, two saturated inputs (the learned-style gains of examples/car)."""
    theta = np.array([[0.0, 0.16, -1.38, 0.52, 0.67], [0.0, -1.65, -0.58, -10.3, -8.86]])
    policy = Policy(car_problem, Basis.affine(car_problem), theta)
    x = np.array([0.6, 0.6, 0.3, 0.05])
    pipe, kinds = _check_enclosures(policy, x - 0.01, x + 0.01, horizon=0.6, n_points=12)
    assert "kink" in kinds or "lipschitz" in kinds  # u2 leaves its bound on the way


def test_chord_relaxation_encloses_sat():
    c = import_codac()
    rng = np.random.default_rng(3)
    with upward():
        for _ in range(300):
            a, b = sorted(rng.uniform(-3, 3, 2))
            lo, hi = sorted(rng.uniform(-6, 6, 2))
            lam, e = reach.chord(c, lo, hi, a, b)
            z = np.linspace(lo, hi, 101)
            err = np.clip(z, a, b) - lam * z
            assert 0.0 <= lam <= 1.0
            assert np.all(err >= e.lb() - 1e-12) and np.all(err <= e.ub() + 1e-12)


def test_cover_trees_rebuild_exactly_and_malformed_ones_are_refused():
    lo, hi = [-1.0, -2.0], [1.0, 2.0]
    boxes = reach.leaves_of([1, "L", 0, "L", "L"], lo, hi)
    assert boxes == [((-1.0, -2.0), (1.0, 0.0)), ((-1.0, 0.0), (0.0, 2.0)),
                     ((0.0, 0.0), (1.0, 2.0))]
    vol = sum(np.prod(np.subtract(h, l)) for l, h in boxes)
    assert vol == pytest.approx(8.0)
    for bad in ([0, "L"], ["L", "L"], [2, "L", "L"], [True, "L", "L"], ["X"], []):
        with pytest.raises(ValueError):
            reach.leaves_of(bad, lo, hi)


def test_duffing_is_verified_by_reach_and_the_claim_matches_simulation(duffing_problem):
    policy = _duffing(duffing_problem)
    r = reach.prove(policy, workers=1, max_seconds=120)
    assert r.verdict == reach.VERIFIED, r.reason
    assert r.cover.reached and r.proved_fraction == 1.0
    boxes = reach.leaves_of(r.cover.tree, duffing_problem.initial_set.lo,
                            duffing_problem.initial_set.hi)
    assert len(boxes) == len(r.cover.leaves)
    # the claim: every trace from I is in G by reach_time; check on simulated traces
    rng = np.random.default_rng(1)
    I = duffing_problem.initial_set
    for x0 in np.vstack([I.corners(), I.sample(rng, 30)]):
        xs = _simulate(policy, x0, np.linspace(0, r.reach_time, 400))
        assert duffing_problem.goal_set.contains(xs).any()


@pytest.mark.parametrize("theta", [THETA * np.array([[1, -1, 1]]), THETA * 0.01],
                         ids=["one-gain-flipped", "gains-scaled-0.01"])
def test_wrong_policies_are_never_verified_by_reach(duffing_problem, theta):
    r = reach.prove(_duffing(duffing_problem, theta), workers=1, max_seconds=20,
                    max_leaves=64)
    assert r.verdict != reach.VERIFIED
    assert r.reason


def test_refused_functions():
    import sympy as sp

    x = sp.Symbol("x", real=True)
    assert "sqrt" in reach.refused_reason([sp.sqrt(x)])
    assert reach.refused_reason([x ** sp.Rational(1, 3)])
    assert reach.refused_reason([sp.sin(x) * x ** 2 - 1 / (x + 3)]) is None


# --- the CLI and the certificate file ------------------------------------------------------


@pytest.fixture
def reach_files(tmp_path, duffing_problem):
    """A duffing policy file and its reach certificate (``check --method reach``)."""
    shutil.copy(ROOT / "examples" / "duffing.json", tmp_path / "duffing.json")
    policy_path = tmp_path / "duffing.policy.json"
    save_policy(_duffing(duffing_problem), policy_path, problem_ref=tmp_path / "duffing.json")
    cert = tmp_path / "duffing.reach.json"
    code = main(["check", str(policy_path), "--method", "reach", "--samples", "200",
                 "--searches", "0", "--workers", "1", "--certificate", str(cert), "--quiet"])
    assert code == 0
    return policy_path, cert


def test_check_reach_writes_a_certificate_that_recheck_proves(reach_files, capsys):
    policy_path, cert = reach_files
    d = json.loads(cert.read_text())
    assert d["format"] == reach.REACH_FORMAT and d["verdict"] == "VERIFIED"
    assert d["cover"]["leaves"] == d["cover"]["tree"].count("L")
    r = recheck(cert, workers=1)
    assert r.verdict == "VERIFIED", r.reason
    capsys.readouterr()
    assert main(["recheck", str(cert)]) == 0
    assert "VERIFIED" in capsys.readouterr().out


def test_reach_certificate_of_a_changed_policy_is_refused(reach_files):
    policy_path, cert = reach_files
    d = json.loads(policy_path.read_text())
    d["theta"] = [[-v for v in row] for row in d["theta"]]
    policy_path.write_text(json.dumps(d))
    r = recheck(cert, workers=1)
    assert r.verdict == "REFUSED" and "regenerated" in r.reason
    assert "--method reach --certificate" in r.reason  # the command that regenerates it


def _one_leaf(d):
    """The cover forged to one leaf (for the compiled engine's file: one leaf without splits)."""
    d["cover"].update(tree=["L"])
    if "engine" in d:
        d["leaves"] = [{"time": 0.0, "steps": 0, "splits": ["L"]}]


@pytest.mark.parametrize("edit, verdicts", [
    (lambda d: d["cover"].update(tree=d["cover"]["tree"][:-1]), {"REFUSED"}),
    (lambda d: _one_leaf(d), {"NOT VERIFIED"}),
    (lambda d: d["settings"].update(step="big"), {"REFUSED"}),
    (lambda d: d.update(states=["x2", "x1"]), {"REFUSED"}),
], ids=["truncated-tree", "one-leaf", "bad-setting", "states-swapped"])
def test_tampered_reach_certificates_are_not_verified(reach_files, edit, verdicts, capsys):
    _, cert = reach_files
    d = json.loads(cert.read_text())
    edit(d)
    cert.write_text(json.dumps(d))
    r = recheck(cert, workers=1)
    assert r.verdict in verdicts, (r.verdict, r.reason)
    capsys.readouterr()
    code = main(["recheck", str(cert)])
    assert code in (1, 3)
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "Traceback" not in out[0]


def test_validate_reads_a_reach_certificate_without_integrating(reach_files, capsys):
    _, cert = reach_files
    capsys.readouterr()
    assert main(["validate", str(cert)]) == 0
    out = capsys.readouterr().out
    assert "valid reach certificate" in out and "boxes" in out


def test_a_cover_beyond_the_leaf_cap_is_refused(reach_files):
    _, cert = reach_files
    d = json.loads(cert.read_text())
    k = reach.MAX_LEAVES.bit_length()  # a full bisection tree with 2^k > MAX_LEAVES leaves

    def full(depth):
        return ["L"] if depth == 0 else [depth % 2] + full(depth - 1) + full(depth - 1)

    d["cover"]["tree"] = full(k)
    cert.write_text(json.dumps(d))
    r = recheck(cert, workers=1)
    assert r.verdict == "REFUSED" and "leaves" in r.reason


def test_a_reach_recheck_out_of_time_is_a_solver_failure_not_a_verdict(reach_files, capsys):
    _, cert = reach_files
    d = json.loads(cert.read_text())
    d["settings"]["step"] = d["settings"]["kink_step"] = 1e-5  # tiny steps: very slow
    d["settings"]["min_step"] = 1e-6
    cert.write_text(json.dumps(d))
    capsys.readouterr()
    assert main(["recheck", str(cert), "--timeout", "1"]) == 4
    out = capsys.readouterr().out
    assert "SOLVER FAILURE" in out and "ran out of time" in out
