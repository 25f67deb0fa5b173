"""The toolkit from Python: the functions behind every CLI command.

Each CLI command is a thin layer over one function here, with the same defaults and
the same results::

    import fpl_verify as fpl

    problem = fpl.load("examples/duffing.json")        # or a Problem built in sympy
    result = fpl.learn(problem, samples=10**4)         # LearnResult: policy, outcome, dataset
    verdict = fpl.check(result.policy)                 # Verdict: VERIFIED, FALSIFIED, ...
    run = fpl.simulate(result.policy, [0.5, -0.5])     # Simulation: one closed-loop trace
    fig = fpl.plot_trace(run)                          # a matplotlib Figure
    fpl.save(result.policy, "duffing.policy.json")

Results are frozen dataclasses with a short ``repr`` and ``to_json()`` (the JSON the
CLI prints with ``--json``). Errors are the classes of :mod:`fpl_verify.errors`, each
with the CLI's exit code; nothing here raises ``SystemExit`` or prints unless asked:
``progress=True`` writes progress lines to stderr, a callable receives them instead.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

from .errors import (
    EXIT_COUNTEREXAMPLE,
    EXIT_INCONCLUSIVE,
    EXIT_OK,
    EXIT_SOLVER_ERROR,
    BadInput,
    BudgetExhausted,
    Falsified,
    Inconclusive,
    InternalError,
    LearningFailed,
    SolverTimeout,
)

if TYPE_CHECKING:  # the heavy modules load on first use
    import sympy as sp
    from matplotlib.figure import Figure

    from .basis import Basis, Policy
    from .certificate import Certificate
    from .crosscheck import CrossCheck
    from .demonstrator import Demonstration
    from .drive import DriveResult
    from .falsifier import Counterexample, FalsificationResult
    from .loop import IterationStats, Sample
    from .problem import Problem
    from .reach import ReachResult
    from .simulate import Trace
    from .verifier import ReachCertificateFile, RecheckResult, VerificationResult

__all__ = [
    "LearnResult", "Simulation", "Verdict",
    "load", "save", "validate", "learn", "falsify", "check", "recheck", "recheck_each",
    "simulate", "sample_traces", "plot_trace", "plot_traces", "export_c", "make_basis",
    "demonstrate", "check_demonstrator", "export_smt2", "drive", "plot_drive",
]

PathLike = Union[str, "os.PathLike[str]"]
#: ``False`` (silent, the default), ``True`` (lines on stderr), or a callable taking each line
ProgressArg = Union[bool, Callable[[str], None]]

VERIFIED, FALSIFIED = "VERIFIED", "FALSIFIED"
LIKELY_CORRECT, UNKNOWN = "LIKELY CORRECT", "UNKNOWN"
SOLVER_TIMEOUT, CONTRADICTED = "SOLVER TIMEOUT", "CONTRADICTED"


def _reporter(progress: ProgressArg) -> tuple[Callable[[str], None], bool]:
    """(say, bars): where progress lines go, and whether progress bars are drawn (stderr)."""
    if callable(progress):
        return progress, False
    if progress:
        return (lambda s: print(s, file=sys.stderr, flush=True)), True
    return (lambda s: None), False


def _short(text: str, limit: int = 160) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _strict(d: Mapping[str, Any]) -> Any:
    """A dict in the file format, read back by the files' strict reader (no NaN, no
    infinity, no duplicate keys, bounded depth; a float is its exact double, as in a file)."""
    import json

    from .files import loads_strict

    try:
        text = json.dumps(d, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise BadInput(f"not a JSON object: {exc}") from None
    return loads_strict(text)


def _as_problem(problem: Problem | PathLike | Mapping[str, Any]) -> tuple[Problem, Path | None]:
    """A Problem, from itself, a file path, or a dict in the file format (schema-checked)."""
    from .problem import Problem

    if isinstance(problem, Problem):
        return problem, None
    if isinstance(problem, (str, os.PathLike)):
        from .files import load_problem

        return load_problem(problem), Path(problem)
    if isinstance(problem, Mapping):
        from .files import problem_from_dict

        return problem_from_dict(_strict(problem)), None
    raise BadInput(f"expected a Problem, a problem file path or a dict, got "
                   f"{type(problem).__name__}")


def _as_policy(policy: Policy | PathLike | Mapping[str, Any]) -> tuple[Policy, Path | None]:
    """A Policy, from itself, a file path, or a dict in the file format (a problem path in
    it is relative to the current directory)."""
    from .basis import Policy

    if isinstance(policy, Policy):
        return policy, None
    if isinstance(policy, (str, os.PathLike)):
        from .files import load_policy

        return load_policy(policy), Path(policy)
    if isinstance(policy, Mapping):
        from .files import policy_from_dict

        return policy_from_dict(_strict(policy), None, Path.cwd()), None
    raise BadInput(f"expected a Policy, a policy file path or a dict, got "
                   f"{type(policy).__name__}")


def _callable_module(module_name: str, function: str) -> None:
    """Make the module ``module_name`` callable as ``function`` of this module: the package
    attribute ``fpl_verify.simulate`` is the module of that name (``from fpl_verify import
    simulate as sim`` keeps working) and ``fpl_verify.simulate(policy, x0)`` is
    :func:`simulate`."""
    import types

    target = globals()[function]

    class CallableModule(types.ModuleType):
        def __call__(self, *args: Any, **kwargs: Any) -> Any:
            return target(*args, **kwargs)

    CallableModule.__call__.__doc__ = target.__doc__
    sys.modules[module_name].__class__ = CallableModule


# --- files ---------------------------------------------------------------------------------


def load(path: PathLike) -> Problem | Policy | Certificate | ReachCertificateFile:
    """A problem, policy, certificate or reach-certificate file, by its ``format`` field
    (schema-checked; a certificate's policy is loaded and its hashes checked).

    >>> import fpl_verify as fpl
    >>> fpl.load("examples/duffing.json")
    Problem('duffing', states=(x1, x2), inputs=(u,))
    """
    from .files import load_any

    kind, obj = load_any(path)
    if kind == "certificate":
        from .certificate import load_certificate

        return load_certificate(path)
    if kind == "reach certificate":
        from .verifier import load_reach_certificate

        return load_reach_certificate(path)
    return obj  # type: ignore[return-value]


def save(obj: object, path: PathLike, *, problem_file: PathLike | None = None,
         policy_file: PathLike | None = None) -> None:
    """Write ``obj`` to ``path`` atomically: a Problem, a Policy (embedding its problem,
    or referencing ``problem_file``), a :class:`LearnResult` (its policy), a VERIFIED
    :class:`Verdict` (its certificate, bound to the policy file it was checked from, or
    to ``policy_file``), or a matplotlib Figure (110 dpi; the figure is closed).

    >>> import fpl_verify as fpl, tempfile, os
    >>> problem = fpl.load("examples/duffing.json")
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     fpl.save(problem, os.path.join(tmp, "copy.json"))
    ...     fpl.load(os.path.join(tmp, "copy.json")).name
    'duffing'
    """
    from .basis import Policy
    from .files import problem_to_dict, save_policy, write_json_atomic
    from .problem import Problem

    if isinstance(obj, LearnResult):
        if obj.policy is None:
            raise BadInput("this learning result has no policy to save")
        obj = obj.policy
    if isinstance(obj, Policy):
        save_policy(obj, path, problem_ref=problem_file)
    elif isinstance(obj, Problem):
        write_json_atomic(path, problem_to_dict(obj))
    elif isinstance(obj, Verdict):
        _save_certificate(obj, Path(path), policy_file)
    elif type(obj).__name__ == "Figure" and hasattr(obj, "savefig"):
        _save_figure(obj, path)
    else:
        raise BadInput(f"cannot save a {type(obj).__name__} (a Problem, Policy, LearnResult, "
                       "VERIFIED Verdict or matplotlib Figure)")


def _save_certificate(v: Verdict, path: Path, policy_file: PathLike | None) -> None:
    from .files import write_json_atomic

    if v.verdict != VERIFIED or v.proof is None:
        raise BadInput(f"only a VERIFIED verdict has a certificate to save (this one is "
                       f"{v.verdict})")
    source = Path(policy_file) if policy_file is not None else v.policy_file
    if source is None or v.policy is None:
        raise BadInput("a certificate refers to its policy file: save the policy first and "
                       "give policy_file=, or check the policy from its file")
    proof: Any = v.proof
    if v.method == "reach":
        from . import reach

        write_json_atomic(path, reach.certificate_dict(proof, v.policy, source, path))
        return
    if v.method == "composite":
        from .proving import composite

        write_json_atomic(path, composite.composite_dict(proof, v.policy, source, path))
        return
    bind_certificate(proof.certificate, source, path, v.policy).save(path)


def bind_certificate(cert: Certificate, policy_path: Path, cert_path: Path,
                     policy: Policy) -> Certificate:
    """The certificate with the policy's path (relative to the certificate) and hashes."""
    from .files import problem_to_dict, sha256_file, sha256_json

    rel = os.path.relpath(Path(policy_path).resolve(), Path(cert_path).resolve().parent)
    return cert.bound_to(rel, sha256_file(policy_path),
                         sha256_json(problem_to_dict(policy.problem)))


def validate(path: PathLike) -> dict[str, Any]:
    """Check a problem, policy or certificate file (schema, grammar, dimensions, sets),
    compile it, and describe it (what ``fpl-verify validate --json`` prints).

    >>> import fpl_verify as fpl
    >>> fpl.validate("examples/duffing.json")["states"]
    ['x1', 'x2']
    """
    import numpy as np

    from .files import load_any

    kind, obj = load_any(path)
    if kind == "reach certificate":
        from .verifier import load_reach_certificate

        f = load_reach_certificate(path)
        return {"file": str(path), "kind": kind, "leaves": f.leaves,
                "verdict": f.data.get("verdict")}
    if kind == "composite certificate":
        from .proving.composite import load_composite

        c = load_composite(path)
        return {"file": str(path), "kind": kind, "leaves": len(c.data["cover"]["tree"]) // 2 + 1,
                "level": c.omega.c_out}
    if kind == "certificate":
        from .certificate import load_certificate

        load_certificate(path)
        return {"file": str(path), "kind": kind}
    problem: Any = obj if kind == "problem" else obj.problem  # type: ignore[attr-defined]
    # Compile once and evaluate at the equilibrium: catches what parsing cannot.
    problem.casadi_rhs  # noqa: B018
    r = problem.rhs(np.array([problem.equilibrium_state]), np.array([problem.equilibrium_input]))
    summary: dict[str, Any] = {
        "file": str(path), "kind": kind, "name": problem.name,
        "states": [s.name for s in problem.states],
        "inputs": [s.name for s in problem.inputs],
        "equilibrium_residual": float(np.abs(r).max()),
    }
    if kind == "policy":
        summary["basis"] = obj.basis.describe()  # type: ignore[attr-defined]
        summary["parameters"] = int(obj.theta.size)  # type: ignore[attr-defined]
    return summary


# --- simulation ----------------------------------------------------------------------------


@dataclass(frozen=True, repr=False)
class Simulation:
    """One closed-loop run: the :class:`~fpl_verify.simulate.Trace` (times, states, inputs,
    when it reached G or left X), the integration step used, and a note on the step."""

    trace: Trace
    step: float
    note: str = ""
    policy: Policy | None = field(default=None, compare=False)

    @property
    def ok(self) -> bool:
        """The trace reached G within the horizon without leaving X first."""
        return self.trace.ok

    @property
    def reason(self) -> str | None:
        """Why the trace fails (None if it is ok)."""
        return self.trace.reason

    @property
    def exit_code(self) -> int:
        return EXIT_OK if self.ok else EXIT_COUNTEREXAMPLE

    def summary(self) -> str:
        if self.ok:
            return f"reached G at t = {self.trace.reached_goal_at:.4g} s"
        return f"FAILS: {self.reason}"

    def to_json(self) -> dict[str, Any]:
        x0 = [float(v) for v in self.trace.states[0]]
        return {"x0": x0, "step": self.step, "note": self.note} | self.trace.to_json()

    def __repr__(self) -> str:
        return f"Simulation({self.summary()!r}, step={self.step:.4g})"


def simulate(policy: Policy | PathLike, x0: Sequence[float], *, horizon: float | None = None,
             step: float | None = None) -> Simulation:
    """The saturated closed loop from ``x0`` (working coordinates), RK4 over the horizon
    (default the problem's T). Without ``step``: the MPC step / 4, halved while the
    outcome changes at finer steps (as the falsifier does).

    >>> import fpl_verify as fpl
    >>> run = fpl.simulate("proofs/duffing_pd.policy.json", [1.0, -1.0])
    >>> run.ok, run.trace.states.shape[1]
    (True, 2)
    """
    from .simulate import parse_state, resolve_grid
    from .simulate import simulate as run

    pol, _ = _as_policy(policy)
    x = [float(v) for v in parse_state(pol.problem, x0)]
    h, _ = resolve_grid(pol.problem, step, horizon)
    note = ""
    if step is None:
        # halve the step while this trace's outcome changes at h/2 or h/4 (a coarse RK4
        # step can step over into G, or out of it)
        first = h
        for _ in range(6):
            outs = [run(pol, x, step=h / 2**k, horizon=horizon).ok for k in range(3)]
            if outs[0] == outs[1] == outs[2]:
                break
            h /= 2
        if h != first:
            note = (f"integration step {h:.4g} s: the outcome changed when {first:.4g} s "
                    "(delta/4) was refined")
    return Simulation(run(pol, x, step=h, horizon=horizon), h, note, pol)


def sample_traces(policy: Policy | PathLike, traces: int = 12, *, seed: int = 0
                  ) -> tuple[Trace, ...]:
    """Closed-loop traces from the corners of I (up to half of them), then random states of
    I (the ``fpl-verify plot`` states).

    >>> import fpl_verify as fpl
    >>> runs = fpl.sample_traces("proofs/duffing_pd.policy.json", 4)
    >>> len(runs), all(t.ok for t in runs)
    (4, True)
    """
    import numpy as np

    from .simulate import simulate as run

    pol, _ = _as_policy(policy)
    if isinstance(traces, bool) or not isinstance(traces, int) or not 1 <= traces <= 1000:
        raise BadInput(f"traces must be between 1 and 1000, got {traces!r}")
    I = pol.problem.initial_set
    rng = np.random.default_rng(seed)
    X0 = np.vstack([I.corners()[: traces // 2], I.sample(rng, traces)])[:traces]
    return tuple(run(pol, x0) for x0 in X0)


# --- falsification -------------------------------------------------------------------------


def falsify(policy: Policy | PathLike, *, samples: int = 10**6, searches: int = 8,
            iterations: int = 1000, seed: int = 0, horizon: float | None = None,
            step: float | None = None, chunk: int | None = None,
            progress: ProgressArg = False) -> FalsificationResult:
    """Look for a trace from I that fails to reach G within T or leaves X: the corners and
    faces of I, ``samples`` random states, then ``searches`` adversarial searches sharing
    ``iterations`` Newton iterations. A found counterexample is real (``.counterexample``
    holds its x0 and trace); none found means likely correct, not a proof.

    >>> import fpl_verify as fpl
    >>> r = fpl.falsify("proofs/duffing_pd.policy.json", samples=1000, searches=1)
    >>> r.found
    False
    """
    from .falsifier import falsify as run

    pol, _ = _as_policy(policy)
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise BadInput(f"chunk must be a positive integer, got {chunk!r}")
    _, bars = _reporter(progress)
    return run(pol, samples=samples, searches=searches, iterations=iterations, seed=seed,
               step=step, horizon=horizon, progress=bars, chunk=chunk)


# --- learning ------------------------------------------------------------------------------


@dataclass(frozen=True, repr=False)
class LearnResult:
    """What the learning loop ended with.

    ``outcome`` is SUCCESS (the verifier accepted ``policy``), FAIL (no policy of the
    basis fits the demonstrations) or BUDGET; for ``method='regression'`` SUCCESS or
    FALSIFIED. ``policy`` is the last candidate (the accepted one on SUCCESS), with the
    dataset and statistics in its ``learning`` record, so that :func:`save` writes what
    ``fpl-verify learn`` writes. ``samples`` are the demonstrations, ``iterations`` the
    per-iteration statistics."""

    outcome: str
    reason: str
    policy: Policy | None
    samples: tuple[Sample, ...] = ()
    iterations: tuple[IterationStats, ...] = ()
    seconds: float = 0.0
    totals: Mapping[str, float] = field(default_factory=dict)
    method: str = "cegis"
    verifier: str = "falsifier"
    lam: float | None = None
    equilibrium_outside_goal: tuple[float, ...] | None = None
    regression: Mapping[str, Any] | None = None  # traces, pairs, rms_residual, falsifier

    @property
    def ok(self) -> bool:
        return self.outcome == "SUCCESS"

    @property
    def exit_code(self) -> int:
        if self.ok:
            return EXIT_OK
        return EXIT_COUNTEREXAMPLE if self.outcome == FALSIFIED else EXIT_INCONCLUSIVE

    def summary(self) -> str:
        """The CLI's verdict line."""
        if self.method == "regression":
            rg = self.regression or {}
            state = FALSIFIED if self.outcome == FALSIFIED else "likely correct"
            return (f"regression on {rg.get('pairs')} pairs from {rg.get('traces')} MPC traces "
                    f"(RMS residual {rg.get('rms_residual', math.nan):.3g}): {state}: "
                    f"{self.reason}")
        success = "SUCCESS" if self.verifier in ("formal", "composite") else \
            "SUCCESS: likely correct (the falsifier found no counterexample)"
        verdict = {"SUCCESS": success, "FAIL": "FAIL", "BUDGET": "STOPPED"}.get(
            self.outcome, self.outcome)
        return f"{verdict}: {self.reason}"

    def raise_for_outcome(self) -> LearnResult:
        """This result if SUCCESS, else raise LearningFailed, BudgetExhausted or Falsified
        (with ``result`` = this result)."""
        if self.ok:
            return self
        cls = {"FAIL": LearningFailed, FALSIFIED: Falsified}.get(self.outcome, BudgetExhausted)
        raise cls(self.summary(), result=self)

    def to_json(self) -> dict[str, Any]:
        """The summary ``fpl-verify learn --json`` prints (without the output path)."""
        if self.method == "regression":
            rg = dict(self.regression or {})
            return {"method": "regression", "traces": rg.get("traces"), "pairs": rg.get("pairs"),
                    "rms_residual": rg.get("rms_residual"),
                    "falsified": self.outcome == FALSIFIED, "falsifier": self.reason}
        out: dict[str, Any] = {
            "outcome": self.outcome, "reason": self.reason, "iterations": len(self.iterations),
            "demonstrations": len(self.samples), "seconds": round(self.seconds, 3),
            **{k: round(v, 3) for k, v in self.totals.items()},
        }
        if self.outcome == "SUCCESS" and self.policy is not None:
            x_e = self.equilibrium_outside_goal
            out["equilibrium_outside_goal"] = None if x_e is None else list(x_e)
        return out

    def __repr__(self) -> str:
        return (f"LearnResult({self.outcome!r}, reason={_short(self.reason)!r}, "
                f"iterations={len(self.iterations)}, demonstrations={len(self.samples)}, "
                f"seconds={self.seconds:.1f})")


def make_basis(problem: Problem, basis: str | Basis | None = None,
               terms: str | Sequence[str | sp.Expr] | None = None,
               degree: int | None = None) -> Basis:
    """The policy basis: the problem's own (``None``), ``'affine'``, ``'linear'``, a Basis,
    or the monomials up to ``degree`` (default 1) of ``terms`` (expressions over the
    states: sympy, or text in the file grammar, or one ';'-separated string).

    >>> import fpl_verify as fpl
    >>> problem = fpl.load("examples/duffing.json")
    >>> fpl.make_basis(problem, terms="x1; x1^3", degree=1).size
    3
    """
    from .basis import Basis

    if isinstance(basis, Basis):
        if terms is not None or degree is not None:
            raise BadInput("give either a Basis or terms/degree, not both")
        return basis
    if terms is not None:
        from .expr import as_expr, parse

        syms = {s.name: s for s in problem.states} | dict(problem.constants)
        items = [t for t in terms.split(";") if t.strip()] if isinstance(terms, str) else terms
        parsed = []
        for i, t in enumerate(items):
            try:
                parsed.append(parse(t, syms) if isinstance(t, str) else as_expr(t))
            except BadInput as exc:
                raise BadInput(f"terms item {i + 1} ({str(t).strip()!r}): {exc}") from None
        return Basis(problem.states, tuple(parsed), degree or 1, basis != "linear")
    if degree is not None:
        raise BadInput("degree needs terms")
    if basis == "affine":
        return Basis.affine(problem)
    if basis == "linear":
        return Basis.linear(problem)
    if basis is None:
        return Basis.default(problem)
    raise BadInput(f"basis must be 'affine', 'linear' or a Basis, got {basis!r}")


def _versions() -> dict[str, str]:
    import casadi
    import numpy
    import scipy

    return {m.__name__: str(getattr(m, "__version__", "?")) for m in (casadi, numpy, scipy)}


def learn(problem: Problem | PathLike, *, basis: str | Basis | None = None,
          terms: str | Sequence[str | sp.Expr] | None = None, degree: int | None = None,
          seed: int = 0, max_iterations: int = 200, max_seconds: float = math.inf,
          samples: int = 10**6, searches: int = 8, iterations: int = 1000,
          lam: float | None = None, verifier: str = "falsifier", backend: str = "auto",
          method: str = "cegis", traces: int = 100, checkpoint: PathLike | None = None,
          resume: bool = False, progress: ProgressArg = False) -> LearnResult:
    """Learn a policy from the problem's MPC demonstrator.

    ``method='cegis'`` (default) is the paper's counterexample-guided loop: each candidate
    is checked by the falsifier (``samples`` random states, ``searches`` adversarial
    searches) or, with ``verifier='formal'``, by the Lyapunov prover on ``backend``;
    ``max_iterations``/``max_seconds`` bound it; ``checkpoint`` (a file) saves the loop
    after every iteration and ``resume=True`` continues from it. ``method='regression'``
    is the baseline: least squares on ``traces`` MPC traces, then the falsifier. The MPC
    solves in worker processes that this call starts and stops.

    >>> import fpl_verify as fpl
    >>> r = fpl.learn("examples/duffing.json", samples=200, searches=1, max_iterations=2)
    >>> r.outcome in ("SUCCESS", "BUDGET"), r.policy is not None
    (True, True)
    """
    from . import loop
    from .demonstrator import Demonstrator

    prob, problem_file = _as_problem(problem)
    if method not in ("cegis", "regression"):
        raise BadInput(f"method must be 'cegis' or 'regression', got {method!r}")
    if verifier not in ("falsifier", "formal", "composite"):
        raise BadInput(f"verifier must be 'falsifier', 'formal' or 'composite', got {verifier!r}")
    b = make_basis(prob, basis, terms, degree)
    say, _ = _reporter(progress)
    demonstrator = Demonstrator(prob, lam=lam)
    try:
        falsifier = loop.FalsifierVerifier(samples=samples, searches=searches,
                                           iterations=iterations, progress=False)
        if method == "regression":
            return _regression(prob, b, demonstrator, falsifier, traces, seed, say)
        check_candidate: loop.Verifier = falsifier
        if verifier == "formal":
            from .verifier import FormalLoopVerifier

            check_candidate = FormalLoopVerifier(backend=backend, falsifier=falsifier)
        elif verifier == "composite":
            from .proving.composite import CompositeLoopVerifier

            check_candidate = CompositeLoopVerifier(falsifier=falsifier)
        settings = {"samples": samples, "searches": searches, "verifier": verifier,
                    "lambda": demonstrator.lam}
        say(f"learning {prob.name}: {b.describe()} basis, K = {prob.m * b.size}, "
            f"lambda = {demonstrator.lam}, verifier = {verifier}"
            + (f"; checkpoint {checkpoint}" if checkpoint is not None else ""))
        r = loop.learn(prob, b, demonstrator=demonstrator, verifier=check_candidate, seed=seed,
                       max_iterations=max_iterations, max_seconds=max_seconds,
                       checkpoint=None if checkpoint is None else Path(checkpoint),
                       resume=resume, report=say, settings=settings)
    finally:
        demonstrator.close()  # its MPC worker processes
    policy = r.policy
    if policy is not None:
        learning = {
            "outcome": r.outcome, "reason": r.reason, "lambda": demonstrator.lam,
            "verifier": verifier, "dataset": [s.__dict__ for s in r.samples],
            "iterations": [s.__dict__ for s in r.iterations], "seconds": r.seconds,
            "solvers": _versions() | {"demonstrator": str(getattr(demonstrator, "solver", "?"))},
        }
        policy = type(policy)(policy.problem, policy.basis, policy.theta,
                              dict(policy.provenance) | {"outcome": r.outcome}, learning)
    x_e = None
    if r.outcome == loop.SUCCESS and policy is not None:
        from .verifier import settles_outside_goal

        found = settles_outside_goal(policy)
        x_e = None if found is None else tuple(float(v) for v in found)
    return LearnResult(r.outcome, r.reason, policy, tuple(r.samples), tuple(r.iterations),
                       float(r.seconds), dict(r.totals()), "cegis", verifier, demonstrator.lam,
                       x_e)


def _regression(problem: Problem, basis: Basis, demonstrator: Any, falsifier: Any, traces: int,
                seed: int, say: Callable[[str], None]) -> LearnResult:
    import time

    from .regression import fit_regression

    t0 = time.perf_counter()
    fit = fit_regression(problem, basis, demonstrator, traces=traces, seed=seed, report=say)
    verdict = falsifier(fit.policy, seed=seed)
    outcome = "SUCCESS" if verdict.accepted else FALSIFIED
    return LearnResult(outcome, verdict.summary, fit.policy, seconds=time.perf_counter() - t0,
                       method="regression", lam=demonstrator.lam,
                       regression={"traces": fit.traces, "pairs": fit.pairs,
                                   "rms_residual": fit.residual})


# --- the demonstrator ----------------------------------------------------------------------


def demonstrate(problem: Problem | PathLike, x0: Sequence[float], *, lam: float | None = None,
                solver: str = "auto") -> Demonstration:
    """The MPC demonstrator at one state: ``u_star``, ``value`` (V*), ``grad`` (grad V*),
    ``vdot`` (grad V*.F(x, u*)) and U_lambda(x) = {u : A u <= b} (``A``, ``b``); ``lam``
    defaults to the problem's. Raises NoDecrease (a DemonstratorFailure) where the MPC does
    not decrease its own cost-to-go. The MPC solves in a worker process, stopped after.

    >>> import fpl_verify as fpl
    >>> d = fpl.demonstrate("examples/duffing.json", [0.5, 0.0])
    >>> d.vdot < 0, d.A.shape[1]
    (True, 1)
    """
    import numpy as np

    from .demonstrator import Demonstrator
    from .simulate import parse_state

    prob, _ = _as_problem(problem)
    x = parse_state(prob, x0)
    with Demonstrator(prob, lam=lam, solver=solver) as dem:
        return dem.query(np.asarray(x, float))


def check_demonstrator(problem: Problem | PathLike, *, samples: int = 100, seed: int = 0,
                       lam: float | None = None, solver: str = "auto",
                       lqr_samples: int = 10000, progress: ProgressArg = False
                       ) -> dict[str, Any]:
    """The demonstrator's health check (``fpl-verify demonstrate --check``): the closed-loop
    MPC from the corners of I and ``samples`` random states must reach G within T with V*
    strictly decreasing, beside an LQR with the same weights (from ``lqr_samples`` more
    states). A JSON-ready report; ``report["passed"]`` is the answer.

    >>> import fpl_verify as fpl
    >>> report = fpl.check_demonstrator("examples/duffing.json", samples=0, lqr_samples=0)
    >>> report["passed"]
    True
    """
    from .health import health_check

    prob, _ = _as_problem(problem)
    _, bars = _reporter(progress)
    return health_check(prob, samples=samples, seed=seed, lam=lam, solver=solver,
                        lqr_samples=lqr_samples, progress=bars)


# --- checking ------------------------------------------------------------------------------


@dataclass(frozen=True, repr=False)
class Verdict:
    """What ``check`` established about a policy.

    ``verdict``: VERIFIED (every trace from I reaches G within T and never leaves X: a
    proof), FALSIFIED (a real counterexample, in ``counterexample``), LIKELY CORRECT (the
    falsifier found nothing, the prover did not succeed) or UNKNOWN (the prover did not
    succeed and the falsifier did not run); ``reason`` says why. ``proof`` is the prover's
    result (its ``certificate`` for the Lyapunov method, the cover for the reach method),
    ``falsification`` the falsifier's, ``confirmation`` the simulation that re-checked a
    VERIFIED."""

    verdict: str
    reason: str
    method: str = "lyapunov"
    falsification: FalsificationResult | None = None
    proof: VerificationResult | ReachResult | None = None
    confirmation: CrossCheck | None = None
    policy: Policy | None = field(default=None, compare=False)
    policy_file: Path | None = None
    certificate_file: str | None = None
    line: str = ""  # the line the CLI prints

    @property
    def verified(self) -> bool:
        return self.verdict == VERIFIED

    @property
    def exit_code(self) -> int:
        return {VERIFIED: EXIT_OK, FALSIFIED: EXIT_COUNTEREXAMPLE, LIKELY_CORRECT:
                EXIT_INCONCLUSIVE, UNKNOWN: EXIT_INCONCLUSIVE}.get(self.verdict, EXIT_SOLVER_ERROR)

    @property
    def counterexample(self) -> Counterexample | None:
        """The falsifier's real counterexample (x0, trace, reason), if any."""
        return None if self.falsification is None else self.falsification.counterexample

    @property
    def certificate(self) -> Certificate | None:
        """The Lyapunov certificate of a VERIFIED (or the last candidate checked)."""
        if self.method == "lyapunov" and self.proof is not None:
            return self.proof.certificate  # type: ignore[union-attr]
        return None

    def summary(self) -> str:
        return self.line or f"{self.verdict}: {self.reason}"

    def raise_for_outcome(self) -> Verdict:
        """This verdict if VERIFIED, else raise Falsified or Inconclusive (with ``result``)."""
        if self.verified:
            return self
        if self.verdict == FALSIFIED:
            raise Falsified(self.summary(), result=self)
        raise Inconclusive(self.summary(), result=self)

    def to_json(self) -> dict[str, Any]:
        """The object ``fpl-verify check --json`` prints (without the policy path)."""
        out: dict[str, Any] = {}
        if self.falsification is not None:
            out["falsifier"] = self.falsification.to_json()
        if self.verdict == FALSIFIED and self.counterexample is not None:
            out.update(verdict=FALSIFIED, x0=[float(v) for v in self.counterexample.x0],
                       reason=self.reason)
            return out
        if self.proof is not None:
            if self.method == "reach":
                r: Any = self.proof
                out["reach"] = {"verdict": r.verdict, "reason": r.reason,
                                "seconds": round(r.seconds, 3),
                                "proved_fraction": r.proved_fraction,
                                "boxes": len(r.cover.leaves) if r.cover else None,
                                "reach_time": r.reach_time}
            elif self.method == "composite":
                out["composite"] = self.proof.to_json()  # type: ignore[union-attr]
            else:
                out["formal"] = self.proof.to_json()  # type: ignore[union-attr]
        if self.confirmation is not None:
            out["confirmation"] = self.confirmation.summary()
        if self.certificate_file is not None:
            out["certificate"] = self.certificate_file
        out.update(verdict=self.verdict, reason=self.reason)
        return out

    def __repr__(self) -> str:
        return f"Verdict({self.verdict!r}, {_short(self.reason or self.summary())!r})"


def check(policy: Policy | PathLike, *, backend: str = "auto", delta: float = 1e-3,
          timeout: float = 300.0, lyapunov: str | sp.Expr | None = None, samples: int = 10**5,
          searches: int = 8, iterations: int = 1000, rounds: int = 4,
          method: str = "lyapunov", reach_seconds: float = 600.0, reach_step: float = 0.02,
          reach_boxes: int = 4096, workers: int | None = None, confirm: int = 200,
          seed: int = 0, certificate: PathLike | None = None,
          progress: ProgressArg = False, reach_engine: str = "taylor3") -> Verdict:
    """Falsify, then prove: the falsifier first (``samples`` random states and ``searches``
    adversarial searches; both 0 skip it), then ``method='lyapunov'`` (a certificate V,
    synthesised or the given ``lyapunov`` expression, every obligation proved by
    ``backend`` to width ``delta`` within ``timeout`` s per query, ``rounds`` candidates at
    most), ``method='reach'`` (validated flowpipes from a cover of I into G, integrated by
    ``reach_engine``: "taylor<p>" or "codac") or ``method='composite'`` (a region of
    attraction Omega around the equilibrium, and flowpipes from a cover of I into it;
    budget ``reach_seconds``). A VERIFIED is
    confirmed by an independent simulation from I's corners and ``confirm`` random states
    (-1 skips). With ``certificate`` (a path; the policy given as a file) a VERIFIED writes
    the certificate there.

    Raises SolverTimeout when a solver ran out of time (no verdict), InternalError when the
    simulation contradicts a VERIFIED (``.result`` holds the Verdict in both).

    >>> import fpl_verify as fpl
    >>> v = fpl.check("proofs/duffing_pd.policy.json", samples=1000, searches=1, confirm=8)
    >>> v.verdict, v.certificate.kind
    ('VERIFIED', 'quadratic')
    """
    pol, policy_file = _as_policy(policy)
    check_settings(delta=delta, timeout=timeout, rounds=rounds, reach_seconds=reach_seconds,
                   reach_step=reach_step, reach_boxes=reach_boxes, workers=workers,
                   confirm=confirm, samples=samples, searches=searches, iterations=iterations,
                   seed=seed)
    if method not in _PROVERS:
        raise BadInput(f"method must be one of {', '.join(map(repr, _PROVERS))}, got {method!r}")
    if certificate is not None and policy_file is None:
        raise BadInput("certificate= needs the policy as a file path (a certificate refers "
                       "to its policy file): save(policy, path) first")
    say, bars = _reporter(progress)
    base: dict[str, Any] = {"method": method, "policy": pol, "policy_file": policy_file}

    falsified = None
    fr = None
    if samples or searches:
        from .falsifier import falsify as run_falsifier

        say(f"falsifier: {samples} simulations, {searches} searches")
        fr = run_falsifier(pol, samples=samples, searches=searches, iterations=iterations,
                           seed=seed, progress=bars)
        falsified = fr.found
        if fr.found:
            cx = fr.counterexample
            assert cx is not None
            return Verdict(FALSIFIED, cx.reason, falsification=fr,
                           line=f"FALSIFIED: {fr.summary()}", **base)
        say(f"falsifier: {fr.summary()}")
    base["falsification"] = fr

    settings = {"backend": backend, "delta": delta, "timeout": timeout, "lyapunov": lyapunov,
                "rounds": rounds, "seed": seed, "reach_seconds": reach_seconds,
                "reach_step": reach_step, "reach_boxes": reach_boxes, "workers": workers,
                "reach_engine": reach_engine}
    outcome = _PROVERS[method](pol, settings, say)
    base["proof"] = outcome.result

    if not outcome.proved:
        if outcome.timeout:
            # A solver that ran out of time is a solver failure (exit 4), never a verdict.
            text = (f"{SOLVER_TIMEOUT}: {outcome.timeout} (the formal verifier gives no "
                    "verdict; raise --timeout or try another --backend)")
            v = Verdict(SOLVER_TIMEOUT, outcome.reason, line=text, **base)
            raise SolverTimeout(text, result=v)
        verdict = LIKELY_CORRECT if falsified is False else UNKNOWN
        text = f"{verdict}: " + ("the falsifier found no counterexample; " if falsified is False
                                 else "") + outcome.why
        return Verdict(verdict, outcome.reason, line=text, **base)

    # VERIFIED: confirm it the boring way (fpl_verify.crosscheck) before saying so
    from .crosscheck import confirm as simulate_confirm

    if confirm >= 0:
        say(f"confirming by simulation: the corners of I and {confirm} random states")
    confirmation = simulate_confirm(pol, confirm, seed=seed)
    base["confirmation"] = confirmation
    if confirmation is not None and not confirmation.ok:
        text = confirmation.summary()
        v = Verdict(CONTRADICTED, text, line="INTERNAL ERROR: the prover said VERIFIED, but an "
                    f"independent simulation contradicts it ({text}); no certificate was "
                    "written", **base)
        raise InternalError(v.line, result=v)
    if confirmation is not None:
        say(f"confirmed: {confirmation.summary()}")
    v = Verdict(VERIFIED, outcome.reason, line=outcome.line(), **base)
    if certificate is not None:
        _save_certificate(v, Path(certificate), None)
        say(f"certificate written to {certificate}")
        v = replace(v, certificate_file=str(certificate))
    return v


@dataclass(frozen=True)
class _ProofOutcome:
    """What one proof method of :func:`check` established (before the confirmation)."""

    result: Any  # the method's own result (VerificationResult, ReachResult)
    proved: bool
    reason: str  # the Verdict's reason
    line: Callable[[], str] = str  # the CLI's VERIFIED line (said after the confirmation)
    why: str = ""  # the method's own verdict and reason, when not proved
    timeout: str = ""  # "obligation: reason" of a query that ran out of time


def _prove_lyapunov(policy: Policy, o: Mapping[str, Any], say: Callable[[str], None]
                    ) -> _ProofOutcome:
    """A certificate V proved by a backend (fpl_verify.verifier.verify)."""
    from . import verifier as prover

    say(f"formal verifier: backend {o['backend']}, delta {o['delta']:g}")
    r = prover.verify(policy, backend=o["backend"], delta=o["delta"], timeout=o["timeout"],
                      V=o["lyapunov"], rounds=o["rounds"], seed=o["seed"], log=say)
    if r.verdict == prover.VERIFIED:
        return _ProofOutcome(r, True, r.reason, line=r.summary)
    timeouts = _timeouts(r)
    return _ProofOutcome(r, False, r.reason, why=f"formal verifier {r.verdict}: {r.reason}",
                         timeout=timeouts[0] if timeouts else "")


def _prove_reach(policy: Policy, o: Mapping[str, Any], say: Callable[[str], None]
                 ) -> _ProofOutcome:
    """Validated flowpipes from a cover of I into G (fpl_verify.reach)."""
    from . import reach

    say(f"reach: validated flowpipes from a cover of I (step {o['reach_step']:g}, budget "
        f"{o['reach_seconds']:g} s, at most {o['reach_boxes']} boxes)")
    r = reach.prove(policy, settings=reach.ReachSettings(step=o["reach_step"]),
                    max_seconds=o["reach_seconds"], max_leaves=o["reach_boxes"],
                    workers=o["workers"], progress=say, engine=o["reach_engine"])
    if r.verdict != reach.VERIFIED:
        why = f"reach {r.verdict}: {r.reason}"
        return _ProofOutcome(r, False, why, why=why)
    assert r.cover is not None
    line = (f"VERIFIED: every trace from I reaches G within T without leaving X "
            f"({reach.time_text(r.reach_time, policy.problem.horizon)}; validated "
            f"flowpipes from {len(r.cover.leaves)} boxes covering I, {r.seconds:.1f} s)")
    return _ProofOutcome(r, True, "", line=lambda: line)


def _prove_composite(policy: Policy, o: Mapping[str, Any], say: Callable[[str], None]
                     ) -> _ProofOutcome:
    """A region of attraction Omega and flowpipes from a cover of I into it
    (fpl_verify.proving.composite)."""
    from .proving import composite

    codac = o["reach_engine"] == "codac"
    r = composite.prove(policy, timeout=o["timeout"], seed=o["seed"],
                        max_seconds=o["reach_seconds"],
                        max_leaves=o["reach_boxes"] if codac else max(o["reach_boxes"], 200_000),
                        settings=composite.reach.ReachSettings(step=o["reach_step"]),
                        workers=o["workers"], engine=o["reach_engine"], progress=say)
    if r.verdict != "VERIFIED":
        return _ProofOutcome(r, False, r.reason, why=r.summary())
    return _ProofOutcome(r, True, r.reason, line=r.summary)


# check(method=...): each proof method, by name
_PROVERS: dict[str, Callable[[Policy, Mapping[str, Any], Callable[[str], None]],
                             _ProofOutcome]] = {"lyapunov": _prove_lyapunov,
                                                "reach": _prove_reach,
                                                "composite": _prove_composite}


def check_settings(*, delta: float = 1e-3, timeout: float = 300.0, rounds: int = 4,
                   reach_seconds: float = 600.0, reach_step: float = 0.02,
                   reach_boxes: int = 4096, workers: int | None = None, confirm: int = 200,
                   samples: int = 0, searches: int = 0, iterations: int = 0, seed: int = 0,
                   spell: Callable[[str], str] = lambda name: name) -> None:
    """BadInput unless the settings of :func:`check` are in range; ``spell`` names a
    setting in the message (the CLI: ``--reach-seconds``)."""
    for name, value in (("delta", delta), ("timeout", timeout),
                        ("reach_seconds", reach_seconds), ("reach_step", reach_step)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                not (value > 0 and math.isfinite(value)):
            raise BadInput(f"{spell(name)} must be a positive number, got {value}")
    for name, count in (("rounds", rounds), ("reach_boxes", reach_boxes), ("confirm", confirm),
                        ("samples", samples), ("searches", searches),
                        ("iterations", iterations), ("seed", seed)):
        if isinstance(count, bool) or not isinstance(count, int):
            raise BadInput(f"{spell(name)} must be a whole number, got {count!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)):
        raise BadInput(f"{spell('workers')} must be a whole number, got {workers!r}")
    if rounds < 1:
        raise BadInput(f"{spell('rounds')} must be at least 1")
    if not (0 < reach_step <= 10 and math.isfinite(reach_step)):
        raise BadInput(f"{spell('reach_step')} must be in (0, 10], got {reach_step}")
    if reach_boxes < 1 or (workers is not None and workers < 1):
        raise BadInput(f"{spell('reach_boxes')} and {spell('workers')} must be at least 1")
    if confirm < -1:
        raise BadInput(f"{spell('confirm')} must be -1 (skip) or a number of random states")
    if samples < 0 or searches < 0 or iterations < 0 or seed < 0:
        raise BadInput(f"{spell('samples')}, {spell('searches')}, {spell('iterations')} and "
                       f"{spell('seed')} must be non-negative")


def _timeouts(result: Any) -> list[str]:
    """'obligation: reason' for every obligation a backend left unanswered for lack of time."""
    out = []
    for attempt in result.attempts:
        cert = attempt.certificate
        for ob in (cert.results if cert is not None else ()):
            if ob.status == "unknown" and "timeout" in ob.reason:
                out.append(f"{ob.name}: {ob.reason}")
    return out


def recheck_each(targets: PathLike | Sequence[PathLike], *, backend: str | None = None,
                 timeout: float | None = None, confirm: int = 64) -> Iterator[RecheckResult]:
    """Re-prove every certificate file among ``targets`` (files or directories) from the
    files alone, one result at a time (see :func:`recheck`).

    >>> import fpl_verify as fpl
    >>> for r in fpl.recheck_each(["proofs/duffing_pd.cert.json"], confirm=-1):
    ...     print(r.verdict)
    VERIFIED
    """
    from . import verifier as prover

    if confirm < -1:
        raise BadInput("confirm must be -1 (skip) or a number of random states")
    items = [targets] if isinstance(targets, (str, os.PathLike)) else list(targets)
    files = prover.certificate_files(items)
    if not files:
        raise BadInput("no certificate files found in " + ", ".join(map(str, items)))
    for f in files:
        r = prover.recheck(f, backend=backend, timeout=timeout)
        if r.verdict == VERIFIED and confirm >= 0:
            r = _confirmed(r, f, confirm, replace)
        yield r


def recheck(targets: PathLike | Sequence[PathLike], *, backend: str | None = None,
            timeout: float | None = None, confirm: int = 64) -> tuple[RecheckResult, ...]:
    """Re-prove certificate files (no synthesis), with the backend, delta and timeout each
    records unless given; each VERIFIED is confirmed by an independent simulation from the
    corners of I and ``confirm`` random states (-1 skips; a contradiction is CONTRADICTED).
    A changed policy or problem file is REFUSED. The worst ``exit_code`` is the CLI's.

    >>> import fpl_verify as fpl
    >>> [r.verdict for r in fpl.recheck("proofs/duffing_pd.cert.json", confirm=4)]
    ['VERIFIED']
    """
    return tuple(recheck_each(targets, backend=backend, timeout=timeout, confirm=confirm))


def _confirmed(r: Any, path: Path, states: int, replace: Callable[..., Any]) -> Any:
    """The recheck result, with the simulation's confirmation (or contradiction) added."""
    import time

    from . import verifier as prover
    from .crosscheck import crosscheck

    t0 = time.perf_counter()
    result = crosscheck(prover.certified_policy(path), random_states=states)
    seconds = r.seconds + time.perf_counter() - t0
    if result.ok:
        return replace(r, seconds=seconds, reason=f"{r.reason}; confirmed by simulation: "
                       f"{result.traces} traces" if r.reason else
                       f"confirmed by simulation: {result.traces} traces")
    return replace(r, verdict=CONTRADICTED, seconds=seconds,
                   reason="the proof re-checks, but an independent simulation contradicts it "
                          f"({result.summary()}): a bug in fpl-verify")


# --- plots ---------------------------------------------------------------------------------


def _pyplot() -> Any:
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules and not os.environ.get("MPLBACKEND"):
        matplotlib.use("Agg")  # no display needed; a notebook has chosen its backend already
    import matplotlib.pyplot as plt

    return plt


def _save_figure(fig: Any, path: PathLike) -> None:
    """Lay out, write (110 dpi) and close a matplotlib figure; an unwritable path is bad
    input (exit 3) with the reason."""
    plt = _pyplot()
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except (OSError, ValueError) as exc:
        raise BadInput(f"cannot write the plot {str(path)!r}: {exc}") from None
    finally:
        plt.close(fig)


def plot_trace(run: Simulation | Trace, problem: Problem | None = None) -> Figure:
    """The states (with G when it is the same interval in every state) and the saturated
    inputs of one trace over time; ``problem`` is needed for a bare Trace.

    >>> import fpl_verify as fpl
    >>> fig = fpl.plot_trace(fpl.simulate("proofs/duffing_pd.policy.json", [1.0, 1.0]))
    >>> len(fig.axes)
    2
    """
    if isinstance(run, Simulation):
        trace = run.trace
        problem = problem or (run.policy.problem if run.policy is not None else None)
    else:
        trace = run
    if problem is None:
        raise BadInput("plot_trace of a bare Trace needs the problem")
    plt = _pyplot()
    fig, (ax_x, ax_u) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    # legends with explicit labels: matplotlib leaves out a label starting with _ (a state
    # may be named _lambda0)
    handles = [ax_x.plot(trace.times, trace.states[:, i])[0] for i in range(problem.n)]
    labels = [s.name for s in problem.states]
    G = problem.goal_set
    if all(lo == G.lo[0] for lo in G.lo) and all(hi == G.hi[0] for hi in G.hi):
        handles.append(ax_x.axhspan(G.lo[0], G.hi[0], color="tab:green", alpha=0.2))
        labels.append("G")
    if trace.reached_goal_at is not None:
        ax_x.axvline(trace.reached_goal_at, color="tab:green", ls="--", lw=1)
    ax_x.set_ylabel("state")
    ax_x.legend(handles, labels, loc="best", fontsize=8)
    verdict = "reaches G" if trace.ok else f"fails: {trace.reason}"
    ax_x.set_title(f"{problem.name}: {verdict}", fontsize=10)
    handles = [ax_u.plot(trace.times, trace.inputs[:, i])[0] for i in range(problem.m)]
    ax_u.set_ylabel("saturated input")
    ax_u.set_xlabel("t [s]")
    ax_u.legend(handles, [s.name for s in problem.inputs], loc="best", fontsize=8)
    return fig


def plot_traces(policy: Policy | PathLike, traces: int | Sequence[Trace] = 12, *,
                seed: int = 0, dims: Sequence[str] | str | None = None) -> Figure:
    """Closed-loop traces (``traces`` of them from :func:`sample_traces`, or the given ones)
    in the phase plane of two states (``dims``, default the first two) with I and G, their
    distance to G over time, and, for a learned policy, the learning progress (the volume
    of the parameter ellipsoid and the Chebyshev radius per iteration).

    >>> import fpl_verify as fpl
    >>> fig = fpl.plot_traces("proofs/duffing_pd.policy.json", 4)
    >>> fig.axes[0].get_title()
    'duffing: 4 traces, 0 fail'
    """
    import numpy as np

    pol, _ = _as_policy(policy)
    problem = pol.problem
    names = [s.name for s in problem.states]
    if problem.n < 2:
        raise BadInput("the phase plot needs at least two states")
    picked = (0, 1)
    if dims is not None:
        want = [d.strip() for d in (dims.split(",") if isinstance(dims, str) else dims)]
        if len(want) != 2 or any(d not in names for d in want):
            raise BadInput(f"dims needs two of the states {names}, got {dims!r}")
        picked = (names.index(want[0]), names.index(want[1]))
    runs = sample_traces(pol, traces, seed=seed) if isinstance(traces, int) else tuple(traces)
    plt = _pyplot()
    learning = pol.learning or {}
    iters = learning.get("iterations", [])
    panels = 3 if iters else 2
    fig, axes = plt.subplots(1, panels, figsize=(5 * panels, 4.2))
    ax_phase, ax_time = axes[0], axes[1]
    i, j = picked
    for box, color, label in ((problem.initial_set, "tab:blue", "I"),
                              (problem.goal_set, "tab:green", "G")):
        ax_phase.add_patch(plt.Rectangle((box.lo[i], box.lo[j]), box.width[i], box.width[j],
                                         fill=False, ec=color, lw=2, label=label))
    failed = 0
    half = problem.goal_set.width / 2
    for tr in runs:
        color = "tab:gray" if tr.ok else "tab:red"
        failed += not tr.ok
        ax_phase.plot(tr.states[:, i], tr.states[:, j], color=color, lw=0.8)
        ax_phase.plot(tr.states[0, i], tr.states[0, j], "o", color=color, ms=3)
        # distance to G in the box norm, scaled by G's half widths
        dist = np.max(np.abs(tr.states - problem.goal_set.center) / half, axis=1)
        ax_time.semilogy(tr.times, np.maximum(dist, 1e-3), color=color, lw=0.8)
    ax_phase.set_xlabel(names[i])
    ax_phase.set_ylabel(names[j])
    ax_phase.legend(loc="best")
    ax_phase.set_title(f"{problem.name}: {len(runs)} traces, {failed} fail")
    ax_time.axhline(1.0, color="tab:green", ls="--", lw=1)
    ax_time.set_xlabel("t [s]")
    ax_time.set_ylabel("distance to G (1 = on its boundary)")
    if iters:
        ax = axes[2]
        iters = [s for s in iters if s.get("log_volume") is not None]
        idx = [s["index"] for s in iters]
        ax.plot(idx, [s["log_volume"] for s in iters], "o-", label="log vol MVE(Theta_i)")
        ax.set_xlabel("iteration")
        ax.set_ylabel("log volume")
        ax2 = ax.twinx()
        ax2.semilogy(idx, [max(s["radius"], 1e-12) for s in iters], "s--", color="tab:orange",
                     label="Chebyshev radius")
        ax2.set_ylabel("Chebyshev radius")
        ax.set_title(f"learning: {len(iters)} iterations")
    return fig


# --- code generation -----------------------------------------------------------------------


def export_c(policy: Policy | PathLike, path: PathLike, *, header: PathLike | None = None
             ) -> tuple[Path, Path]:
    """Write the policy as self-contained C99, ``void policy(const double x[n], double
    u[m])`` (parameters printed to round-trip exactly, saturation included), and its header
    (default: ``path`` with ``.h``); returns both paths.

    >>> import fpl_verify as fpl, tempfile, os
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     c, h = fpl.export_c("proofs/duffing_pd.policy.json", os.path.join(tmp, "p.c"))
    ...     h.name, "void policy" in c.read_text()
    ('p.h', True)
    """
    from .export_c import NotPrintable, c_source, header_source

    pol, policy_file = _as_policy(policy)
    out = Path(path)
    hdr_path = Path(header) if header is not None else out.with_suffix(".h")
    if hdr_path == out:
        raise BadInput(f"the header would overwrite the C file {out}: give -o FILE.c")
    try:
        src = c_source(pol, source_note=policy_file.name if policy_file else "")
        hdr = header_source(pol)
    except NotPrintable as exc:
        where = f"{policy_file}: " if policy_file else ""
        raise BadInput(f"{where}the basis cannot be written as C: {exc}") from None
    try:
        out.write_text(src)
        hdr_path.write_text(hdr)
    except OSError as exc:
        raise BadInput(f"cannot write {exc.filename}: {exc.strerror}") from None
    return out, hdr_path


def export_smt2(policy: Policy | PathLike | None, out_dir: PathLike, *,
                certificate: PathLike | None = None, lyapunov: str | sp.Expr | None = None,
                logic: str | None = None, seed: int = 0) -> dict[str, Any]:
    """Write each obligation query of a certificate as an SMT-LIB2 file (every one must be
    unsat; for z3, cvc5, the dreal command line) and ``index.json``; returns the index.
    The certificate is the file ``certificate`` (its policy loaded from it when ``policy``
    is None), else a candidate synthesised by sampling (no solver), or ``lyapunov``.
    Raises Inconclusive when there is no candidate; queries with a constant beyond the
    double range are listed in the index as refused (``index["refused"]``).

    >>> import fpl_verify as fpl, tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     index = fpl.export_smt2(None, tmp, certificate="proofs/duffing_pd.cert.json")
    >>> len([q for q in index["queries"] if "file" in q]) > 0, index["refused"]
    (True, [])
    """
    from .certificate import load_certificate, policy_obligations
    from .expr import to_text
    from .files import sha256_file, write_json_atomic
    from .solvers.base import OutOfDoubleRange
    from .solvers.smtlib import to_smt2
    from .verifier import load_bound, synthesize_candidate

    cert: Any
    if certificate is not None and policy is None:
        cert, pol = load_bound(certificate)
        policy_file: Path | None = None
    elif policy is None:
        raise BadInput("give a policy and/or a certificate file")
    else:
        pol, policy_file = _as_policy(policy)
        if certificate is not None:
            cert = load_certificate(certificate)
            if policy_file is not None and cert.policy_sha256 and \
                    cert.policy_sha256 != sha256_file(policy_file):
                raise BadInput(f"the certificate {certificate} is not for this policy file "
                               "(its sha256 differs): the proof must be regenerated")
        else:
            cert = synthesize_candidate(pol, V=lyapunov, seed=seed)
            if isinstance(cert, str):
                raise Inconclusive(f"no certificate candidate to export: {cert}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    index: dict[str, Any] = {
        "format": "fpl-verify/smt2-index/1", "V": to_text(cert.V), "c_in": cert.c_in,
        "c_out": cert.c_out, "eps": cert.eps,
        "box": {"lo": list(cert.box.lo), "hi": list(cert.box.hi)}, "queries": []}
    k = 0
    refused: list[str] = []
    for ob in policy_obligations(cert, pol):
        if ob.for_shell:  # the exported decrease queries are in state coordinates
            continue
        entry: dict[str, Any] = {"kind": ob.kind, "name": ob.name}
        if ob.query is None:
            entry.update(decided=ob.decided, note=ob.note)
        else:
            try:
                text = to_smt2(ob.query, logic=logic)
            except OutOfDoubleRange as exc:
                entry["refused"] = str(exc)
                refused.append(ob.name)
                index["queries"].append(entry)
                continue
            k += 1
            fname = f"{k:03d}_{_smt2_name(ob.name)[:100]}.smt2"
            header = (f"; fpl-verify obligation {ob.name} ({ob.kind}): must be unsat\n"
                      f"; policy {policy if policy_file is not None else cert.policy_path}\n")
            (out / fname).write_text(header + text)
            entry["file"] = fname
        index["queries"].append(entry)
    write_json_atomic(out / "index.json", index)
    return index | {"refused": refused}


def _smt2_name(name: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "query"


# --- the car on a physics engine -----------------------------------------------------------


def drive(policy: Policy | PathLike, *, road: str = "straight", radius: float = 100.0,
          runs: int = 10, seed: int = 0, duration: float = 15.0, period: float = 0.05,
          gps_noise: float = 0.05, friction: float = 1.0) -> DriveResult:
    """Drive a car policy (the bicycle model's states [y, v, a, b]) on a multibody car in
    PyBullet (the ``sim`` extra) along a straight or curved road (``radius`` metres,
    turning left) from ``runs`` random states of I, with noisy sensors (``gps_noise``
    metres), beside the bicycle model from the same states. ``.ok``: every run enters the
    goal band and stays; ``.summary`` is what ``fpl-verify drive --json`` prints. (The
    example is not run by the test suite: PyBullet is an optional extra.)

    >>> import fpl_verify as fpl
    >>> r = fpl.drive("examples/car.policy.json", runs=1, duration=2.0)  # doctest: +SKIP
    >>> r.summary["runs"]  # doctest: +SKIP
    1
    """
    from .drive import drive as run

    pol, _ = _as_policy(policy)
    return run(pol, road=road, radius=radius, runs=runs, seed=seed, duration=duration,
               period=period, gps_noise=gps_noise, friction=friction)


def plot_drive(result: DriveResult) -> Figure:
    """A Figure of :func:`drive`'s runs: the lateral deviation over time (car and bicycle
    model) and the top view of the paths on the road.

    >>> import fpl_verify as fpl
    >>> fig = fpl.plot_drive(fpl.drive("examples/car.policy.json", runs=1))  # doctest: +SKIP
    """
    from .drive import drive_figure

    fig: Figure = drive_figure(result)
    return fig
