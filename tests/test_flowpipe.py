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


# --- the compiled validated Taylor engine ----------------------------------------------------

from scipy.integrate import solve_ivp  # noqa: E402

from fpl_verify.proving import flowpipe as fp  # noqa: E402


def _flow_record(policy, lo, hi, settings=None, horizon=None, target=None):
    pr = policy.problem
    st = settings or fp.TaylorSettings()
    loop = fp.TaylorLoop.of(policy, st.order)
    sets = fp.Sets.of_boxes([(lo, hi)], st.step)
    status, kinds, rec = fp.flow(loop, sets, st, target or Target.box(pr.goal_set), pr.domain,
                                 float(horizon or pr.horizon), may_split=[False], record=4000)
    r = rec[0]
    return int(status[0]), kinds[0], r[~np.isnan(r[:, 0])]


def _assert_contains(policy, lo, hi, rows, n_points=25, seed=0, tol=1e-9):
    """DOP853 (rtol 1e-12) traces from random points and the corners of [lo, hi] lie in
    the enclosure at every step end."""
    n = len(lo)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    rng = np.random.default_rng(seed)
    corners = np.array(np.meshgrid(*zip(lo, hi))).reshape(n, -1).T
    starts = np.vstack([corners, lo + rng.random((n_points, n)) * (hi - lo)])
    _assert_traces_inside(policy, starts, rows, tol)


def _assert_traces_inside(policy, starts, rows, tol=1e-9):
    """DOP853 (rtol 1e-12) traces from ``starts`` lie in the recorded hulls ``rows`` at
    every step end."""
    from fpl_verify.verifier import closed_loop_rhs

    f = closed_loop_rhs(policy)
    n = starts.shape[1]
    times = rows[:, 0]
    for x0 in starts:
        sol = solve_ivp(lambda t, x: f(x[None, :])[0], (0.0, times[-1]), x0, t_eval=times,
                        method="DOP853", rtol=1e-12, atol=1e-12)
        xs = sol.y.T
        assert xs.shape[0] == len(times)
        below = xs < rows[:, 1:1 + n] - tol
        above = xs > rows[:, 1 + n:1 + 2 * n] + tol
        assert not (below.any() or above.any()), (x0, np.argwhere(below | above)[:3])


@pytest.mark.parametrize("straddle", [fp.FIRST_ORDER, fp.CHORD_TAYLOR])
def test_taylor_enclosures_hold_duffing_traces_through_saturation_and_its_kinks(examples_dir,
                                                                                straddle):
    from fpl_verify.files import load_policy

    policy = load_policy(examples_dir.parent / "proofs" / "duffing.policy.json")
    lo, hi = [-0.9375, 0.25], [-0.875, 0.5]
    st = fp.TaylorSettings(straddle=straddle)
    status, kinds, rows = _flow_record(policy, lo, hi, settings=st)
    kink = 1 if straddle == fp.FIRST_ORDER else 2  # the straddling step's kind
    assert status == fp.REACHED and kinds[0] > 0 and kinds[kink] > 0, (status, kinds)
    assert kinds[3 - kink] == 0
    modes = set(rows[:, -1].astype(int))
    assert (-1 if kink == 1 else -2) in modes and len(modes) >= 3  # kinks, two modes at least
    _assert_contains(policy, lo, hi, rows)


@pytest.mark.parametrize("name, x, r, horizon", [
    ("car", [0.6, 0.6, 0.3, 0.05], 0.01, 2.5),
    ("ducted_fan", [0.4, 0.1, 0.1, 0.1, 0.1], 0.005, 1.0),
])
def test_taylor_enclosures_hold_the_learned_policies_traces(examples_dir, name, x, r, horizon):
    from fpl_verify.files import load_policy

    policy = load_policy(examples_dir / f"{name}.learned.policy.json")
    x = np.asarray(x)
    status, kinds, rows = _flow_record(policy, x - r, x + r, horizon=horizon)
    assert len(rows) >= 5, (status, kinds)
    _assert_contains(policy, x - r, x + r, rows, n_points=12)


