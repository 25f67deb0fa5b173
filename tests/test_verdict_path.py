"""The verdict path under failure: crashes, dead and stopped workers, refusals, options.

A crash of native code (codac segfaulted on log), a worker process that dies or is
stopped (SIGSTOP), a model the reach method cannot take, or a platform where the FPU
cannot round upward must each end in one line and a distinct exit code (4 for a
solver failure, 2 with the reason for a refusal), within a bounded time, and never in
a signal, a hang, a traceback or a silently unsound answer. Each test is bounded by
SIGALRM (the ``bounded`` fixture), not by a timed assertion.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from fpl_verify.solvers import CANDIDATE, UNKNOWN, UNSAT, Constraint, Query, codac_backend, rounding, workers

from fpl_verify import cli, reach
from fpl_verify.basis import Basis, Policy
from fpl_verify.errors import SolverFailure
from fpl_verify.files import load_problem, save_policy

ROOT = Path(__file__).resolve().parents[1]
y = sp.Symbol("y", real=True)


class Hung(Exception):
    pass


@pytest.fixture()
def bounded():
    """The test fails (instead of hanging the suite) if it runs past 150 s."""

    def alarm(signum, frame):
        raise Hung("the call did not return: an unbounded wait")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(150)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


@pytest.fixture()
def fresh_child():
    """A new isolated child for the test (it is forked on first use, so that it sees the
    test's monkeypatches), killed after it."""
    workers.shutdown_isolated()
    yield
    workers.shutdown_isolated()


def _log_query(rel: str, bound: float) -> Query:
    return Query((y,), (-2.0,), (2.0,), (Constraint(sp.log(y + 3) - bound, rel),), name="log")


@pytest.fixture()
def duffing_files(tmp_path):
    """proofs/ and examples/ copies (the shipped policy, certificate, reach certificate)."""
    (tmp_path / "examples").mkdir()
    shutil.copy(ROOT / "examples" / "duffing.json", tmp_path / "examples")
    shutil.copytree(ROOT / "proofs", tmp_path / "proofs")
    return tmp_path / "proofs"


def _log_certificate(proofs: Path, text: str) -> Path:
    d = json.loads((proofs / "duffing_pd.cert.json").read_text())
    d["V"] = {"kind": "polynomial", "text": text, "origin": "user"}
    d["obligations"] = []  # recheck derives them (with the definedness ones) from V
    out = proofs / "log.cert.json"
    out.write_text(json.dumps(d))
    return out


# --- 1. a codac crash is a solver failure, not a signal --------------------------------------


@pytest.mark.parametrize("forms", ["natural", "both", "centred"])
def test_codac_answers_log_queries_in_every_form(bounded, forms):
    """codac 2.1.2's natural-form contractor segfaulted on log(y + 3) over [-2, 2] (its
    argument positive there): now it is left out for log, and the answers are right."""
    be = codac_backend.CodacBackend(processes=1, forms=forms)
    a = be.solve(_log_query("<=", -1.0), timeout=30)  # log(y + 3) >= 0 on the box
    assert a.status == UNSAT, a
    a = be.solve(_log_query("<=", 0.5), timeout=30)  # holds for y <= e^0.5 - 3
    assert a.status == CANDIDATE and a.point[0] <= np.exp(0.5) - 3 + 1e-3, a


def _crash_natural_log(monkeypatch):
    """Build the natural-form contractor on log anyway: codac's real segfault."""
    monkeypatch.setattr(codac_backend, "natural_form_safe", lambda expr: True)


def test_a_codac_segfault_is_an_unknown_answer_naming_the_signal(bounded, fresh_child,
                                                                 monkeypatch):
    _crash_natural_log(monkeypatch)
    be = codac_backend.CodacBackend(processes=1, forms="natural")
    a = be.solve(_log_query("<=", 0.5), timeout=30)
    assert a.status == UNKNOWN and "SIGSEGV" in a.reason, a
    # the next query gets a new child, and is answered
    monkeypatch.setattr(codac_backend, "natural_form_safe", lambda expr: False)
    workers.shutdown_isolated()
    assert be.solve(_log_query("<=", -1.0), timeout=30).status == UNSAT


def test_a_codac_segfault_in_recheck_and_check_is_exit_4(bounded, fresh_child, monkeypatch,
                                                         duffing_files, capsys):
    _crash_natural_log(monkeypatch)
    cert = _log_certificate(duffing_files, "x1^2 + x2^2 + log(x1 + 10)")
    # codac's crash is what is tested: codac named (auto would give the query to ivk)
    for argv in (["recheck", str(cert), "--backend", "codac"],
                 ["check", "--certificate", str(cert), "--backend", "codac"]):
        capsys.readouterr()
        code = cli.main(argv)
        cap = capsys.readouterr()
        assert code == 4, (argv, cap.out, cap.err)
        assert "SOLVER FAILURE" in cap.out and "SIGSEGV" in cap.out, cap.out
        assert len(cap.out.strip().splitlines()) == 1
    policy = duffing_files / "duffing_pd.policy.json"
    shipped = json.loads((duffing_files / "duffing_pd.cert.json").read_text())["V"]["text"]
    code = cli.main(["check", str(policy), "--samples", "0", "--searches", "0", "--quiet",
                     "--backend", "codac",
                     "--lyapunov", f"{shipped} + log(x1 + 10)/1000000000"])  # passes sampling
    cap = capsys.readouterr()
    assert code == 4, (cap.out, cap.err)
    assert "SIGSEGV" in cap.err and len(cap.err.strip().splitlines()) == 1, cap.err
    assert "Traceback" not in cap.err


def test_recheck_of_a_v_with_log_of_a_negative_number_ends_in_one_line(duffing_files):
    """Found by review: the CLI died with a segfault (exit 139)."""
    cert = _log_certificate(duffing_files, "x1^2 + x2^2 + log(x1 - 10)")
    r = subprocess.run([sys.executable, "-m", "fpl_verify", "recheck", str(cert)],
                       capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, FPL_VERIFY_DEBUG="0"))
    # log(x1 - 10) is undefined on all of B: the definedness obligation, asked first, fails
    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    assert len(r.stdout.strip().splitlines()) == 1 and "NOT VERIFIED" in r.stdout
    assert "defined on B: x1 - 10 > 0" in r.stdout
    assert "Traceback" not in r.stderr


