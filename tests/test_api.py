"""The public Python API (fpl_verify.api): the same results as the CLI, exceptions with the
CLI's exit codes, silence by default, immutable results, the docstring examples and the
quickstart example."""

from __future__ import annotations

import dataclasses
import doctest
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

import fpl_verify as fpl
from fpl_verify import api, cli
from fpl_verify.errors import (
    EXIT_BAD_INPUT,
    EXIT_COUNTEREXAMPLE,
    EXIT_INCONCLUSIVE,
    EXIT_SOLVER_ERROR,
    BadInput,
    Falsified,
    FplError,
    Inconclusive,
    InternalError,
    SolverFailure,
    SolverTimeout,
)

ROOT = Path(__file__).resolve().parents[1]
PD_POLICY = ROOT / "proofs" / "duffing_pd.policy.json"
PD_CERT = ROOT / "proofs" / "duffing_pd.cert.json"
DUFFING = ROOT / "examples" / "duffing.json"


def _slow_policy(rate: float = 0.1, horizon: float = 10.0) -> fpl.Policy:
    """x' = u, u = -rate x from [0.5, 1]: reaches |x| <= 0.1 only at ln(10)/rate s."""
    x, u = sp.symbols("x u", real=True)
    problem = fpl.Problem(
        name="slow", states=(x,), inputs=(u,), dynamics=(u,), domain=fpl.Box((-2.0,), (2.0,)),
        input_box=fpl.Box((-5.0,), (5.0,)), initial_set=fpl.Box((0.5,), (1.0,)),
        goal_set=fpl.Box((-0.1,), (0.1,)), horizon=horizon,
        mpc=fpl.MPCSettings((1, 1), (1,), step=0.1, horizon=5))
    return fpl.Policy(problem, fpl.Basis.affine(problem), np.array([[0.0, -rate]]))


def test_the_top_level_names_are_the_api_and_the_modules_stay_importable():
    assert fpl.check is api.check and fpl.learn is api.learn and fpl.Verdict is api.Verdict
    assert fpl.BadInput is BadInput and fpl.Problem.__module__ == "fpl_verify.problem"
    # fpl_verify.simulate and fpl_verify.export_c are modules, callable as the functions
    from fpl_verify import simulate as sim

    assert hasattr(sim, "batch_simulate")
    run = fpl.simulate(PD_POLICY, [1.0, -1.0])
    assert isinstance(run, api.Simulation) and run.ok
    with pytest.raises(AttributeError):
        fpl.no_such_name  # noqa: B018


def test_results_are_frozen_with_a_short_repr_and_json(tmp_path):
    problem = fpl.load(DUFFING)
    assert repr(problem) == "Problem('duffing', states=(x1, x2), inputs=(u,))"
    policy = fpl.load(PD_POLICY)
    assert repr(policy) == "Policy('duffing', basis='affine', theta=1x3)"
    run = fpl.simulate(policy, [0.5, 0.5])
    assert repr(run).startswith("Simulation('reached G at t = ")
    json.dumps(run.to_json())
    r = fpl.falsify(policy, samples=50, searches=0)
    assert repr(r) == f"FalsificationResult({r.summary()!r})" and len(repr(r)) < 200
    with pytest.raises(dataclasses.FrozenInstanceError):
        run.step = 1.0  # type: ignore[misc]
    v = api.Verdict("UNKNOWN", "no candidate")
    assert repr(v) == "Verdict('UNKNOWN', 'no candidate')"
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.verdict = "VERIFIED"  # type: ignore[misc]


