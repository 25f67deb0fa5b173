"""The one query type every backend answers, and the answers.

A :class:`Query` asks: is there a point ``x`` in the box with every constraint
true? Constraints are sympy expressions compared with zero (``expr <= 0``,
``expr < 0``, ``expr >= 0``, ``expr > 0``, ``expr == 0``); ``Min``/``Max`` may
appear (saturation). A disjunction is expressed as several queries (the
verifier splits, e.g., "x not in G" into one query per face).

An :class:`Answer` is ``unsat`` (proved: no such x), ``candidate`` (a point
and/or a small box where the constraints could not be refuted; for an
interval or delta-complete backend this is delta-sat, not a proof of a real
solution), or ``unknown`` (with the reason). Only ``unsat`` from a backend
whose ``sound`` flag is true counts towards VERIFIED.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import sympy as sp

from fpl_verify.expr import as_expr

RELATIONS = ("<=", "<", ">=", ">", "==")

UNSAT = "unsat"
CANDIDATE = "candidate"
UNKNOWN = "unknown"


@dataclass(frozen=True)
class Constraint:
    """``expr <relation> 0``."""

    expr: sp.Expr
    relation: str = "<="

    def __post_init__(self):
        if self.relation not in RELATIONS:
            raise ValueError(f"relation must be one of {RELATIONS}")

    def holds(self, value: float, tol: float = 0.0) -> bool:
        """Whether the constraint is true at a value of ``expr`` (with slack ``tol``)."""
        r = self.relation
        if r == "<=":
            return value <= tol
        if r == "<":
            return value < tol
        if r == ">=":
            return value >= -tol
        if r == ">":
            return value > -tol
        return abs(value) <= tol


@dataclass(frozen=True)
class Query:
    """Exists x in prod [lo_i, hi_i] with every constraint true?"""

    variables: tuple[sp.Symbol, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    constraints: tuple[Constraint, ...]
    name: str = "query"

    def __post_init__(self):
        n = len(self.variables)
        if len(self.lower) != n or len(self.upper) != n:
            raise ValueError("one bound pair per variable")
        if any(a > b for a, b in zip(self.lower, self.upper)):
            raise ValueError("empty variable box")
        free = set().union(*(c.expr.free_symbols for c in self.constraints)) if self.constraints else set()
        extra = free - set(self.variables)
        if extra:
            raise ValueError(f"constraint uses undeclared symbols {sorted(map(str, extra))}")

    @property
    def is_polynomial(self) -> bool:
        """True if every constraint is polynomial once Min/Max/Abs are case-split."""
        allowed = (sp.Add, sp.Mul, sp.Pow, sp.Min, sp.Max, sp.Abs, sp.Symbol, sp.Number)
        for c in self.constraints:
            for node in sp.preorder_traversal(c.expr):
                if not isinstance(node, allowed):
                    return False
                if isinstance(node, sp.Pow) and not (node.exp.is_Integer and node.exp >= 0):
                    if not node.exp.is_Integer:
                        return False
        return True

    def evaluate(self, point) -> list[float]:
        """Each constraint's expression at a point, in floating point."""
        sub = {s: sp.Float(float(p)) for s, p in zip(self.variables, point)}
        # sympify: a bare-symbol constraint xreplaces to the number itself
        return [float(as_expr(c.expr.xreplace(sub)).evalf()) for c in self.constraints]

    def satisfied_at(self, point, tol: float = 0.0) -> bool:
        inside = all(a - tol <= p <= b + tol for p, a, b in zip(point, self.lower, self.upper))
        return inside and all(c.holds(v, tol) for c, v in zip(self.constraints, self.evaluate(point)))


@dataclass(frozen=True)
class Answer:
    status: str  # UNSAT, CANDIDATE or UNKNOWN
    backend: str
    seconds: float = 0.0
    point: tuple[float, ...] | None = None
    box: tuple[tuple[float, float], ...] | None = None
    reason: str = ""
    stats: Mapping = field(default_factory=dict)  # e.g. boxes explored, contractions
    # Further candidates beyond ``point``/``box`` when a backend was asked for several:
    # each a (point, box) pair.
    candidates: tuple = ()

    @property
    def unsat(self) -> bool:
        return self.status == UNSAT