def _linear_problem(tmp_path):
    from fpl_verify.files import load_problem

    d = {"format": "fpl-verify/problem/1", "name": "linear", "states": ["x", "y"],
         "inputs": ["u"], "dynamics": {"x": "-0.5*x + 2*y", "y": "-2*x - 0.5*y + u"},
         "domain": {"lo": [-5, -5], "hi": [5, 5]}, "input_box": {"lo": [-100], "hi": [100]},
         "initial_set": {"lo": [0.5, 0.5], "hi": [1, 1]},
         "goal_set": {"lo": [-0.05, -0.05], "hi": [0.05, 0.05]}, "horizon": 10,
         "mpc": {"stage_weights": [1, 1, 1], "terminal_weights": [1, 1], "step": 0.2,
                 "horizon": 10}, "basis": "affine"}
    (tmp_path / "linear.json").write_text(json.dumps(d))
    return load_problem(tmp_path / "linear.json")


def test_taylor_enclosures_contain_the_exact_flow_of_a_linear_ode(tmp_path):
    """x' = A x (u = 0 inside its bounds): the flow is exp(A t), applied to the corners and
    random points of the start box (a box's image is the parallelepiped of its corners)."""
    from scipy.linalg import expm

    pr = _linear_problem(tmp_path)
    policy = Policy(pr, Basis.affine(pr), np.zeros((1, 3)))
    A = np.array([[-0.5, 2.0], [-2.0, -0.5]])
    lo, hi = np.array([0.5, 0.5]), np.array([1.0, 1.0])
    status, kinds, rows = _flow_record(policy, lo, hi)
    assert status == fp.REACHED and kinds[1] == 0
    rng = np.random.default_rng(2)
    pts = np.vstack([np.array(np.meshgrid(*zip(lo, hi))).reshape(2, -1).T,
                     lo + rng.random((30, 2)) * (hi - lo)])
    for row in rows:
        xs = pts @ expm(A * row[0]).T
        assert np.all(xs >= row[1:3] - 1e-12) and np.all(xs <= row[3:5] + 1e-12), row[0]
    # and the enclosure is tight: within 25% of the exact image's hull at the end
    last = rows[-1]
    xs = pts @ expm(A * last[0]).T
    assert np.all(last[3:5] - last[1:3] <= 1.25 * (xs.max(0) - xs.min(0)) + 1e-4)


def _small_duffing_files(tmp_path, duffing_problem, theta=THETA, I=((0.3, 0.3), (0.4, 0.4))):
    from pathlib import Path

    from fpl_verify.files import save_policy

    root = Path(__file__).resolve().parents[1]
    I = Box(*I)
    problem = dataclasses.replace(duffing_problem, initial_set=I)
    policy = Policy(problem, Basis.affine(problem), np.asarray(theta, float))
    d = json.loads((root / "examples" / "duffing.json").read_text())
    d["initial_set"] = {"lo": list(I.lo), "hi": list(I.hi)}
    (tmp_path / "duffing.json").write_text(json.dumps(d))
    pp = tmp_path / "p.policy.json"
    save_policy(policy, pp, problem_ref=tmp_path / "duffing.json")
    return policy, pp


@pytest.fixture
def taylor_cert(tmp_path, duffing_problem):
    from fpl_verify.files import load_policy

    _, pp = _small_duffing_files(tmp_path, duffing_problem, I=((0.0, 0.0), (1.0, 1.0)))
    policy = load_policy(pp)
    r = reach.prove(policy, engine="taylor4", workers=1, max_seconds=120, max_leaves=20000)
    assert r.verdict == reach.VERIFIED, r.reason
    assert any(t != ["L"] for t in r.splits)  # sets were split in flight
    cert = tmp_path / "p.reach.json"
    cert.write_text(json.dumps(reach.certificate_dict(r, policy, pp, cert)))
    return cert, r