def test_the_isolated_child_is_reused_across_queries(bounded, fresh_child):
    be = codac_backend.CodacBackend(processes=1)
    be.solve(_log_query("<=", -1.0), timeout=30)
    first = workers._ISOLATED[os.getpid()].pids()
    be.solve(_log_query("<=", 0.5), timeout=30)
    assert workers._ISOLATED[os.getpid()].pids() == first  # no process start per query


def _stop_self(*args):
    os.kill(os.getpid(), signal.SIGSTOP)


def _kill_self(*args):
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_stopped_isolated_child_is_a_timeout_and_is_killed(bounded, fresh_child,
                                                             monkeypatch):
    monkeypatch.setattr(codac_backend, "_solve_isolated", _stop_self)
    monkeypatch.setattr(codac_backend, "ISOLATION_GRACE", 0.5)
    be = codac_backend.CodacBackend(processes=1)
    a = be.solve(_log_query("<=", -1.0), timeout=1)
    assert a.status == UNKNOWN and "timeout" in a.reason and "killed" in a.reason, a
    assert os.getpid() not in workers._ISOLATED


# --- 2. dead and stopped pool workers: bounded waits, exit 4 ------------------------------------


def _record_pid_then(action, path):
    def hook(*args):
        Path(path).write_text(str(os.getpid()))
        action()

    return hook


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


_PID_FILE = None  # set by the tests below; read in the forked workers


def _stopping_worker_run(*args):
    Path(_PID_FILE).write_text(str(os.getpid()))
    os.kill(os.getpid(), signal.SIGSTOP)


