"""Verification backends behind one small interface (installed as ``fpl_verify.solvers``).

Every backend answers a :class:`Query` with an :class:`Answer` (unsat, candidate or
unknown; see :mod:`.query` and :mod:`.base`)::

    from fpl_verify.solvers import Constraint, Query, get_backend
    answer = get_backend("codac").solve(query, delta=1e-3, timeout=60)

Backends (``available_backends()`` says which load here, and why not):

========  =====================================================================
auto      the default: ivk where it accepts the query, codac where it does not (or
          where ivk fails); each answer names the backend that gave it
codac     interval branch-and-contract, outward rounded (the reference; pip only)
z3        exact nonlinear real arithmetic; polynomial queries only (Min/Max/Abs
          as if-then-else); refuses sin/cos/exp/...: a Taylor polynomial without
          a remainder bound would be unsound
cvc5      QF_NRAT: polynomial and transcendental (sin, cos, tan, exp, ...);
          unknown is a legitimate answer
dreal     dReal 4's delta-complete CheckSatisfiability where ``import dreal`` works
          (it needs libibex 2.7.4 and friends from dReal's own Ubuntu packages)
ivk       compiled interval branch-and-bound (numba; natural and mean-value forms,
          outward rounded by nextafter); one kernel for every query
========  =====================================================================

:func:`~.smtlib.to_smt2` exports any query as SMT-LIB2 for external solvers.
"""

from __future__ import annotations

import importlib

from fpl_verify.errors import BadInput, SolverFailure

from .base import Backend
from .query import CANDIDATE, UNKNOWN, UNSAT, Answer, Constraint, Query
from .smtlib import to_smt2

DEFAULT_BACKEND = "auto"
# Backends that answer the same queries by the same method (outward-rounded interval
# branch-and-bound to width delta): a certificate one of them proved is re-checked with
# the default; one proved by another (exact or delta-complete SMT) with that one.
INTERVAL_FAMILY = ("auto", "ivk", "codac")

# name -> (module, class); imported only when asked for
BACKENDS: dict[str, tuple[str, str]] = {
    "codac": ("codac_backend", "CodacBackend"),
    "z3": ("z3_backend", "Z3Backend"),
    "cvc5": ("cvc5_backend", "Cvc5Backend"),
    "dreal": ("dreal_backend", "DRealBackend"),
    "ivk": ("interval_backend", "IntervalKernelBackend"),
    "auto": ("auto_backend", "AutoBackend"),
}


def recheck_backend(recorded: str | None) -> str:
    """The backend ``recheck`` uses for a certificate that records ``recorded`` (when no
    --backend is given): the default for the interval family (both are sound; the
    default is the faster), the recorded one otherwise."""
    return DEFAULT_BACKEND if not recorded or recorded in INTERVAL_FAMILY else recorded


def backend_class(name: str) -> type[Backend]:
    """The class of a backend by name (BadInput for an unknown name)."""
    if name not in BACKENDS:
        raise BadInput(f"unknown backend {name!r}; choose one of {', '.join(BACKENDS)}")
    module, cls = BACKENDS[name]
    return getattr(importlib.import_module(f"{__name__}.{module}"), cls)


def available_backends() -> dict[str, tuple[bool, str]]:
    """Every backend with ``(True, version)`` if it loads here, else ``(False, why)``."""
    return {name: backend_class(name).available() for name in BACKENDS}


def get_backend(name: str = DEFAULT_BACKEND, **options) -> Backend:
    """A configured backend. BadInput for an unknown name, SolverFailure (naming why) for
    a backend that cannot load here."""
    cls = backend_class(name)
    ok, why = cls.available()
    if not ok:
        raise SolverFailure(f"backend {name!r} is not available: {why}")
    return cls(**options)


__all__ = [
    "Answer",
    "Backend",
    "BACKENDS",
    "CANDIDATE",
    "Constraint",
    "DEFAULT_BACKEND",
    "INTERVAL_FAMILY",
    "Query",
    "UNKNOWN",
    "UNSAT",
    "available_backends",
    "backend_class",
    "get_backend",
    "recheck_backend",
    "to_smt2",
]
