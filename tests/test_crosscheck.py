"""The independent simulation that confirms (or contradicts) a VERIFIED."""

from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from fpl_verify.basis import Basis, Policy
from fpl_verify.crosscheck import closed_loop, crosscheck
from fpl_verify.files import load_policy
from fpl_verify.problem import Box, CoordinateChange, MPCSettings, Problem

ROOT = Path(__file__).resolve().parents[1]


def one_state(rate: float, horizon: float, name: str = "x", constant=None) -> Policy:
    """x' = u with u = -rate x (unsaturated on I): reaches |x| <= 0.1 from 1 at ln(10)/rate."""
    x, u = sp.symbols(f"{name} u", real=True)
    rhs = u if constant is None else u + 0 * constant
    problem = Problem(
        name="slow", states=(x,), inputs=(u,), dynamics=(rhs,), domain=Box((-2.0,), (2.0,)),
        input_box=Box((-5.0,), (5.0,)), initial_set=Box((0.5,), (1.0,)),
        goal_set=Box((-0.1,), (0.1,)), horizon=horizon,
        mpc=MPCSettings((1, 1), (1,), step=0.1, horizon=5))
    return Policy(problem, Basis.affine(problem), np.array([[0.0, -rate]]))


def test_a_loop_slower_than_the_horizon_fails():
    # ln(10)/0.1 = 23 s > T = 10 s: no trace from [0.5, 1] reaches |x| <= 0.1 in time
    r = crosscheck(one_state(0.1, 10.0), random_states=20)
    assert not r.ok and "not in G at T" in r.failures[0][1]
    assert len(r.failures) == r.traces == 22


def test_the_same_loop_within_its_horizon_passes():
    r = crosscheck(one_state(0.1, 30.0), random_states=20)
    assert r.ok, r.summary()
    assert r.worst_time == pytest.approx(np.log(10) / 0.1, rel=1e-3)  # from x0 = 1


def test_a_policy_that_turns_the_car_round_fails():
    r = crosscheck(load_policy(ROOT / "examples" / "car_flipped.policy.json"), random_states=4)
    assert not r.ok and "leaves X" in r.failures[0][1]


def test_the_shipped_duffing_proof_passes():
    r = crosscheck(load_policy(ROOT / "proofs" / "duffing.policy.json"), random_states=50)
    assert r.ok, r.summary()


def test_the_coordinate_change_comes_from_the_raw_numbers():
    """The closed loop is built from the physical dynamics and the file's shift and scale:
    a shift of 10.0000001 is 10.0000001, whatever Problem.f does with it."""
    x, u = sp.symbols("x u", real=True)
    problem = Problem(
        name="shifted", states=(x,), inputs=(u,), dynamics=(-(x - 10) + u,),
        domain=Box((-2.0,), (2.0,)), input_box=Box((-1.0,), (1.0,)),
        initial_set=Box((-1.0,), (1.0,)), goal_set=Box((-0.1,), (0.1,)), horizon=10.0,
        mpc=MPCSettings((1, 1), (1,), step=0.1, horizon=5),
        coordinates=CoordinateChange((10.0000001,), (0.33333333,), (0.0,)))
    policy = Policy(problem, Basis.affine(problem), np.array([[0.0, 0.0]]))
    Z = np.array([[0.0], [0.5], [-1.0]])
    # z' = s (x' ) with x = x0 + z / s, x' = -(x - 10) = -(1e-7 + z / s)
    want = 0.33333333 * (-(10.0000001 + Z / 0.33333333 - 10))
    assert np.allclose(closed_loop(policy)(Z), want, rtol=0, atol=1e-15)


def test_user_names_never_reach_the_generated_code():
    """A state named like numpy's e, with E in the dynamics, simulates the same loop as
    one named x."""
    plain = closed_loop(one_state(1.0, 10.0, "x", sp.E))
    shadow = closed_loop(one_state(1.0, 10.0, "e", sp.E))
    Z = np.linspace(-1, 1, 7)[:, None]
    assert np.array_equal(plain(Z), shadow(Z))
    assert np.allclose(plain(Z), -Z)


# --- a VERIFIED is confirmed by simulation in check and recheck ------------------------------


def _slow_policy_file(tmp_path) -> Path:
    from fpl_verify.files import save_policy

    path = tmp_path / "slow.policy.json"
    save_policy(one_state(0.1, 10.0), path)  # reaches G after 23 s, T = 10 s
    return path


def test_check_never_prints_a_verified_that_simulation_contradicts(tmp_path, monkeypatch,
                                                                   capsys):
    """A prover bug (here: verify() made to say VERIFIED for a loop slower than T) is an
    internal error, exit 4, and no certificate is written."""
    from fpl_verify import cli, verifier
    from fpl_verify.verifier import VerificationResult

    policy_path = _slow_policy_file(tmp_path)

    def lying_verify(policy, **kw):
        return VerificationResult("VERIFIED", None, "a buggy prover", ())

    monkeypatch.setattr(verifier, "verify", lying_verify)
    cert = tmp_path / "out.cert.json"
    code = cli.main(["check", str(policy_path), "--samples", "0", "--searches", "0",
                     "--quiet", "--confirm", "10", "--certificate", str(cert)])
    out = capsys.readouterr().out
    assert code == 4
    assert out.startswith("INTERNAL ERROR") and "not in G at T" in out, out
    assert len(out.strip().splitlines()) == 1
    assert not cert.exists()


def test_recheck_reports_a_contradicted_proof(tmp_path, monkeypatch, capsys):
    from fpl_verify import cli, verifier
    from fpl_verify.verifier import RecheckResult

    policy_path = _slow_policy_file(tmp_path)
    shipped = ROOT / "proofs" / "duffing_pd.cert.json"
    monkeypatch.setattr(verifier, "recheck",
                        lambda path, **kw: RecheckResult(str(path), "VERIFIED", 0.1, ""))
    from fpl_verify.files import load_policy

    monkeypatch.setattr(verifier, "certified_policy", lambda path: load_policy(policy_path))
    assert cli.main(["recheck", str(shipped), "--confirm", "5"]) == 4
    out = capsys.readouterr().out
    assert "CONTRADICTED" in out and "not in G at T" in out, out
    monkeypatch.undo()
    assert cli.main(["recheck", str(shipped), "--confirm", "5"]) == 0
    out = capsys.readouterr().out
    assert "VERIFIED" in out and "confirmed by simulation: 9 traces" in out, out