def test_a_taylor_reach_certificate_rechecks_and_forgeries_are_recomputed(taylor_cert):
    from fpl_verify.verifier import recheck

    cert, r = taylor_cert
    d = json.loads(cert.read_text())
    assert d["engine"] == "taylor4" and d["settings"]["order"] == 4
    good = recheck(cert, workers=1)
    assert good.verdict == "VERIFIED", good.reason

    def forged(edit):
        e = json.loads(json.dumps(d))
        edit(e)
        cert.write_text(json.dumps(e))
        return recheck(cert, workers=1)

    # forged times: never read; the recomputed time is reported
    out = forged(lambda e: (e.update(reach_time=0.0), [lv.update(time=0.0) for lv in e["leaves"]]))
    assert out.verdict == "VERIFIED" and out.reason == good.reason
    # a split tree replaced by one leaf (no splits): recomputed, not proved
    out = forged(lambda e: [lv.update(splits=["L"]) for lv in e["leaves"]])
    assert out.verdict == "NOT VERIFIED", out
    # a split moved to another step: recomputed (either proved or not, never trusted)
    def shift(e):
        for lv in e["leaves"]:
            if lv["splits"] != ["L"]:
                lv["splits"][0][0] += 7
    assert forged(shift).verdict in ("VERIFIED", "NOT VERIFIED")
    # settings that make every step fail: recomputed, not proved
    out = forged(lambda e: e["settings"].update(max_width=1e-4, split_width=1e-4))
    assert out.verdict == "NOT VERIFIED", out
    for edit in (lambda e: e.update(engine="taylor9"),
                 lambda e: e["settings"].update(order=5),
                 lambda e: e["settings"].update(min_step=1.0),
                 lambda e: e["leaves"][0].update(splits=[[0, 0], "L"]),
                 lambda e: e["leaves"][0].update(splits=["L", "L"]),
                 lambda e: e["leaves"].append({"time": 1.0, "steps": 1, "splits": ["L"]}),
                 lambda e: e.pop("leaves")):
        out = forged(edit)
        assert out.verdict == "REFUSED", out
    # a split along an axis that is not a state: not proved
    assert forged(lambda e: e["leaves"][0].update(splits=[[0, 5], "L", "L"])).verdict \
        == "NOT VERIFIED"
    # without the engine field the codac engine rechecks it (its own settings required)
    out = forged(lambda e: e.pop("engine"))
    assert out.verdict == "REFUSED", out


@pytest.mark.parametrize("theta", [THETA * np.array([[1, -1, 1]]), THETA * 0.01],
                         ids=["one-gain-flipped", "gains-scaled-0.01"])
def test_wrong_policies_are_never_verified_by_the_taylor_engine(duffing_problem, theta):
    policy = _duffing(duffing_problem)
    policy = Policy(policy.problem, policy.basis, np.asarray(theta, float))
    r = reach.prove(policy, engine="taylor4", workers=1, max_seconds=20, max_leaves=2000)
    assert r.verdict != reach.VERIFIED
    assert r.reason and r.proved_fraction < 1.0


def test_a_policy_that_leaves_x_is_never_reach_verified(tmp_path, duffing_problem):
    """The flipped policy's traces leave X = [-3, 3]^2 (checked by simulation here):
    the Taylor engine does not prove it, whatever its budget."""
    from fpl_verify.verifier import closed_loop_rhs

    theta = THETA * np.array([[1, -1, 1]])
    policy = Policy(duffing_problem, Basis.affine(duffing_problem), theta)
    f = closed_loop_rhs(policy)
    sol = solve_ivp(lambda t, x: f(x[None, :])[0], (0, 10), [1.0, 1.0], rtol=1e-9,
                    events=lambda t, x: 3.0 - np.max(np.abs(x)))
    assert sol.t_events[0].size  # it does leave X
    r = reach.prove(policy, engine="taylor4", workers=1, max_seconds=20, max_leaves=500)
    assert r.verdict != reach.VERIFIED and r.failures


# --- the chord-Taylor step (an input straddling a bound) -----------------------------------


def _straddling_problem(tmp_path):
    """u = sat(x) with |u| <= 1, x drifting through the bound slowly (x' = 0.02): a set
    around x = 1 straddles the bound for every step of the horizon."""
    from fpl_verify.files import load_problem

    d = {"format": "fpl-verify/problem/1", "name": "straddle", "states": ["x", "y"],
         "inputs": ["u"], "dynamics": {"x": "0.02 + 0.01*sin(y)", "y": "-y + 2*u + 0.3*x*y"},
         "domain": {"lo": [-5, -5], "hi": [5, 5]}, "input_box": {"lo": [-1], "hi": [1]},
         "initial_set": {"lo": [0.9, 0.5], "hi": [1.1, 0.7]},
         "goal_set": {"lo": [-0.05, -0.05], "hi": [0.05, 0.05]}, "horizon": 3,
         "mpc": {"stage_weights": [1, 1, 1], "terminal_weights": [1, 1], "step": 0.2,
                 "horizon": 10}, "basis": "affine"}
    (tmp_path / "straddle.json").write_text(json.dumps(d))
    return load_problem(tmp_path / "straddle.json")