def _dying_worker_run(*args):
    os.kill(os.getpid(), signal.SIGKILL)


def _slow_query() -> Query:
    """Many boxes before an answer: the pool is used (parallel_after = 0)."""
    x = sp.Symbol("x", real=True)
    return Query((x, y), (-2.0, -2.0), (2.0, 2.0),
                 (Constraint(x**2 + y**2 - 1, "=="), Constraint(x - y - 1e-3, "==")),
                 name="slow")


def test_a_stopped_codac_worker_ends_in_a_timeout_and_is_killed(bounded, monkeypatch, tmp_path):
    global _PID_FILE
    _PID_FILE = str(tmp_path / "pid")
    monkeypatch.setattr(codac_backend, "_worker_run", _stopping_worker_run)
    monkeypatch.setattr(codac_backend, "WORKER_GRACE", 0.5)
    be = codac_backend.CodacBackend(processes=2, parallel_after=0.0, isolate=False)
    a = be.solve(_slow_query(), timeout=2)
    assert a.status == UNKNOWN and "timeout" in a.reason and "killed" in a.reason, a
    assert _gone(int(Path(_PID_FILE).read_text()))  # killed and reaped, not left stopped


def test_a_dead_codac_worker_is_a_failure_not_a_hang(bounded, monkeypatch):
    monkeypatch.setattr(codac_backend, "_worker_run", _dying_worker_run)
    be = codac_backend.CodacBackend(processes=2, parallel_after=0.0, isolate=False)
    a = be.solve(_slow_query(), timeout=60)
    assert a.status == UNKNOWN and "SIGKILL" in a.reason, a


def test_a_stopped_verifier_worker_is_a_solver_failure(bounded, monkeypatch, duffing_files):
    from fpl_verify import verifier
    from fpl_verify.proving import scheduling

    monkeypatch.setattr(scheduling, "_solve_one", _stop_self)
    monkeypatch.setattr(scheduling, "WORKER_GRACE", 0.5)
    r = verifier.recheck(duffing_files / "duffing_pd.cert.json", workers=2, timeout=1)
    assert r.verdict == "SOLVER FAILURE" and "did not answer" in r.reason, r.line()
    monkeypatch.setattr(scheduling, "_solve_one", _kill_self)
    r = verifier.recheck(duffing_files / "duffing_pd.cert.json", workers=2, timeout=60)
    assert r.verdict == "SOLVER FAILURE" and "SIGKILL" in r.reason, r.line()


@pytest.mark.parametrize("hook, n", [("kill", "2"), ("stop", "2"), ("kill", "1")])
def test_a_lost_reach_worker_is_exit_4_in_one_line(bounded, monkeypatch, duffing_files, capsys,
                                                    hook, n):
    """multiprocessing.Pool dropped the dead worker's task and waited forever (and with
    one worker, a crash in the integrator took the CLI down)."""
    monkeypatch.setattr(reach, "_worker_cover", _kill_self if hook == "kill" else _stop_self)
    monkeypatch.setattr(reach, "WORKER_GRACE", 0.5)
    policy = duffing_files / "duffing_pd.policy.json"
    capsys.readouterr()
    code = cli.main(["check", str(policy), "--method", "reach", "--samples", "0",
                     "--searches", "0", "--workers", n, "--reach-seconds", "2", "--quiet",
                     "--reach-engine", "codac"])  # the codac engine's worker processes
    cap = capsys.readouterr()
    assert code == 4, (cap.out, cap.err)
    assert len(cap.err.strip().splitlines()) == 1 and "reach" in cap.err, cap.err
    assert ("SIGKILL" if hook == "kill" else "did not answer") in cap.err
    assert "VERIFIED" not in cap.out


def test_a_lost_reach_recheck_worker_is_a_solver_failure(bounded, monkeypatch, duffing_files):
    from fpl_verify.verifier import recheck

    monkeypatch.setattr(reach, "_recheck_leaves", _kill_self)
    for n in (2, 1):
        r = recheck(duffing_files / "duffing.reach.json", workers=n, timeout=600)
        assert r.verdict == "SOLVER FAILURE" and "SIGKILL" in r.reason, r.line()


