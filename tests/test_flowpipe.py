"""Flowpipes (fpl_verify/proving/flowpipe.py): the target a flowpipe must enter, and the
compiled validated Taylor integrator."""

from __future__ import annotations

import dataclasses
import json
from fractions import Fraction

import numpy as np
import pytest

from fpl_verify import reach
from fpl_verify.basis import Basis, Policy
from fpl_verify.problem import Box
from fpl_verify.proving.flowpipe import Target

THETA = np.array([[0.0, -2.75, -2.75]])  # duffing: u = sat(-2.75 (x1 + x2))


def _exact_q(x, m, P):
    d = [Fraction(a) - Fraction(b) for a, b in zip(x, m)]
    return sum(d[i] * Fraction(P[i][j]) * d[j] for i in range(len(d)) for j in range(len(d)))


def _random_case(rng, n):
    A = rng.normal(size=(n, n))
    P = A @ A.T + 0.1 * np.eye(n)
    m = rng.normal(size=n)
    level = float(rng.uniform(0.5, 2.0))
    c = m + rng.normal(size=n) * rng.uniform(0.0, 0.6)
    B = np.linalg.qr(rng.normal(size=(n, n)))[0] * rng.uniform(0.5, 1.5)
    rad = rng.uniform(0.0, 0.3, n) ** 2
    off = rng.uniform(-0.5, 0.5, n) * rad
    return P, m, level, c, B, off - rad, off + rad


@pytest.mark.parametrize("n", [2, 3, 4])
def test_the_ellipsoid_test_never_says_inside_when_a_sampled_point_is_outside(n):
    """Sampled points of c + B r (corners included), evaluated EXACTLY (fractions): when
    the test says inside, every one of them is in the ellipsoid. Both answers occur."""
    rng = np.random.default_rng(n)
    said = {True: 0, False: 0}
    for _ in range(120):
        P, m, level, c, B, rlo, rhi = _random_case(rng, n)
        t = Target.ellipsoid(m, P, level)
        inside = t.contains_form(c, B, rlo, rhi)
        said[inside] += 1
        if not inside:
            continue
        corners = np.array(np.meshgrid(*zip(rlo, rhi))).reshape(n, -1).T
        rs = np.vstack([corners, rlo + rng.random((20, n)) * (rhi - rlo)])
        for r in rs:
            x = [Fraction(ci) + sum(Fraction(B[i, k]) * Fraction(r[k]) for k in range(n))
                 for i, ci in enumerate(c)]
            assert _exact_q(x, m, P) <= Fraction(level), (c, B, rlo, rhi)
    assert said[True] > 5 and said[False] > 5, said


def test_the_ellipsoid_test_is_exact_about_a_point_one_ulp_outside():
    t = Target.ellipsoid([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]], 1.0)
    out = np.nextafter(1.0, 2.0)
    assert not t.contains_form([out, 0.0], np.eye(2), [0.0, 0.0], [0.0, 0.0])
    assert not t.contains_box([0.0, 0.0], [out, 0.0])
    assert t.contains_form([0.5, 0.0], np.eye(2), [-0.1, -0.1], [0.1, 0.1])
    # a box whose corners are outside though its centre is deep inside
    assert not t.contains_box([-0.8, -0.8], [0.8, 0.8])
    # the Lohner form is tighter than its hull: a thin rotated slab inside the disc whose
    # box hull is not
    B = np.array([[1.0, -1.0], [1.0, 1.0]]) / np.sqrt(2.0)
    rlo, rhi = [-0.99, -0.05], [0.99, 0.05]
    assert t.contains_form([0.0, 0.0], B, rlo, rhi)
    from fpl_verify.proving.flowpipe import form_hull

    lo, hi = form_hull([0.0, 0.0], B, rlo, rhi)
    assert not t.contains_box(lo, hi)


def test_a_box_target_is_the_goal_box_test():
    t = Target.box(Box((-0.2, -0.2), (0.2, 0.2)))
    assert t.contains_box([-0.2, -0.1], [0.2, 0.1])
    assert not t.contains_box([-0.2, -0.1], [np.nextafter(0.2, 1.0), 0.1])
    assert t.contains_form([0.0, 0.0], np.eye(2), [-0.1, -0.1], [0.1, 0.1])
    assert not t.contains_form([0.0, 0.0], np.eye(2), [-0.1, -0.1], [0.2, 0.1])


