"""The default backend (``auto``): the compiled kernel ``ivk`` where it takes the query,
codac (the reference) where it does not.

For each query:

1. If ivk loads here and accepts the query (every operation on its tape, every constant
   and bound enclosed in doubles), ivk answers it. An unsat or a candidate is the
   answer (``Answer.backend`` is ``"ivk"``).
2. Otherwise -- ivk refuses the query, is not available, or its answer is unknown for a
   reason other than time (its procedure raised, its stack of open boxes filled up) --
   codac answers it with the time left of the query's budget (``Answer.backend`` is
   ``"codac"``; ``stats["fallback"]`` says why ivk did not answer). An ivk timeout leaves
   no time: unknown, as with either backend alone.

Soundness: both are sound interval procedures (an unsat is a proof), so the answer is as
sound as either. An ivk failure never becomes unsat: it is at worst passed to codac,
whose own answer is returned; with no fallback the ivk unknown is returned. When the
backend that gave the final answer crashed, the reason starts with ``"auto failed:"``
(the verifier turns that into a solver failure, exit 4, as for a crash of either
backend alone).
"""

from __future__ import annotations

import importlib.util
import math
import time
from dataclasses import replace

from fpl_verify.errors import BadInput

from .base import Backend
from .query import UNKNOWN, Answer, Query

PRIMARY, FALLBACK = "ivk", "codac"


class AutoBackend(Backend):
    """ivk where it accepts the query, codac otherwise (sound: both are).

    Options: ``ivk`` and ``codac`` (dicts of options for each backend's constructor)."""

    name = "auto"
    sound = True

    def __init__(self, *, ivk: dict | None = None, codac: dict | None = None):
        self._options = {PRIMARY: dict(ivk or {}), FALLBACK: dict(codac or {})}
        self._backends: dict[str, Backend | None] = {}
        self._why: dict[str, str] = {}

    @classmethod
    def available(cls) -> tuple[bool, str]:
        from . import backend_class

        ok, text = backend_class(PRIMARY).available()
        # codac is imported only when it answers a query (the import costs ~0.3 s);
        # here only whether it is installed
        fallback = importlib.util.find_spec("codac") is not None
        if not ok and not fallback:
            return False, f"neither ivk ({text}) nor codac (not installed) is available"
        return True, (f"auto: {text if ok else 'ivk unavailable'}; "
                      f"fallback {'codac' if fallback else 'none (codac not installed)'}")

    def _backend(self, name: str) -> Backend | None:
        """The sub-backend, built on first use (None, with the reason in _why, if it
        cannot load here)."""
        if name not in self._backends:
            from . import backend_class

            cls = backend_class(name)
            ok, why = cls.available()
            self._backends[name] = cls(**self._options[name]) if ok else None
            if not ok:
                self._why[name] = why
        return self._backends[name]

    def accepts(self, query: Query) -> str | None:
        primary = self._backend(PRIMARY)
        why = primary.accepts(query) if primary is not None else self._why[PRIMARY]
        if why is None:
            return None
        fallback = self._backend(FALLBACK)
        other = fallback.accepts(query) if fallback is not None else self._why[FALLBACK]
        return None if other is None else f"ivk: {why}; codac: {other}"

    def _solve(self, query: Query, delta: float, timeout: float) -> Answer:  # pragma: no cover
        raise NotImplementedError("AutoBackend.solve answers through its sub-backends")

    def solve(self, query: Query, *, delta: float = 1e-3, timeout: float = 60.0) -> Answer:
        if not (delta > 0 and math.isfinite(delta)):
            raise BadInput(f"delta must be a positive number, got {delta}")
        if not timeout > 0:
            raise BadInput(f"timeout must be positive, got {timeout}")
        start = time.perf_counter()
        try:
            return self._route(query, delta, timeout, start)
        except (KeyboardInterrupt, SystemExit, BadInput):
            raise
        except Exception as exc:  # the routing itself failed: never unsat
            return Answer(UNKNOWN, self.name, time.perf_counter() - start,
                          reason=f"auto failed: {type(exc).__name__}: {exc}")

    def _route(self, query: Query, delta: float, timeout: float, start: float) -> Answer:
        primary = self._backend(PRIMARY)
        refused = primary.accepts(query) if primary is not None else None
        first = None
        if primary is None:
            why = f"ivk not available: {self._why[PRIMARY]}"
        elif refused is not None:
            why = f"ivk refused: {refused}"
        else:
            first = primary.solve(query, delta=delta, timeout=timeout)
            if first.status != UNKNOWN:
                return _tagged(first, None)
            why = first.reason if first.reason.startswith("ivk") else f"ivk: {first.reason}"
        fallback = self._backend(FALLBACK)
        # the time ivk took off the budget (a refusal takes none)
        left = timeout - (time.perf_counter() - start) if first is not None else timeout
        other = (fallback.accepts(query) if fallback is not None
                 else f"not available: {self._why[FALLBACK]}")
        if other is not None or left <= 0:
            if first is not None:  # ivk's own unknown (a crash stays a crash)
                return _tagged(first, None)
            return Answer(UNKNOWN, self.name, time.perf_counter() - start,
                          reason=f"refused: {why}; codac {other}")
        return _tagged(fallback.solve(query, delta=delta, timeout=left), why)


def answered_by(backends) -> str:
    """" (ivk 26, codac 1, exact 3)": how many answers each backend gave (for a line)."""
    from collections import Counter

    counts = Counter(backends)
    return (" (" + ", ".join(f"{b} {k}" for b, k in counts.most_common()) + ")"
            if counts else "")


def _tagged(answer: Answer, fallback: str | None) -> Answer:
    """The sub-backend's answer, with why it was the fallback's (stats["fallback"]); a
    crash's reason marked ``auto failed:`` (a solver failure for the verifier)."""
    stats = dict(answer.stats)
    reason = answer.reason
    if fallback is not None:
        stats["fallback"] = fallback
    if answer.status == UNKNOWN and reason.startswith(f"{answer.backend} failed:"):
        reason = f"auto failed: {reason}" + (f" (after {fallback})" if fallback else "")
    elif answer.status == UNKNOWN and fallback:
        reason = f"{reason} (after {fallback})"
    return replace(answer, reason=reason, stats=stats)


__all__ = ["AutoBackend", "answered_by"]