def test_falsify_gives_what_the_cli_prints(capsys):
    r = fpl.falsify(str(PD_POLICY), samples=300, searches=1, seed=3)
    assert cli.main(["falsify", str(PD_POLICY), "--samples", "300", "--searches", "1",
                     "--seed", "3", "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    mine = r.to_json()
    for key in ("found", "summary", "simulations", "searches", "iterations", "step"):
        assert out[key] == mine[key], key


def test_falsify_finds_a_real_counterexample_and_check_says_falsified():
    policy = _slow_policy()
    r = fpl.falsify(policy, samples=20, searches=0)
    assert r.found and "did not reach G" in r.counterexample.reason
    v = fpl.check(policy, samples=20, searches=0)
    assert v.verdict == "FALSIFIED" and v.exit_code == EXIT_COUNTEREXAMPLE
    assert v.counterexample is r.counterexample or v.counterexample.reason == r.counterexample.reason
    assert v.certificate is None and v.summary().startswith("FALSIFIED: counterexample")
    assert json.loads(json.dumps(v.to_json()))["verdict"] == "FALSIFIED"
    with pytest.raises(Falsified) as exc:
        v.raise_for_outcome()
    assert exc.value.exit_code == EXIT_COUNTEREXAMPLE and exc.value.result is v


def test_check_gives_what_the_cli_prints(tmp_path, capsys):
    """The same verdict object: check --json is {"policy": path} | Verdict.to_json()."""
    path = tmp_path / "slow.policy.json"
    fpl.save(_slow_policy(), path)
    for extra, verdict in (([], "FALSIFIED"), (["--samples", "0", "--searches", "0"], None)):
        code = cli.main(["check", str(path), "--json", "--confirm", "3", *extra])
        out = json.loads(capsys.readouterr().out)
        kw = {"samples": 0, "searches": 0} if extra else {}
        v = fpl.check(path, confirm=3, **kw)
        assert code == v.exit_code and out["verdict"] == v.verdict
        assert verdict is None or v.verdict == verdict
        mine = json.loads(json.dumps(v.to_json()))
        assert out.pop("policy") == str(path) and set(out) == set(mine)
        assert out["reason"] == mine["reason"]
        assert v.verdict != "VERIFIED"  # slower than T: never proved


def test_check_verifies_the_shipped_policy_writes_its_certificate_and_rechecks(tmp_path):
    cert = tmp_path / "pd.cert.json"
    v = fpl.check(PD_POLICY, samples=0, searches=0, confirm=4, certificate=cert)
    assert v.verdict == "VERIFIED" and v.verified and v.exit_code == 0
    assert v.certificate is not None and v.certificate.kind == "quadratic"
    assert v.confirmation is not None and v.confirmation.ok
    assert v.certificate_file == str(cert) and v.to_json()["certificate"] == str(cert)
    assert v.raise_for_outcome() is v
    (r,) = fpl.recheck(cert, confirm=2)
    assert r.verdict == "VERIFIED" and "confirmed by simulation" in r.reason
    # saving the verdict again, elsewhere, binds it to the same policy file
    again = tmp_path / "sub" / "again.json"
    again.parent.mkdir()
    fpl.save(v, again)
    assert [x.verdict for x in fpl.recheck(again, confirm=-1)] == ["VERIFIED"]


def test_check_of_a_policy_object_cannot_write_a_certificate_without_its_file(tmp_path):
    policy = fpl.load(PD_POLICY)
    with pytest.raises(BadInput, match="policy as a file"):
        fpl.check(policy, samples=0, searches=0, certificate=tmp_path / "c.json")
    v = fpl.check(policy, samples=0, searches=0, confirm=-1)
    assert v.verdict == "VERIFIED" and v.confirmation is None
    with pytest.raises(BadInput, match="save the policy first"):
        fpl.save(v, tmp_path / "c.json")
    fpl.save(v, tmp_path / "c.json", policy_file=PD_POLICY)
    assert [x.verdict for x in fpl.recheck(tmp_path / "c.json", confirm=-1)] == ["VERIFIED"]


def test_a_contradicted_verified_raises_an_internal_error(monkeypatch):
    """A prover bug (verify() made to say VERIFIED for a loop slower than T): InternalError
    (exit 4) carrying the CONTRADICTED verdict, never a VERIFIED."""
    from fpl_verify import verifier
    from fpl_verify.verifier import VerificationResult

    monkeypatch.setattr(verifier, "verify",
                        lambda policy, **kw: VerificationResult("VERIFIED", None, "bug", ()))
    with pytest.raises(InternalError) as exc:
        fpl.check(_slow_policy(), samples=0, searches=0, confirm=4)
    assert exc.value.exit_code == EXIT_SOLVER_ERROR
    assert exc.value.result.verdict == "CONTRADICTED" and "not in G at T" in str(exc.value)


def test_a_solver_timeout_raises_and_is_no_verdict():
    with pytest.raises(SolverTimeout) as exc:
        fpl.check(PD_POLICY, samples=0, searches=0, timeout=1e-9)
    assert isinstance(exc.value, SolverFailure) and exc.value.exit_code == EXIT_SOLVER_ERROR
    assert exc.value.result.verdict == "SOLVER TIMEOUT" and "timeout" in str(exc.value)


@pytest.mark.parametrize("call", [
    lambda: fpl.check(PD_POLICY, delta=-1),
    lambda: fpl.check(PD_POLICY, timeout=float("nan")),
    lambda: fpl.check(PD_POLICY, rounds=0),
    lambda: fpl.check(PD_POLICY, samples="many"),
    lambda: fpl.check(PD_POLICY, method="guess"),
    lambda: fpl.check(42),
    lambda: fpl.falsify(PD_POLICY, samples=-1),
    lambda: fpl.falsify(PD_POLICY, chunk=0),
    lambda: fpl.simulate(PD_POLICY, [1.0]),
    lambda: fpl.simulate(PD_POLICY, [1.0, float("inf")]),
    lambda: fpl.load(ROOT / "no-such-file.json"),
    lambda: fpl.save(object(), "x.json"),
    lambda: fpl.learn(DUFFING, method="magic"),
    lambda: fpl.learn(DUFFING, degree=2),
    lambda: fpl.learn(DUFFING, terms="x1; import os"),
    lambda: fpl.plot_traces(PD_POLICY, 2, dims="x1,zz"),
    lambda: fpl.sample_traces(PD_POLICY, 0),
    lambda: fpl.recheck(ROOT / "examples" / "ci"),
])
def test_bad_input_is_bad_input_never_system_exit(call):
    with pytest.raises(BadInput) as exc:
        call()
    assert exc.value.exit_code == EXIT_BAD_INPUT and isinstance(exc.value, FplError)
    assert "\n" not in str(exc.value)


def test_a_dict_in_the_file_format_is_read_like_a_file():
    d = json.loads(DUFFING.read_text())
    assert fpl.validate(DUFFING)["states"] == ["x1", "x2"]
    run = fpl.simulate(json.loads(PD_POLICY.read_text()) | {"problem": d}, [1.0, -1.0])
    assert run.ok
    d["horizon"] = float("nan")
    with pytest.raises(BadInput):
        fpl.learn(d)
    with pytest.raises(BadInput):
        fpl.learn({"format": "fpl-verify/problem/1", "x": object()})


def test_silent_by_default_and_progress_to_a_callback(capsys):
    fpl.check(PD_POLICY, samples=100, searches=1, confirm=2)
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
    lines: list[str] = []
    v = fpl.check(PD_POLICY, samples=100, searches=1, confirm=2, progress=lines.append)
    cap = capsys.readouterr()
    assert v.verified and cap.out == "" and cap.err == ""
    assert lines[0] == "falsifier: 100 simulations, 1 searches"
    assert any(s.startswith("confirmed: ") for s in lines)
    fpl.falsify(PD_POLICY, samples=100, searches=0, progress=True)
    assert "falsify:" in capsys.readouterr().err


def test_learn_returns_the_policy_the_cli_writes(tmp_path, capsys):
    """Same problem, seed and budget: the policy the CLI writes is the API's."""
    r = fpl.learn(DUFFING, samples=300, searches=1, max_iterations=3)
    assert r.outcome in ("SUCCESS", "BUDGET") and r.policy is not None
    assert len(r.iterations) >= 1 and len(r.samples) >= 1 and r.totals["seconds_learner"] >= 0
    assert r.policy.learning["dataset"] and r.policy.provenance["outcome"] == r.outcome
    json.dumps(r.to_json())
    out = tmp_path / "cli.policy.json"
    code = cli.main(["learn", str(DUFFING), "-o", str(out), "--samples", "300",
                     "--searches", "1", "--max-iter", "3", "--quiet", "--json"])
    assert code == r.exit_code
    summary = json.loads(capsys.readouterr().out)
    assert summary["outcome"] == r.outcome and summary["iterations"] == len(r.iterations)
    assert np.array_equal(fpl.load(out).theta, r.policy.theta)
    fpl.save(r, tmp_path / "api.policy.json")
    assert np.array_equal(fpl.load(tmp_path / "api.policy.json").theta, r.policy.theta)
    if not r.ok:
        with pytest.raises(Inconclusive) as exc:
            r.raise_for_outcome()
        assert exc.value.exit_code == EXIT_INCONCLUSIVE


def test_plots_are_figures_and_save_writes_them(tmp_path):
    from matplotlib.figure import Figure

    fig = fpl.plot_traces(PD_POLICY, 3, dims=["x2", "x1"])
    assert isinstance(fig, Figure) and fig.axes[0].get_xlabel() == "x2"
    fpl.save(fig, tmp_path / "t.png")
    fig = fpl.plot_trace(fpl.simulate(PD_POLICY, [1.0, 0.0]))
    fpl.save(fig, tmp_path / "r.png")
    assert (tmp_path / "t.png").stat().st_size > 0 and (tmp_path / "r.png").stat().st_size > 0
    with pytest.raises(BadInput, match="cannot write the plot"):
        fpl.save(fpl.plot_trace(fpl.simulate(PD_POLICY, [1.0, 0.0])),
                 tmp_path / "no" / "such" / "dir.png")


@pytest.mark.parametrize("module", ["fpl_verify.api", "fpl_verify.errors"])
def test_docstring_examples_run(module, monkeypatch):
    """Every public function's docstring example, run from the repository root."""
    monkeypatch.chdir(ROOT)
    mod = importlib.import_module(module)
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0, result
    if module == "fpl_verify.api":
        public = [getattr(mod, n) for n in mod.__all__ if callable(getattr(mod, n))
                  and not isinstance(getattr(mod, n), type)]
        assert public and all(">>>" in (f.__doc__ or "") for f in public)


@pytest.mark.slow
def test_quickstart_learns_checks_simulates_and_plots(tmp_path, capsys):
    """examples/quickstart.py: a sympy plant from scratch, learned, VERIFIED, plotted."""
    spec = importlib.util.spec_from_file_location("quickstart", ROOT / "examples" / "quickstart.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "figures"  # a directory that does not exist yet (the script makes it)
    verdict = module.main(out)
    assert verdict.verdict == "VERIFIED", verdict
    assert verdict.certificate is not None and verdict.confirmation.ok
    for name in ("quickstart_run.png", "quickstart_traces.png", "quickstart.policy.json"):
        assert (out / name).stat().st_size > 0
    assert "Verdict('VERIFIED'" in capsys.readouterr().out