def test_targets_round_trip_through_json_and_malformed_ones_are_refused():
    t = Target.ellipsoid([0.1, -0.2], [[2.0, 0.5], [0.5, 1.0]], 0.3)
    assert Target.from_json(json.loads(json.dumps(t.to_json()))) == t
    b = Target.box(Box((-1.0, -2.0), (1.0, 2.0)))
    assert Target.from_json(b.to_json()) == b
    for bad in ({"kind": "ball"}, {"kind": "box", "lo": [1.0], "hi": [0.0]},
                {"kind": "ellipsoid", "center": [0.0], "P": [[1.0, 0.0]], "level": 1.0},
                {"kind": "ellipsoid", "center": [0.0], "P": [[1.0]], "level": "x"},
                {"kind": "ellipsoid", "center": [0.0], "P": [[float("nan")]], "level": 1.0}):
        with pytest.raises(ValueError):
            Target.from_json(bad)


def _duffing(problem, I=None):
    if I is not None:
        problem = dataclasses.replace(problem, initial_set=I)
    return Policy(problem, Basis.affine(problem), THETA)


def test_the_old_engine_stops_at_an_ellipsoid_target(duffing_problem):
    """From a small box the codac engine reaches a disc around 0 that lies inside G,
    later than it reaches G's box (the disc is smaller); a disc far from the orbit is
    not reached."""
    policy = _duffing(duffing_problem)
    pr = policy.problem
    loop = reach.ClosedLoop.of(policy)
    lo, hi = [0.3, 0.3], [0.35, 0.35]
    kw = dict(goal=pr.goal_set, domain=pr.domain, horizon=6.0)
    to_g = reach.integrate(loop, lo, hi, **kw)
    disc = Target.ellipsoid([0.0, 0.0], np.eye(2), 0.01)  # radius 0.1 inside G
    to_disc = reach.integrate(loop, lo, hi, target=disc, **kw)
    assert to_g.reached and to_disc.reached and to_disc.time > to_g.time
    far = Target.ellipsoid([2.5, 2.5], np.eye(2), 0.01)
    assert not reach.integrate(loop, lo, hi, target=far, **kw).reached


def test_a_reach_certificate_records_its_target_and_an_ellipsoid_one_is_not_the_property(
        tmp_path, duffing_problem):
    import shutil
    from pathlib import Path

    from fpl_verify.files import save_policy
    from fpl_verify.verifier import recheck

    root = Path(__file__).resolve().parents[1]
    I = Box((0.3, 0.3), (0.4, 0.4))
    problem = dataclasses.replace(duffing_problem, initial_set=I)
    policy = _duffing(problem)
    shutil.copy(root / "examples" / "duffing.json", tmp_path / "duffing.json")
    d = json.loads((tmp_path / "duffing.json").read_text())
    d["initial_set"] = {"lo": list(I.lo), "hi": list(I.hi)}
    (tmp_path / "duffing.json").write_text(json.dumps(d))
    pp = tmp_path / "p.policy.json"
    save_policy(policy, pp, problem_ref=tmp_path / "duffing.json")
    disc = Target.ellipsoid([0.0, 0.0], np.eye(2), 0.01)
    r = reach.prove(policy, workers=1, max_seconds=60, target=disc)
    assert r.verdict == reach.VERIFIED, r.reason
    cert = tmp_path / "p.reach.json"
    out = reach.certificate_dict(r, policy, pp, cert)
    assert Target.from_json(out["target"]) == disc
    cert.write_text(json.dumps(out))
    rr = recheck(cert, workers=1)
    assert rr.verdict == "UNKNOWN" and "ellipsoid" in rr.reason, rr
    # the same cover with the target removed is the goal box: proven, since the disc is in G
    out.pop("target")
    cert.write_text(json.dumps(out))
    assert recheck(cert, workers=1).verdict == "VERIFIED"
    # a box target outside G: the traces reach it, but that is not the property
    out["target"] = {"kind": "box", "lo": [-0.1, -0.1], "hi": [0.3, 0.1]}
    cert.write_text(json.dumps(out))
    rr = recheck(cert, workers=1)
    assert rr.verdict != "VERIFIED", rr
