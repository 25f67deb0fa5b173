"""The region of attraction Omega (fpl_verify.proving.roa) and the composite proof
(fpl_verify.proving.composite): a proven Omega holds on simulation; wrong levels, wrong
centres, the soundness corpus's wrong certificates and policies are never VERIFIED; a
composite file re-checks, and every forged field of it is refused or re-proved false;
every VERIFIED here passes the independent simulation check (fpl_verify.crosscheck)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_soundness import WRONG, WRONG_POLICIES, _ids

from fpl_verify.certificate import VERIFIED, Certificate
from fpl_verify.crosscheck import crosscheck
from fpl_verify.files import load_policy, save_policy
from fpl_verify.problem import Box
from fpl_verify.proving import composite, roa
from fpl_verify.verifier import closed_loop_rhs, recheck

ROOT = Path(__file__).resolve().parents[1]
POLICY = load_policy(ROOT / "proofs" / "duffing.policy.json")  # T = 10 s
SMALL_I = Box((-1.0, 0.8), (-0.8, 1.0))  # outside Omega: two cells of flowpipes into it
QUICK = dict(samples=4000, steps=3, shapes=1, scales=())  # Lyapunov shapes only


@pytest.fixture(scope="module")
def omega():
    r = roa.find_roa(POLICY, **QUICK)
    assert r.verified, r.reason
    return r


def _with_I(policy, I):
    return dataclasses.replace(policy, problem=dataclasses.replace(policy.problem,
                                                                   initial_set=I))


def _V(cert, X):
    D = np.atleast_2d(X) - np.asarray(cert.center)
    return np.einsum("bi,ij,bj->b", D, cert.P, D)


def test_a_proven_omega_is_invariant_and_reaches_G_within_its_time_on_simulation(omega):
    cert = omega.certificate
    assert all(r.status == "unsat" for r in cert.results)
    assert {r.kind for r in cert.results} <= set(roa.ROA_KINDS)
    assert not any(r.kind == "start" for r in cert.results)
    assert 0 < omega.reach_time <= 0.5 * POLICY.problem.horizon
    assert 0 < omega.volume_fraction(POLICY.problem.initial_set)
    # states on Omega's boundary and inside: RK4 (dt 1e-3) stays in Omega and enters G
    rng = np.random.default_rng(3)
    L = np.linalg.cholesky(np.linalg.inv(cert.P))
    z = rng.normal(size=(300, 2))
    z /= np.linalg.norm(z, axis=1)[:, None]
    Z = np.asarray(cert.center) + (z * np.sqrt(cert.c_out * rng.uniform(0.5, 1, 300))[:, None]) @ L.T
    f, dt = closed_loop_rhs(POLICY), 1e-3
    G = POLICY.problem.goal_set
    entered = G.contains(Z)
    for _ in range(int(omega.reach_time / dt) + 1):
        k1 = f(Z)
        k2 = f(Z + dt / 2 * k1)
        k3 = f(Z + dt / 2 * k2)
        Z = Z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + f(Z + dt * k3))
        assert np.all(_V(cert, Z) <= cert.c_out * (1 + 1e-9))
        entered |= G.contains(Z)
    assert entered.all()


def test_a_level_where_V_increases_is_not_verified(omega):
    cert = omega.certificate
    P, center = cert.P, np.asarray(cert.center)
    big = roa.round_sig(0.95 * roa.domain_level(POLICY, P, center), 4, "down")
    _, V, Vdot = roa._annulus(POLICY, P, center, cert.c_in, big, np.random.default_rng(0), 20000)
    assert (Vdot >= 0).any()  # the case is really wrong: V increases somewhere in it
    wrong = Certificate.quadratic(cert.states, P, center, roa.omega_box(POLICY, P, center, big),
                                  cert.c_in, big, cert.eps, "too large", cert.rate)
    checked = roa.check_roa(wrong, POLICY)
    assert roa.roa_verdict(checked, POLICY) != VERIFIED
    assert any(r.kind == "decrease" and r.status == "candidate" and r.real
               for r in checked.results)
    # handed to the composite proof as if it were proven: proved again, refused
    given = roa.RegionOfAttraction(VERIFIED, wrong)
    assert composite.prove(POLICY, omega=given, workers=1, max_seconds=5).verdict != VERIFIED


def test_omega_must_surround_an_equilibrium_inside_G(omega):
    away = _with_I(dataclasses.replace(POLICY, theta=POLICY.theta * 0.1), POLICY.problem.initial_set)
    r = roa.find_roa(away, **QUICK)
    assert r.verdict == "NOT VERIFIED" and "outside G" in r.reason
    assert composite.prove(away, workers=1, max_seconds=5,
                           roa_options=dict(samples=4000, scales=())).verdict != VERIFIED
    # the proven Omega moved so that its inner level set leaves G
    cert = omega.certificate
    shifted = tuple(np.asarray(cert.center) + [0.3, 0.0])
    moved = Certificate.quadratic(cert.states, cert.P, shifted,
                                  roa.omega_box(POLICY, cert.P, np.asarray(shifted), cert.c_out),
                                  0.2, cert.c_out, cert.eps, "moved", cert.rate)
    checked = roa.check_roa(moved, POLICY)
    assert roa.roa_verdict(checked, POLICY) != VERIFIED
    assert any(r.kind == "goal" and r.status == "candidate" for r in checked.results)


def test_an_omega_outside_its_box_proves_nothing_and_is_refused(omega):
    """Every obligation holds vacuously when the ellipsoid misses B (no face point, no
    annulus point in B): the composite proof must not take it (centre inside B, checked)."""
    cert = omega.certificate
    far = Certificate.quadratic(cert.states, cert.P, (2.5, 2.5), cert.box, cert.c_in * 0.01,
                                cert.c_out * 0.01, cert.eps, "far", cert.rate)
    assert not np.any(cert.box.contains(np.array([[2.5, 2.5]])))
    checked = roa.check_roa(far, POLICY)
    assert roa.roa_verdict(checked, POLICY) == VERIFIED  # vacuous: why the shape is checked
    assert "center" in composite.omega_shape_reason(checked)
    given = roa.RegionOfAttraction(VERIFIED, checked)
    r = composite.prove(_with_I(POLICY, Box((2.4, 2.4), (2.45, 2.45))), omega=given, workers=1,
                        max_seconds=5)
    assert r.verdict != VERIFIED and "center" in r.reason


ROA_WRONG = [c for c in WRONG if c[3] in ("wall", "goal", "decrease")]


@pytest.mark.parametrize("name, cert, policy, defect", ROA_WRONG, ids=_ids(ROA_WRONG))
def test_the_corpus_wrong_certificates_are_never_a_verified_omega(name, cert, policy, defect):
    """The corpus's certificates whose defect is not the start obligation (which Omega does
    not have) are wrong regions of attraction too: never VERIFIED, on their own or as the
    Omega of a composite proof."""
    checked = roa.check_roa(cert, policy, timeout=10)
    assert roa.roa_verdict(checked, policy) != VERIFIED, f"SOUNDNESS BUG: {name}"
    given = roa.RegionOfAttraction(VERIFIED, cert)
    r = composite.prove(policy, omega=given, workers=1, max_seconds=5, timeout=10)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by the composite method"


@pytest.mark.parametrize("engine", ["codac", "taylor4"])
@pytest.mark.parametrize("name, scale", WRONG_POLICIES, ids=_ids(WRONG_POLICIES))
def test_the_corpus_wrong_policies_are_never_verified_by_the_composite_method(name, scale,
                                                                              engine):
    """Both flowpipe engines (the compiled one with its chord-Taylor straddling step)."""
    policy = dataclasses.replace(POLICY, theta=POLICY.theta * np.array(scale))
    r = composite.prove(policy, workers=1, max_seconds=5, max_leaves=32, timeout=10,
                        roa_options=QUICK, engine=engine, parts=16)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: policy {name} VERIFIED: {r.reason}"


def test_exact_positive_definiteness():
    pd = composite._positive_definite
    assert pd(np.eye(3)) and pd(np.array([[1.0, 1 - 2**-52], [1 - 2**-52, 1.0]]))
    assert not pd(np.array([[1.0, 1.0], [1.0, 1.0]]))  # singular: the double 1.0 exactly
    assert not pd(np.array([[1.0, 2.0], [2.0, 1.0]])) and not pd(-np.eye(2))
    assert pd(np.array([[1e-300, 0.0], [0.0, 1.0]]))


def test_on_a_budget_the_composite_proof_is_unknown_with_the_fraction_and_the_cells(omega):
    r = composite.prove(POLICY, omega=omega, workers=1, max_seconds=3)
    assert r.verdict == "UNKNOWN" and "of I's volume proven" in r.reason
    assert 0 <= r.fraction < 1 and r.cover.unproven
    assert r.unproven_states().shape[1] == 2
    # the unproven cells and the proven leaves together are I's volume
    cells = sum(np.prod(np.subtract(hi, lo)) for lo, hi, _ in r.cover.unproven)
    proved = sum(np.prod(np.subtract(p.hi, p.lo)) for p in r.cover.leaves)
    assert np.isclose(cells + proved, np.prod(POLICY.problem.initial_set.width))
    assert np.isclose(proved / np.prod(POLICY.problem.initial_set.width), r.fraction)


def test_the_loop_verifier_hands_the_unproven_cells_to_the_learner():
    v = composite.CompositeLoopVerifier(max_seconds=6, workers=1, roa_options=QUICK,
                                        engine="codac")  # too slow to prove I in 6 s
    out = v(POLICY, seed=0)
    assert not out.accepted and out.kind == "abstract" and out.traces
    I = POLICY.problem.initial_set
    assert all(t.shape == (1, 2) and I.contains(t)[0] for t in out.traces)
    assert 0 <= out.detail["proved_fraction"] < 1
    away = dataclasses.replace(POLICY, theta=POLICY.theta * 0.1)  # no Omega: I's states
    out = v(away, seed=0)
    assert not out.accepted and out.traces


def test_without_an_omega_the_loop_verifier_sends_flowpipes_into_G():
    no_omega = dict(QUICK, shapes=0)  # no shape reaches the prover: Omega is never proven
    v = composite.CompositeLoopVerifier(max_seconds=60, workers=1, roa_options=no_omega,
                                        parts=4)
    # a horizon too short for most traces from I to reach G: every cell of I fails, and the
    # four cells' centres (not I's centre and corners) are the abstract counterexamples
    short = dataclasses.replace(POLICY, problem=dataclasses.replace(POLICY.problem,
                                                                    horizon=0.2))
    out = v(short, seed=0)
    assert not out.accepted and out.kind == "abstract"
    assert out.detail["into"] == "goal" and 0 <= out.detail["proved_fraction"] < 0.5
    assert "flowpipes into G" in out.summary
    I = short.problem.initial_set
    pts = np.array([t[0] for t in out.traces[: out.detail["abstract_points"]]])
    assert len(pts) == 4 and I.contains(pts).all()
    assert not np.any(np.all(np.isclose(pts, I.center), axis=1))
    assert len({tuple(p) for p in np.round(pts, 9)}) == 4
    # the real horizon from a small I: the cover reaches G, which proves the property
    small = _with_I(POLICY, SMALL_I)
    out = v(small, seed=0)
    assert out.accepted and out.detail["into"] == "goal" and "VERIFIED" in out.summary
    assert crosscheck(small, random_states=64, seed=1).ok


# --- the composite file --------------------------------------------------------------------


def _files(tmp_path, I=SMALL_I, horizon=None, name="p"):
    d = json.loads((ROOT / "examples" / "duffing.json").read_text())
    d["initial_set"] = {"lo": list(I.lo), "hi": list(I.hi)}
    if horizon is not None:
        d["horizon"] = horizon
    (tmp_path / f"{name}.json").write_text(json.dumps(d))
    policy = _with_I(POLICY, I)
    policy = dataclasses.replace(policy, problem=dataclasses.replace(
        policy.problem, horizon=float(d["horizon"])))
    pp = tmp_path / f"{name}.policy.json"
    save_policy(policy, pp, problem_ref=tmp_path / f"{name}.json")
    return load_policy(pp), pp


@pytest.fixture(scope="module")
def proof(omega, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("composite")
    policy, pp = _files(tmp)
    r = composite.prove(policy, omega=omega, workers=1, max_seconds=120)
    assert r.verdict == VERIFIED, r.reason
    assert crosscheck(policy, random_states=100).ok  # the independent simulation check
    path = tmp / "p.composite.json"
    d = composite.composite_dict(r, policy, pp, path)
    path.write_text(json.dumps(d))
    return tmp, path, d, r


def _forged(proof, edit, name="forged.json"):
    tmp, _, d, _ = proof
    e = json.loads(json.dumps(d))
    edit(e)
    out = tmp / name
    out.write_text(json.dumps(e))
    return recheck(out, workers=1)


def test_a_composite_file_rechecks_from_the_files(proof):
    _, path, d, r = proof
    assert d["format"] == composite.COMPOSITE_FORMAT and len(d["cover"]["tree"]) > 1
    rr = recheck(path, workers=1)
    assert rr.verdict == VERIFIED, rr.reason
    assert rr.reason == r.reason  # the same recomputed times


def _omega_of(d, P=None, center=None, c_out=None):
    from fpl_verify.certificate import certificate_from_dict

    c = certificate_from_dict(d["omega"])
    new = Certificate.quadratic(c.states, c.P if P is None else P,
                                c.center if center is None else center, c.box, c.c_in,
                                c.c_out if c_out is None else c_out, c.eps, c.origin, c.rate)
    new = dataclasses.replace(new, results=c.results, backend=c.backend, delta=c.delta,
                              timeout=c.timeout, policy_path=c.policy_path,
                              policy_sha256=c.policy_sha256, problem_sha256=c.problem_sha256)
    return new.to_dict()


FORGERIES = {
    # the target is recomputed from Omega's numbers: any other is refused
    "target level": (lambda e: e["target"].update(level=2 * e["target"]["level"]), "REFUSED"),
    "target center": (lambda e: e["target"]["center"].__setitem__(0, 0.5), "REFUSED"),
    # Omega's numbers are re-proved
    "omega c_out*1.5": (lambda e: (e["omega"].update(c_out=1.5 * e["omega"]["c_out"]),
                                   e.pop("target")), "NOT VERIFIED"),
    "omega c_in*5": (lambda e: e["omega"].update(c_in=5 * e["omega"]["c_in"]), "NOT VERIFIED"),
    "omega eps*1000": (lambda e: e["omega"].update(eps=1000 * e["omega"]["eps"]),
                       "NOT VERIFIED"),
    "omega obligations": (lambda e: e["omega"]["obligations"].pop(), "REFUSED"),
    # an unbounded or misplaced ellipsoid is refused before anything runs
    "omega P negated": (lambda e: (e.update(omega=_omega_of(e, P=-np.array(e["omega"]["V"]["P"]))),
                                   e.pop("target")), "REFUSED"),
    "omega center outside B": (lambda e: (e.update(omega=_omega_of(e, center=(
        e["omega"]["box"]["hi"][0] + 0.1, 0.0))), e.pop("target")), "REFUSED"),
    # the cover: a malformed tree is refused, another tree re-integrated
    "tree trailing": (lambda e: e["cover"]["tree"].append("L"), "REFUSED"),
    "tree one leaf": (lambda e: e["cover"].update(tree=["L"]), "NOT VERIFIED"),
}


@pytest.mark.parametrize("name", sorted(FORGERIES))
def test_forged_composite_files_are_never_verified(proof, name):
    edit, expected = FORGERIES[name]
    rr = _forged(proof, edit)
    assert rr.verdict == expected, (name, rr.verdict, rr.reason)


def test_the_recorded_times_are_never_read(proof):
    _, _, _, r = proof

    def zero(e):
        for leaf in e["leaves"]:
            leaf["time"] = 0.0
        e.update(omega_reach_time=0.0, flow_time=0.0, reach_time=0.0)
        e["omega"]["reach_time"] = 0.0

    rr = _forged(proof, zero)
    assert rr.verdict == VERIFIED and rr.reason == r.reason


def test_a_leaf_time_plus_omega_time_beyond_T_is_not_verified(proof):
    """The same Omega and cover bound to a problem whose T is just below the proof's time:
    every leaf still enters Omega before T, but the exact sum exceeds T. (A new search
    under that T may find a finer cover that is within it.)"""
    tmp, _, _, r = proof
    total = composite.total_time(r.cover.flow_time, r.omega.certificate)
    T = float(total) - 1e-3
    policy, pp = _files(tmp, horizon=T, name="short")
    e = composite.composite_dict(r, policy, pp, tmp / "short.composite.json")
    (tmp / "short.composite.json").write_text(json.dumps(e))
    rr = recheck(tmp / "short.composite.json", workers=1)
    assert rr.verdict == "NOT VERIFIED" and "exceeds T" in rr.reason, rr


def test_a_composite_file_of_a_changed_policy_is_refused(proof):
    tmp, path, d, _ = proof
    pp = tmp / "p.policy.json"
    saved = pp.read_text()
    try:
        pol = json.loads(saved)
        pol["theta"][0][0] += 1e-9
        pp.write_text(json.dumps(pol))
        rr = recheck(path, workers=1)
        assert rr.verdict == "REFUSED" and "changed" in rr.reason
    finally:
        pp.write_text(saved)


def test_recheck_command_takes_composite_files(proof, capsys):
    from fpl_verify.cli import main

    tmp, path, _, _ = proof
    shutil.copy(path, tmp / "dir_copy.composite.json")
    assert main(["recheck", str(path), "--confirm", "20"]) == 0
    assert "VERIFIED" in capsys.readouterr().out


def test_validate_reads_a_composite_file_without_proving(proof, capsys):
    from fpl_verify.cli import main

    _, path, d, _ = proof
    assert main(["validate", str(path)]) == 0
    assert f"{len(d['leaves'])} boxes" in capsys.readouterr().out
    bad = path.with_name("bad.json")
    bad.write_text(json.dumps(d | {"target": d["target"] | {"level": 1.0}}))
    assert main(["validate", str(bad)]) == 3


@pytest.fixture(scope="module")
def taylor_proof(omega, tmp_path_factory):
    """The full duffing I on the compiled Taylor engine (16 cells of I, split trees)."""
    tmp = tmp_path_factory.mktemp("taylor")
    shutil.copy(ROOT / "examples" / "duffing.json", tmp / "duffing.json")
    pp = tmp / "p.policy.json"
    save_policy(POLICY, pp, problem_ref=tmp / "duffing.json")
    policy = load_policy(pp)
    r = composite.prove(policy, omega=omega, engine="taylor4", parts=16, max_seconds=300,
                        max_leaves=200_000)
    assert r.verdict == VERIFIED, r.reason
    assert crosscheck(policy, random_states=100).ok
    path = tmp / "p.composite.json"
    d = composite.composite_dict(r, policy, pp, path)
    path.write_text(json.dumps(d))
    return tmp, path, d, r


def test_a_taylor_engine_composite_file_rechecks_and_forged_split_trees_do_not(taylor_proof):
    _, path, d, r = taylor_proof
    assert d["engine"] == "taylor4" and len(d["leaves"]) == 16
    rr = recheck(path, workers=1)
    assert rr.verdict == VERIFIED and rr.reason == r.reason, rr
    deep = [i for i, leaf in enumerate(d["leaves"]) if len(leaf["splits"]) > 1]
    assert deep  # some cell's set split on its way into Omega

    def unsplit(e):
        e["leaves"][deep[0]]["splits"] = ["L"]

    assert _forged(taylor_proof, unsplit).verdict == "NOT VERIFIED"
    # a split in the switching surface's normal coordinate (axis n + j for input j: 2
    # here; the search makes them with straddle_normal=1) is replayed like any split, its
    # enclosures recomputed; a code naming no input is not verified
    tree = d["leaves"][deep[0]]["splits"]
    p = next(k for k, node in enumerate(tree) if node != "L")

    def axis(code):
        def edit(e):
            e["leaves"][deep[0]]["splits"][p][1] = code
        return edit

    out = _forged(taylor_proof, axis(2))
    assert out.verdict in (VERIFIED, "NOT VERIFIED") and "neither" not in out.reason, out
    for code in (3, 7):
        out = _forged(taylor_proof, axis(code))
        assert out.verdict == "NOT VERIFIED" and "neither a state index" in out.reason, out
    assert _forged(taylor_proof, lambda e: e.update(engine="taylor3")).verdict == "REFUSED"
    assert _forged(taylor_proof, lambda e: e["leaves"].pop()).verdict == "REFUSED"
    assert _forged(taylor_proof, lambda e: e.pop("engine")).verdict == "REFUSED"
    # the straddling step is recorded and replayed: not a step kind the engine has, or not
    # a whole number, is refused; without it the file is replayed with the first-order
    # step of older files (recomputed either way, never trusted)
    assert d["settings"]["straddle"] == 1
    for bad in (2, 0.5, -1, "chord"):
        out = _forged(taylor_proof, lambda e, b=bad: e["settings"].update(straddle=b))
        assert out.verdict == "REFUSED", (bad, out)
    out = _forged(taylor_proof, lambda e: e["settings"].pop("straddle"))
    assert out.verdict in (VERIFIED, "NOT VERIFIED"), out


@pytest.mark.slow
def test_check_method_composite_writes_a_certificate_that_rechecks(tmp_path, capsys):
    from fpl_verify.cli import main

    policy, pp = _files(tmp_path)
    out = tmp_path / "c.json"
    code = main(["check", str(pp), "--method", "composite", "--samples", "0", "--searches",
                 "0", "--workers", "1", "--certificate", str(out), "--confirm", "20"])
    assert code == 0, capsys.readouterr()
    assert json.loads(out.read_text())["format"] == composite.COMPOSITE_FORMAT
    assert recheck(out, workers=1).verdict == VERIFIED
