"""The default backend ``auto``: ivk where it accepts the query, codac where it does not.

* A query ivk refuses, or on which ivk crashes or gives up (a full stack), is answered
  by codac, and the answer names codac (``Answer.backend``, the certificate's obligation
  results) with why ivk did not answer (``stats["fallback"]``).
* An ivk crash or unknown never becomes unsat: codac's own answer, or unknown; a crash
  with no fallback is a solver failure (``auto failed:``, exit 4 in the verifier).
* No wrong certificate of the soundness corpus is VERIFIED by auto, also when ivk and
  codac answer different obligations of one certificate; every valid one is.
* ``recheck`` of a certificate proved by codac, ivk or auto uses auto; one proved by an
  exact backend, that backend.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import sympy as sp
from fpl_verify.solvers import (
    BACKENDS,
    DEFAULT_BACKEND,
    Constraint,
    Query,
    available_backends,
    get_backend,
    recheck_backend,
)
from fpl_verify.solvers.auto_backend import AutoBackend, answered_by
from fpl_verify.solvers.codac_backend import CodacBackend
from fpl_verify.solvers.interval_backend import IntervalKernelBackend
from fpl_verify.solvers.query import CANDIDATE, UNKNOWN, UNSAT, Answer

from fpl_verify import verifier
from fpl_verify.certificate import EXACT, VERIFIED, load_certificate
from fpl_verify.errors import SolverFailure
from fpl_verify.files import load_policy
from fpl_verify.verifier import check_certificate, solve_obligations

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_soundness as corpus  # noqa: E402

x, y = sp.symbols("x y")
SAT = Query((x, y), (-2, -2), (2, 2), (Constraint(x**2 + y**2 - 1, "<="),
                                       Constraint(x - sp.Rational(1, 2), ">=")))
UNSAT_Q = Query((x, y), (-2, -2), (2, 2), (Constraint(x**2 + y**2 + sp.sin(x)**2 + 1, "<="),))
QUERIES = [(SAT, CANDIDATE), (UNSAT_Q, UNSAT)]


def _refuse(monkeypatch, when=lambda q: True):
    """Make ivk refuse the queries ``when`` selects."""
    plain = IntervalKernelBackend.accepts

    def accepts(self, query):
        return "test: outside the tape" if when(query) else plain(self, query)

    monkeypatch.setattr(IntervalKernelBackend, "accepts", accepts)


def _crash(monkeypatch, cls=IntervalKernelBackend, attr="_solve"):
    def broken(self, *args, **kwargs):
        raise RuntimeError("the kernel said something odd")

    monkeypatch.setattr(cls, attr, broken)


def test_registry_default_is_auto():
    assert "auto" in BACKENDS and DEFAULT_BACKEND == verifier.DEFAULT_BACKEND == "auto"
    ok, why = available_backends()["auto"]
    assert ok and "ivk" in why and "codac" in why
    be = get_backend()
    assert isinstance(be, AutoBackend) and be.sound and be.name == "auto"
    assert "auto" in verifier.INTERVAL_BACKENDS


@pytest.mark.parametrize("query, expect", QUERIES)
def test_ivk_answers_what_it_accepts(query, expect):
    a = get_backend("auto").solve(query, delta=1e-3, timeout=20)
    assert a.status == expect and a.backend == "ivk" and "fallback" not in a.stats


@pytest.mark.parametrize("query, expect", QUERIES)
def test_refused_query_is_answered_by_codac(monkeypatch, query, expect):
    _refuse(monkeypatch)
    be = get_backend("auto")
    assert be.accepts(query) is None  # codac takes it
    a = be.solve(query, delta=1e-3, timeout=20)
    assert a.status == expect and a.backend == "codac"
    assert "refused" in a.stats["fallback"] and "outside the tape" in a.stats["fallback"]


@pytest.mark.parametrize("query, expect", QUERIES)
def test_ivk_crash_goes_to_codac(monkeypatch, query, expect):
    _crash(monkeypatch)
    a = get_backend("auto").solve(query, delta=1e-3, timeout=20)
    assert a.status == expect and a.backend == "codac"
    assert "ivk failed" in a.stats["fallback"] and "odd" in a.stats["fallback"]


def test_ivk_gave_up_goes_to_codac(monkeypatch):
    """An ivk unknown that is not a timeout (a full stack) is codac's to answer."""
    def full(self, query, delta, timeout):
        return Answer(UNKNOWN, "ivk", reason="the stack of open boxes reached 256")

    monkeypatch.setattr(IntervalKernelBackend, "_solve", full)
    for query, expect in QUERIES:
        a = get_backend("auto").solve(query, delta=1e-3, timeout=20)
        assert a.status == expect and a.backend == "codac", a
        assert "stack" in a.stats["fallback"]


def test_ivk_crash_without_fallback_is_a_failure_never_unsat(monkeypatch):
    _crash(monkeypatch)
    monkeypatch.setattr(CodacBackend, "available",
                        classmethod(lambda cls: (False, "codac does not import: test")))
    be = get_backend("auto")
    for query, _ in QUERIES:
        a = be.solve(query, delta=1e-3, timeout=20)
        assert a.status == UNKNOWN and a.reason.startswith("auto failed: ivk failed:"), a


