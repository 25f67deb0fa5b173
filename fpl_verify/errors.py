"""Errors and the exit codes of the whole CLI.

Every error the toolkit raises on purpose is an :class:`FplError`; the CLI turns
it into one line on stderr and its ``exit_code``, never a traceback. From Python,
catch the class you care about; library code never raises ``SystemExit``::

    FplError                      any of the below
    |-- BadInput           (3)    a malformed, hostile or inconsistent file or argument
    |-- SolverFailure      (4)    a solver failed or crashed
    |   |-- DemonstratorFailure   the MPC could not be solved at a state
    |   `-- SolverTimeout         a solver ran out of time: no verdict
    |-- InternalError      (4)    a bug in fpl-verify (e.g. a VERIFIED that simulation contradicts)
    |-- Inconclusive       (2)    no answer either way
    |   |-- LearningFailed        no policy of the basis fits the demonstrations (FAIL)
    |   `-- BudgetExhausted       the iteration or time budget ran out
    |-- Falsified          (1)    a real counterexample
    `-- Interrupted      (130)    Ctrl-C

>>> from fpl_verify.errors import BadInput, FplError
>>> try:
...     raise BadInput("must be positive", file="p.json", path="$.horizon")
... except FplError as exc:
...     print(exc, exc.exit_code)
p.json: $.horizon: must be positive 3
"""

from __future__ import annotations

# Exit codes, documented in the README.
EXIT_OK = 0  # ok / VERIFIED / no counterexample where that is the question
EXIT_COUNTEREXAMPLE = 1  # a real counterexample (FALSIFIED)
EXIT_INCONCLUSIVE = 2  # LIKELY CORRECT, UNKNOWN, FAIL (no candidate), budget exhausted
EXIT_BAD_INPUT = 3  # a malformed, hostile or inconsistent file or argument
EXIT_SOLVER_ERROR = 4  # a solver failed, timed out or crashed; an internal error


class FplError(Exception):
    """Base class of the toolkit's own errors."""

    exit_code = EXIT_SOLVER_ERROR


class BadInput(FplError):
    """Input that the toolkit refuses: names the file, the JSON path and the problem."""

    exit_code = EXIT_BAD_INPUT

    def __init__(self, message: str, *, file: str | None = None, path: str | None = None):
        self.file = file
        self.path = path
        self.problem = message
        super().__init__(self._format())

    def _format(self) -> str:
        where = []
        if self.file:
            where.append(str(self.file))
        if self.path:
            where.append(self.path)
        prefix = ": ".join(where)
        return f"{prefix}: {self.problem}" if prefix else self.problem

    def located(self, *, file: str | None = None, path_prefix: str | None = None) -> BadInput:
        """The same error with a file and/or a JSON path prefix filled in."""
        path = self.path
        if path_prefix:
            path = path_prefix + (path[1:] if path and path.startswith("$") else (path or ""))
        return BadInput(self.problem, file=file or self.file, path=path)


class SolverFailure(FplError):
    """A numerical or decision procedure did not give a usable answer."""

    exit_code = EXIT_SOLVER_ERROR


class DemonstratorFailure(SolverFailure):
    """The MPC could not be solved at a state, or its cost-to-go does not decrease there."""

    def __init__(self, message: str, state: object = None, status: str | None = None):
        self.state = state
        self.status = status
        super().__init__(message)


class SolverTimeout(SolverFailure):
    """A solver ran out of time: the toolkit gives no verdict. ``result`` is what was
    established before (for ``check``: a :class:`fpl_verify.api.Verdict`), or None."""

    def __init__(self, message: str, result: object = None):
        self.result = result
        super().__init__(message)


class InternalError(FplError):
    """A bug in fpl-verify, caught by a cross-check (say a VERIFIED that an independent
    simulation contradicts). ``result`` is the contradicted result, or None."""

    exit_code = EXIT_SOLVER_ERROR

    def __init__(self, message: str, result: object = None):
        self.result = result
        super().__init__(message)


class Inconclusive(FplError):
    """Neither proof nor counterexample (LIKELY CORRECT, UNKNOWN, FAIL, budget)."""

    exit_code = EXIT_INCONCLUSIVE

    def __init__(self, message: str, result: object = None):
        self.result = result
        super().__init__(message)


class LearningFailed(Inconclusive):
    """The learning loop ended with FAIL: no policy of the basis fits the demonstrations."""


class BudgetExhausted(Inconclusive):
    """An iteration, time or counterexample budget ran out before an answer."""


class Falsified(FplError):
    """A real counterexample: some trace from I fails (``result`` holds it)."""

    exit_code = EXIT_COUNTEREXAMPLE

    def __init__(self, message: str, result: object = None):
        self.result = result
        super().__init__(message)


class Interrupted(FplError):
    """The user pressed Ctrl-C; finished work was kept."""

    exit_code = 130