def test_workers_report_death_timeout_and_errors(bounded):
    with workers.Workers(2, what="test") as pool:
        pool.submit(os.getpid, ())
        pool.submit(os.getpid, ())
        pids = {pool.wait(10)[1], pool.wait(10)[1]}
        assert pids == set(pool.pids())
        pool.submit(_stop_self, ())
        with pytest.raises(workers.WorkerTimeout):
            pool.wait(0.5)
        pool.submit(int, ("not a number",))
        with pytest.raises(workers.WorkerError, match="ValueError"):
            pool.wait(10)
    assert all(_gone(p) for p in pids)
    with workers.Workers(1, what="test") as pool:
        pool.submit(_kill_self, ())
        with pytest.raises(workers.WorkerLost, match="SIGKILL"):
            pool.wait(10)
    assert not [p for p in multiprocessing.active_children() if p.pid in pids]


# --- 3. the reach method refuses abs, min and max in the model ---------------------------------


@pytest.mark.parametrize("dynamics, name", [("x1 - abs(x1)*x1/10 + u", "abs"),
                                            ("min(x1, 1) + u", "min"),
                                            ("max(x1, -1) - x1^3/10 + u", "max")])
def test_reach_refuses_piecewise_models_with_the_reason(bounded, tmp_path, capsys, dynamics,
                                                       name):
    """It crashed: "ValueError: operation sign is outside the grammar"."""
    d = json.loads((ROOT / "examples" / "duffing.json").read_text())
    d["dynamics"]["x2"] = dynamics
    (tmp_path / "p.json").write_text(json.dumps(d))
    pr = load_problem(tmp_path / "p.json")
    save_policy(Policy(pr, Basis.affine(pr), np.array([[0.0, -2.75, -2.75]])),
                tmp_path / "p.policy.json", problem_ref=tmp_path / "p.json")
    for workers_arg in ("1", "2"):
        capsys.readouterr()
        code = cli.main(["check", str(tmp_path / "p.policy.json"), "--method", "reach",
                         "--samples", "0", "--searches", "0", "--workers", workers_arg,
                         "--reach-seconds", "30", "--quiet"])
        cap = capsys.readouterr()
        assert code == 2, (cap.out, cap.err)
        assert cap.out.startswith("UNKNOWN") and f"{name} in the dynamics" in cap.out
        assert len(cap.out.strip().splitlines()) == 1 and not cap.err.strip(), cap.err


def test_piecewise_reason_sees_the_policy_terms_too(duffing_problem):
    basis = Basis(duffing_problem.states, (sp.Abs(duffing_problem.states[0]),), 1, True)
    policy = Policy(duffing_problem, basis, np.array([[0.0, -1.0]]))
    assert "abs in the policy" in reach.piecewise_reason(policy)
    assert reach.piecewise_reason(Policy(duffing_problem, Basis.affine(duffing_problem),
                                         np.array([[0.0, -2.75, -2.75]]))) is None


# --- 4. no upward rounding, no interval arithmetic ---------------------------------------------


def test_upward_refuses_when_libm_is_missing(monkeypatch):
    monkeypatch.setattr(rounding, "_libm", lambda: None)
    with pytest.raises(SolverFailure, match="libm"):
        with rounding.upward():
            pass


def test_upward_refuses_when_the_mode_does_not_take(monkeypatch):
    monkeypatch.setattr(rounding, "set_mode", lambda mode: None)
    with pytest.raises(SolverFailure, match="did not make the FPU round upward"):
        with rounding.upward():
            pass