@pytest.mark.parametrize("straddle", [fp.FIRST_ORDER, fp.CHORD_TAYLOR])
def test_enclosures_hold_traces_through_a_long_straddle(tmp_path, straddle):
    """Every step of the horizon straddles (the raw value x crosses the bound 1 inside the
    set); the enclosures hold DOP853 traces at every step end, and the chord-Taylor step
    is no wider than the first-order one at the end, in fewer steps."""
    pr = _straddling_problem(tmp_path)
    policy = Policy(pr, Basis.affine(pr), np.array([[0.0, 1.0, 0.0]]))
    lo, hi = [0.9, 0.5], [1.1, 0.7]
    st = fp.TaylorSettings(straddle=straddle, max_width=10.0)
    status, kinds, rows = _flow_record(policy, lo, hi, settings=st, horizon=3.0)
    assert status == fp.HORIZON, (status, kinds)
    kink = 1 if straddle == fp.FIRST_ORDER else 2
    assert kinds[kink] == len(rows) and kinds[0] == 0, kinds  # every step straddled
    assert rows[-1, 0] >= 3.0 - 1e-9
    _assert_contains(policy, lo, hi, rows, n_points=20)
    width = rows[-1, 3:5] - rows[-1, 1:3]
    if straddle == fp.CHORD_TAYLOR:
        _, _, first = _flow_record(policy, lo, hi, horizon=3.0,
                                   settings=fp.TaylorSettings(straddle=fp.FIRST_ORDER,
                                                              max_width=10.0))
        assert np.all(width <= 1.001 * (first[-1, 3:5] - first[-1, 1:3])), (width, first[-1])
        assert len(rows) < len(first)  # at the normal step size, not kink_step


def test_the_chord_taylor_step_holds_car_traces_from_a_straddling_set(examples_dir):
    """A car set that straddles u2's bound from its start (the raw u2 spans about
    [2.87, 3.1] on it): chord-Taylor steps, DOP853 traces inside at every step end."""
    from fpl_verify.files import load_policy

    policy = load_policy(examples_dir / "car.learned.policy.json")
    x = np.array([0.2, 0.1, -0.3, -0.04])
    r = np.array([0.01, 0.01, 0.005, 0.005])
    raw = policy.theta @ np.r_[1.0, x]
    assert raw[1] < 3.0 < raw[1] + np.abs(policy.theta[1, 1:]) @ r  # it straddles u2 = 3
    status, kinds, rows = _flow_record(policy, x - r, x + r, horizon=1.0)
    assert kinds[2] > 0 and kinds[1] == 0 and len(rows) >= 5, (status, kinds)
    _assert_contains(policy, x - r, x + r, rows, n_points=20)


def _in_set(sets, s, xs, margin=0.0):
    """Which points xs lie in set s ({c + B r}, r in [Rlo, Rhi] shrunk by ``margin`` of
    its width; floating point, for tests)."""
    r = np.linalg.solve(sets.B[s], (xs - sets.C[s]).T).T
    pad = margin * (sets.Rhi[s] - sets.Rlo[s])
    return np.all((r >= sets.Rlo[s] + pad) & (r <= sets.Rhi[s] - pad), axis=1)