def test_both_crash_is_a_solver_failure(monkeypatch):
    from fpl_verify.solvers import workers

    _crash(monkeypatch)
    _crash(monkeypatch, CodacBackend, "_search")
    workers.shutdown_isolated()  # the next isolated codac child is forked with the patch
    try:
        a = get_backend("auto").solve(UNSAT_Q, delta=1e-3, timeout=20)
        assert a.status == UNKNOWN and a.reason.startswith("auto failed: codac failed:"), a
        assert "ivk failed" in a.reason
        cert, pol = _duffing()
        with pytest.raises(SolverFailure, match="auto failed"):
            check_certificate(cert, pol, backend="auto", timeout=20)
    finally:
        workers.shutdown_isolated()


def test_ivk_timeout_stays_unknown(monkeypatch):
    """An ivk timeout used the whole budget: unknown, codac is not asked."""
    asked = []
    monkeypatch.setattr(CodacBackend, "_solve",
                        lambda self, *a: asked.append(1) or Answer(UNSAT, "codac"))
    hard = Query((x, y), (-1, -1), (1, 1), (Constraint(
        (x + 1)**2 - x**2 - 2 * x + (y + 1)**2 - y**2 - 2 * y - 2 - sp.Rational(1, 10**9),
        ">="),))
    a = get_backend("auto").solve(hard, delta=1e-7, timeout=0.5)
    assert a.status == UNKNOWN and "timeout" in a.reason and a.backend == "ivk"
    assert not asked


def test_refused_by_both_names_both(monkeypatch):
    _refuse(monkeypatch)
    monkeypatch.setattr(CodacBackend, "accepts", lambda self, q: "test: codac too")
    be = get_backend("auto")
    why = be.accepts(SAT)
    assert "ivk" in why and "codac too" in why
    a = be.solve(SAT, delta=1e-3, timeout=5)
    assert a.status == UNKNOWN and "codac too" in a.reason


# --- the certificate records who answered ----------------------------------------------------

def _duffing():
    return (load_certificate(ROOT / "proofs" / "duffing_pd.cert.json"),
            load_policy(ROOT / "proofs" / "duffing_pd.policy.json"))


def test_certificate_records_each_obligations_backend(monkeypatch, tmp_path):
    cert, pol = _duffing()
    # ivk refuses the decrease queries (asked over the level shell: their variables
    # include the shell's scale) and answers the rest
    _refuse(monkeypatch, lambda q: len(q.variables) > 2)
    c = check_certificate(cert, pol, backend="auto", timeout=30)
    assert c.verdict == VERIFIED and c.backend == "auto"
    by = {r.name: r.backend for r in c.results}
    assert {b for n, b in by.items() if n.startswith("decrease")} == {"codac"}
    assert "ivk" in by.values() and set(by.values()) <= {"ivk", "codac", EXACT}
    fell = [r for r in c.results if r.backend == "codac"]
    assert fell and all("refused" in r.stats["fallback"] for r in fell)
    # the file keeps them
    path = tmp_path / "c.json"
    c.save(path)
    back = load_certificate(path)
    assert [(r.name, r.backend) for r in back.results] == [(r.name, r.backend)
                                                           for r in c.results]
    assert all("refused" in r.stats["fallback"] for r in back.results if r.backend == "codac")


def test_same_answers_as_codac_on_the_shipped_proof():
    cert, pol = _duffing()
    from fpl_verify.certificate import policy_obligations

    obls = policy_obligations(cert, pol)
    a = solve_obligations(obls, "auto", timeout=30)
    b = solve_obligations(obls, "codac", timeout=30)
    assert [r.status for r in a] == [r.status for r in b]
    assert {r.backend for r in a} <= {"ivk", EXACT} and "ivk" in {r.backend for r in a}


def test_recheck_backend_choice():
    for recorded in ("codac", "ivk", "auto", "", None):
        assert recheck_backend(recorded) == "auto"
    for recorded in ("z3", "cvc5", "dreal"):
        assert recheck_backend(recorded) == recorded


# --- the soundness corpus -----------------------------------------------------------------

@pytest.mark.parametrize("name, cert, policy, defect", corpus.WRONG, ids=corpus._ids(corpus.WRONG))
def test_wrong_certificate_never_verified_by_auto(name, cert, policy, defect):
    r = check_certificate(cert, policy, backend="auto", timeout=10)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by auto"
    assert any(x.status == CANDIDATE and (x.real or x.kind == "time") for x in r.results
               if x.kind == defect), (name, [(x.name, x.status) for x in r.results])


MIXED = corpus.WRONG[::4]


@pytest.mark.parametrize("name, cert, policy, defect", MIXED, ids=corpus._ids(MIXED))
def test_wrong_certificate_never_verified_with_mixed_backends(monkeypatch, name, cert, policy,
                                                              defect):
    """ivk refuses every second query: codac answers those, ivk the others."""
    seen = {}
    _refuse(monkeypatch, lambda q: seen.setdefault(q, len(seen)) % 2 == 1)
    r = check_certificate(cert, policy, backend="auto", timeout=10)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by auto (mixed)"


@pytest.mark.parametrize("name, cert, policy", corpus.RIGHT, ids=corpus._ids(corpus.RIGHT))
def test_valid_certificate_verified_by_auto(name, cert, policy):
    r = check_certificate(cert, policy, backend="auto", timeout=20)
    assert r.verdict == VERIFIED, [x.describe() for x in r.failures()]


def test_answered_by_counts_each_backend():
    assert answered_by(["ivk", "exact", "ivk", "codac"]) == " (ivk 2, exact 1, codac 1)"
    assert answered_by([]) == ""