def test_without_upward_rounding_codac_does_not_run(bounded, fresh_child, monkeypatch,
                                                    duffing_files, capsys):
    monkeypatch.setattr(rounding, "_libm", lambda: None)
    ok, why = codac_backend.CodacBackend.available()
    assert not ok and "round upward" in why
    a = codac_backend.CodacBackend(processes=1).solve(_log_query("<=", -1.0), timeout=30)
    assert a.status == UNKNOWN and "libm" in a.reason, a  # never an unsat
    capsys.readouterr()
    # codac named: auto would answer with ivk, which needs round-to-nearest only
    assert cli.main(["recheck", str(duffing_files / "duffing_pd.cert.json"),
                     "--backend", "codac"]) == 4
    out = capsys.readouterr().out
    assert "SOLVER FAILURE" in out and "libm" in out and len(out.strip().splitlines()) == 1
    policy = duffing_files / "duffing_pd.policy.json"
    assert cli.main(["check", str(policy), "--method", "reach", "--samples", "0",
                     "--searches", "0", "--workers", "1", "--quiet",
                     "--reach-engine", "codac"]) == 4
    err = capsys.readouterr().err
    assert "libm" in err and len(err.strip().splitlines()) == 1, err


# --- 5. option values that start with '-' ------------------------------------------------------


def test_negative_values_are_values(capsys):
    policy = str(ROOT / "proofs" / "duffing.policy.json")
    assert cli.main(["simulate", policy, "--x0", "-0.3,0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["x0"] == [-0.3, 0.0]
    assert cli.main(["simulate", policy, "--x0", "-0.3", "-0.1"]) == 3  # two words: usage
    p = cli.build_parser()
    args = p.parse_args(["check", policy, "--lyapunov", "-x1^2+x2^2", "--delta", "-1e-3"])
    assert args.lyapunov == "-x1^2+x2^2" and args.delta == -1e-3
    capsys.readouterr()
    assert cli.main(["check", policy, "--delta", "-1"]) == 3  # our message, not usage
    assert "--delta must be a positive number" in capsys.readouterr().err
    args = p.parse_args(["learn", "x.json", "-o", "-1.json"])  # a short option's value
    assert args.output == "-1.json"
    with pytest.raises(SystemExit):  # an option is still an option
        p.parse_args(["simulate", policy, "--x0", "--json"])
    with pytest.raises(SystemExit):
        p.parse_args(["simulate", policy, "--x0", "-h"])


# --- 6. clean output ---------------------------------------------------------------------------


def test_check_output_has_no_library_chatter(duffing_files):
    """scipy's "Optimization terminated successfully." was inside the falsifier's
    progress line, and cvxpy's UserWarning in make demo."""
    env = dict(os.environ, PYTHONWARNINGS="default")
    r = subprocess.run([sys.executable, "-m", "fpl_verify", "check",
                        str(duffing_files / "duffing_pd.policy.json"), "--samples", "200",
                        "--searches", "1", "--iterations", "20"],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode in (0, 2), (r.stdout, r.stderr)
    assert "adversarial" in r.stderr  # the progress line is there
    for chatter in ("Optimization terminated", "UserWarning", "Warning:"):
        assert chatter not in r.stderr, r.stderr


def test_solve_quietly_hides_only_the_status_warnings():
    """cvxpy warns "Solution may be inaccurate" (a UserWarning) on an optimal_inaccurate
    SDP, as the verifier's SCS fallback can give; the status says it already."""
    import cvxpy as cp

    from fpl_verify.mve import solve_quietly

    P, t = cp.Variable((3, 3), PSD=True), cp.Variable()
    A = np.array([[-1.0, 2.0, 0.0], [0.0, -1.0, 1.0], [0.0, 0.0, -2.0]])
    prob = cp.Problem(cp.Maximize(t), [A.T @ P + P @ A << -t * np.eye(3), cp.trace(P) <= 1])

    class Other:
        def solve(self, **options):
            warnings.warn("something else", UserWarning, stacklevel=1)

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        solve_quietly(prob, solver="SCS", max_iters=3)
        assert prob.status == "optimal_inaccurate"  # the case the warning is about
        assert not seen, [str(w.message) for w in seen]
        solve_quietly(Other())
        assert [str(w.message) for w in seen] == ["something else"]