def test_a_normal_split_holds_the_set_halves_its_raw_range_and_its_halves_hold_traces(
        examples_dir):
    """The split in u2's switching-surface normal coordinate of a car set that straddles
    u2's bound: every sampled point of the set lies in one half, each half's raw range
    (its linear part: the car's policy is affine) is half the set's, where halving the
    best frame direction leaves 3/4 of it or more, and DOP853 traces from points of
    each half stay in that half's enclosures at every step end."""
    from fpl_verify.files import load_policy

    policy = load_policy(examples_dir / "car.learned.policy.json")
    st = fp.TaylorSettings()
    loop = fp.TaylorLoop.of(policy, st.order)
    x = np.array([0.2, 0.1, -0.3, -0.04])
    r = np.array([0.01, 0.01, 0.01, 0.002])  # x3's share dominates: re-framing inflates little
    g = policy.theta[1, 1:]
    terms = np.abs(g) * 2 * r
    assert terms.sum() <= fp.INFLATE * terms.max()
    sets = fp.Sets.of_boxes([(x - r, x + r)], st.step)
    n = len(x)
    a, b = fp.split_set(loop, sets, 0, n + 1)
    assert not np.allclose(a.B[0], np.eye(n))  # re-framed
    width = [float(np.abs(g @ h.B[0]) @ (h.Rhi[0] - h.Rlo[0])) for h in (sets, a, b)]
    assert width[1] <= 0.5 * width[0] * (1 + 1e-9) and width[2] <= 0.5 * width[0] * (1 + 1e-9)
    # a frame split halves one share of the range only
    assert terms.sum() - terms.max() / 2 >= 0.6 * width[0]
    rng = np.random.default_rng(3)
    corners = np.array(np.meshgrid(*zip(x - r, x + r))).reshape(n, -1).T
    pts = np.vstack([corners, x - r + rng.random((4000, n)) * 2 * r])
    assert np.all(_in_set(a, 0, pts, -1e-9) | _in_set(b, 0, pts, -1e-9))  # the union
    for half in (a, b):
        inside = pts[_in_set(half, 0, pts, 1e-6)]  # before the flow moves the set
        assert len(inside) >= 100
        status, kinds, rec = fp.flow(loop, half, st, Target.box(policy.problem.goal_set),
                                     policy.problem.domain, 1.0, may_split=[False],
                                     record=4000)
        rows = rec[0][~np.isnan(rec[0][:, 0])]
        assert len(rows) >= 5, (status, kinds)
        _assert_traces_inside(policy, inside[:15], rows)


def test_a_normal_split_that_would_inflate_the_set_splits_the_frame_direction(examples_dir):
    from fpl_verify.files import load_policy

    policy = load_policy(examples_dir / "car.learned.policy.json")
    loop = fp.TaylorLoop.of(policy, 3)
    x = np.array([0.2, 0.1, -0.3, -0.04])
    r = np.array([0.01, 0.01, 0.005, 0.005])  # four comparable shares of u2's raw range
    terms = np.abs(policy.theta[1, 1:]) * 2 * r
    assert terms.sum() > fp.INFLATE * terms.max()
    sets = fp.Sets.of_boxes([(x - r, x + r)], 0.1)
    a, b = fp.split_set(loop, sets, 0, 4 + 1)
    k = int(np.argmax(terms))
    assert np.array_equal(a.B[0], np.eye(4)) and a.Rhi[0, k] == b.Rlo[0, k]
    assert np.array_equal(a.Rlo[0, :k], sets.Rlo[0, :k])  # only r_k halved


def test_a_normal_split_code_beyond_the_inputs_is_refused(examples_dir):
    from fpl_verify.files import load_policy

    policy = load_policy(examples_dir / "car.learned.policy.json")
    loop = fp.TaylorLoop.of(policy, 3)
    sets = fp.Sets.of_boxes([([0.0] * 4, [0.1] * 4)], 0.1)
    for k in (4 + loop.m, 4 + loop.m + 7):
        with pytest.raises(ValueError):
            fp.split_set(loop, sets, 0, k)


def test_taylor_settings_record_the_straddling_step():
    st = fp.TaylorSettings()
    assert st.straddle == fp.CHORD_TAYLOR
    assert fp.TaylorSettings.from_json(st.to_json()) == st
    old = st.to_json()
    old.pop("straddle")
    old.pop("straddle_split")
    old.pop("straddle_normal")
    assert fp.TaylorSettings.from_json(old).straddle == fp.FIRST_ORDER  # older files
    assert fp.TaylorSettings.from_json(old).straddle_normal == 0
    for bad in ({"straddle": 2}, {"straddle": 0.5}, {"straddle": True},
                {"straddle_normal": 2}, {"straddle_normal": 0.5},
                {"straddle_split": -1.0}, {"straddle_split": float("nan")}):
        with pytest.raises((ValueError, TypeError)):
            fp.TaylorSettings.from_json(st.to_json() | bad)
