"""fpl-verify: formal policy learning from MPC demonstrations, with proofs.

From Python (see :mod:`fpl_verify.api`; each CLI command is one of these calls)::

    import fpl_verify as fpl
    problem = fpl.load("examples/duffing.json")   # or fpl.Problem(...) in sympy
    result = fpl.learn(problem)                   # LearnResult
    verdict = fpl.check(result.policy)            # Verdict: VERIFIED, FALSIFIED, ...

The components follow the paper (Ravanbakhsh, Sankaranarayanan, Seshia,
"Formal Policy Learning from Demonstrations for Reachability Properties"):

* :mod:`fpl_verify.api`           the public functions and their results
* :mod:`fpl_verify.errors`        the exceptions, each with the CLI's exit code
* :mod:`fpl_verify.problem`       the symbolic plant, sets and MPC settings
* :mod:`fpl_verify.basis`         linear-in-parameters policies
* :mod:`fpl_verify.files`         strict, schema-checked problem and policy files
* :mod:`fpl_verify.falsifier`     random and adversarial simulation (eq. opt-falsifier)
* :mod:`fpl_verify.demonstrator`  the casadi MPC, grad V* and U_lambda (eq. U-extraction)
* :mod:`fpl_verify.learner`       MVE centre of the parameter polytope (Theorem 2)
* :mod:`fpl_verify.loop`          the counterexample-guided iteration
* :mod:`fpl_verify.verifier`      Lyapunov certificates, proven by :mod:`fpl_verify.solvers`
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# The public names, loaded on first use (``import fpl_verify`` and the CLI stay light).
__all__ = [
    # fpl_verify.api
    "LearnResult", "Simulation", "Verdict", "check", "export_c", "falsify", "learn", "load",
    "make_basis", "plot_trace", "plot_traces", "recheck", "recheck_each", "sample_traces",
    "save", "simulate", "validate", "demonstrate", "check_demonstrator", "export_smt2",
    "drive", "plot_drive",
    # fpl_verify.problem, fpl_verify.basis
    "Box", "CoordinateChange", "LearningSettings", "MPCSettings", "Problem", "Basis", "Policy",
    # fpl_verify.errors
    "BadInput", "BudgetExhausted", "DemonstratorFailure", "Falsified", "FplError",
    "Inconclusive", "InternalError", "Interrupted", "LearningFailed", "SolverFailure",
    "SolverTimeout",
]
_MODEL = {"Box": "problem", "CoordinateChange": "problem", "LearningSettings": "problem",
          "MPCSettings": "problem", "Problem": "problem", "Basis": "basis", "Policy": "basis"}
_ERRORS = __all__[__all__.index("BadInput"):]

if TYPE_CHECKING:
    from .api import (
        LearnResult,
        Simulation,
        Verdict,
        check,
        check_demonstrator,
        demonstrate,
        drive,
        export_c,
        export_smt2,
        falsify,
        learn,
        load,
        make_basis,
        plot_drive,
        plot_trace,
        plot_traces,
        recheck,
        recheck_each,
        sample_traces,
        save,
        simulate,
        validate,
    )
    from .basis import Basis, Policy
    from .errors import (
        BadInput,
        BudgetExhausted,
        DemonstratorFailure,
        Falsified,
        FplError,
        Inconclusive,
        InternalError,
        Interrupted,
        LearningFailed,
        SolverFailure,
        SolverTimeout,
    )
    from .problem import Box, CoordinateChange, LearningSettings, MPCSettings, Problem


def __getattr__(name: str) -> Any:
    if name not in __all__:
        raise AttributeError(f"module 'fpl_verify' has no attribute {name!r}")
    import importlib

    if name in ("simulate", "export_c"):  # modules of those names, callable as the functions
        return importlib.import_module(f".{name}", __name__)
    module = _MODEL.get(name) or ("errors" if name in _ERRORS else "api")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
