"""Definedness: every expression a proof rests on is defined on the whole set it speaks of.

Interval and SMT backends do not see points where an expression is undefined: codac and
dReal drop them (``sqrt([-1, 1]) = [0, 1]``, ``log`` and fractional powers alike), cvc5
encodes ``sqrt(g)``, ``log(g)`` and ``g^(p/q)`` by defining equations that have no
solution where g is out of range, and SMT-LIB's ``x/0`` is an unspecified total value.
That is right for a query's own constraints and wrong for what the proof rests on: with
``V = quadratic + sqrt(x1*x2 - 5)`` every obligation of a certificate came back unsat on a
box where V is mostly undefined, and any policy was VERIFIED.

So each partial subterm becomes an obligation of its own that must be unsat (DESIGN.md
section 3b), over the box B of the certificate (connected, closed, bounded):

* ``log(g)``: no x with ``g(x) <= 0``;
* ``g^r``, r not an integer (``sqrt`` is ``g^(1/2)``): no x with ``g(x) < 0``, and no x
  with ``g(x) <= 0`` when r < 0;
* ``g^k``, k a negative integer (a division by g): g must not vanish. g is continuous on
  B once its own partial subterms are proven defined there (every operation of the
  grammar is continuous where defined), and B is connected, so g keeps one sign: the
  sign of g at B's centre s, and no x with ``s g(x) <= 0``. (Under the constraints of a
  query, whose set need not be connected, ``g(x) = 0`` is asked instead; both are sound
  for interval backends: a zero of g lies in every box around it.)
* ``tan(g)``: ``cos(g)`` is a divisor, as above;
* a variable power ``g^h``: ``g > 0`` (it is ``exp(h log g)``);
* any other function (``sign``, ``Heaviside`` from differentiating abs/min/max, anything
  outside the grammar) is refused: an obligation decided UNKNOWN with the reason.

Finite: on the compact B, an expression of continuous operations that is defined
everywhere is bounded, so definedness gives finiteness. An interval evaluation that
overflows (``exp`` of a large argument) gives an enclosure such as ``[1.8e308, inf]``,
which still contains the real value and is not empty, so no box is dropped for it
(tests/test_soundness.py checks this with codac).

Order: inner conditions come before outer ones (``log(log(x))``: ``x > 0`` first, then
``log(x) > 0``), so that when a condition is asked, every partial subterm inside it is
already proven defined on the set (the verifier asks them in order and stops at the first
that is not unsat, before any other obligation: a certificate that is undefined on part
of B is refused before a backend meets its undefined points). All of them must be unsat
for VERIFIED, so the verdict does not rest on the order: every partial subterm is then
defined on all of B, and every query was evaluated faithfully. ``g > 0`` subsumes
``g != 0`` and ``g >= 0`` (one condition, where g is first needed).

Beyond B, :func:`query_conditions` checks the queries themselves: the expressions a
backend evaluates (V on a face of B, the decrease in a saturation piece, the same over
the level shell) are built from V, grad V, the dynamics and the policy by substitution
and sympy's automatic simplification. Any partial subterm of a query constraint that is
not literally one proven on B is asked again over that query's box, under the
constraints before it in the query (the set where the backend needs it defined).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import sympy as sp

from .solvers.query import Constraint, Query

TOTAL_FUNCTIONS = (sp.sin, sp.cos, sp.exp, sp.Abs, sp.tanh, sp.Min, sp.Max)

POSITIVE = ">0"  # g > 0 needed (log, negative fractional powers, variable powers)
NONNEGATIVE = ">=0"  # g >= 0 needed (fractional powers)
NONZERO = "!=0"  # g != 0 needed (division, tan's cosine)
REFUSED = "refused"  # outside the operations whose definedness is checked


@dataclass(frozen=True)
class Condition:
    """The partial subterm ``term`` is defined where ``need`` holds of ``arg``."""

    term: sp.Expr
    need: str
    arg: sp.Expr

    @property
    def key(self) -> tuple:
        return (self.need, self.arg)


def _exponent(e) -> sp.Rational | None:
    from .solvers.base import exact_exponent

    try:
        return exact_exponent(e)
    except (TypeError, ValueError):
        return None


def condition_of(x: sp.Expr) -> Condition | None:
    """The definedness condition of one node (not of its arguments), or None if the node
    is defined wherever its arguments are."""
    if isinstance(x, sp.log):
        g = x.args[0]
        return None if g.is_Number and g > 0 else Condition(x, POSITIVE, g)
    if isinstance(x, sp.tan):
        return Condition(x, NONZERO, sp.cos(x.args[0]))
    if x.is_Pow:
        base, e = x.args
        if e.is_Number:
            r = _exponent(e)
            if r is None:
                return Condition(x, REFUSED, x)
            if r.is_Integer:
                if r >= 0 or (base.is_Number and base != 0):
                    return None
                return Condition(x, NONZERO, base)
            need = NONNEGATIVE if r > 0 else POSITIVE
            if base.is_Number and (base > 0 or (base == 0 and r > 0)):
                return None
            return Condition(x, need, base)
        if base.is_Number and base > 0:  # E^h, 2^h: exp(h log 2)
            return None
        return Condition(x, POSITIVE, base)
    if x in (sp.I, sp.zoo, sp.nan, sp.oo, -sp.oo) or isinstance(x, sp.AccumBounds):
        return Condition(x, REFUSED, x)
    if not isinstance(x, _KNOWN):  # sign, Heaviside, Derivative, ...: refused
        return Condition(x, REFUSED, x)
    return None


_KNOWN = (sp.Symbol, sp.Number, sp.NumberSymbol, sp.Add, sp.Mul, *TOTAL_FUNCTIONS)


def conditions(exprs: Iterable[sp.Expr]) -> list[Condition]:
    """The conditions of every partial subterm of ``exprs``, inner before outer (post
    order), each once."""
    out: list[Condition] = []
    keys: set = set()
    done: set = set()
    for e in exprs:
        stack: list[tuple[sp.Expr, bool]] = [(e, False)]
        while stack:  # iterative post-order (deep trees)
            x, expanded = stack.pop()
            if expanded:
                node = condition_of(x)
                for c in () if node is None else _split(node):
                    if c.key not in keys:
                        keys.add(c.key)
                        out.append(c)
                continue
            if x in done:
                continue
            done.add(x)
            stack.append((x, True))
            stack.extend((a, False) for a in reversed(x.args))
    # g > 0 implies g != 0 and g >= 0: one condition, at the first place g is needed
    strong = {c.arg: c for c in out if c.need == POSITIVE}
    merged, placed = [], set()
    for c in out:
        if c.arg in strong and c.need in (POSITIVE, NONZERO, NONNEGATIVE):
            if c.arg not in placed:
                placed.add(c.arg)
                merged.append(strong[c.arg])
        else:
            merged.append(c)
    return merged


def _split(c: Condition) -> list[Condition]:
    """A divisor by its factors (``g h != 0`` iff ``g != 0`` and ``h != 0``; constant
    factors and integer powers dropped): the level shell's expanded decrease holds the
    same divisor in several multiples (``55 s z/2 + 66``, ``55 s^2 z/2 + 66 s``)."""
    if c.need != NONZERO or c.arg.is_Number:
        return [c]
    out = []
    for f in sp.Mul.make_args(sp.factor_terms(c.arg)):
        if f.is_Pow and f.exp.is_Integer and f.exp > 0:
            f = f.base
        if f.is_Add:
            f = f.as_content_primitive()[1]  # 5 s z/2 + 6 -> 5 s z + 12
        if not f.is_Number:
            out.append(Condition(c.term, NONZERO, f))
    return out or [c]


def partial_free(e: sp.Expr) -> bool:
    return not conditions([e])


# --- as queries ----------------------------------------------------------------------------


NAME_LIMIT = 200  # the certificate schema's limit on an obligation's name


def _show(e: sp.Expr, limit: int = 100) -> str:
    text = sp.sstr(e)
    if len(text) <= limit:
        return text
    # of the printed text, not srepr: srepr numbers a Dummy (the level shell's variables)
    # by its creation order, so a name would differ between check and recheck
    digest = hashlib.sha256(text.encode()).hexdigest()[:8]
    return f"{text[:limit]}... [{digest}]"


def _sign_at(g: sp.Expr, point: dict) -> int:
    """The sign of g at a point (+1, -1), 0 when zero, undefined or not real there."""
    try:
        v = g.xreplace(point).evalf(30)
    except (TypeError, ValueError, ZeroDivisionError, ArithmeticError):
        return 0
    if not (v.is_Number and v.is_real) or v.is_zero or v in (sp.nan, sp.zoo):
        return 0
    return 1 if v > 0 else -1


@dataclass(frozen=True)
class Check:
    """One definedness question: ``query`` (must be unsat), or ``refusal`` (the reason it
    cannot be asked)."""

    name: str
    query: Query | None
    refusal: str = ""


def checks(conds: Sequence[Condition], variables: Sequence[sp.Symbol], lower, upper,
           where: Sequence[Constraint] = (), place: str = "B") -> list[Check]:
    """One check per condition over the box ``[lower, upper]`` restricted by ``where``
    (a set that need not be connected); ``place`` names it in the check's name."""
    variables = tuple(variables)
    where = tuple(where)
    bounds = {v: (float(a), float(b)) for v, a, b in zip(variables, lower, upper)}
    centre = None
    out = []
    for c in conds:
        term = _show(c.term)
        if c.need == REFUSED:
            out.append(Check(f"defined on {place}: {term}", None,
                             f"{term} is outside the operations whose definedness on {place} "
                             "is checked (a certificate V must be differentiable, and every "
                             "expression within the file grammar)"))
            continue
        g = c.arg
        if g in bounds and _by_bounds(c.need, *bounds[g]):
            continue  # a variable whose bounds decide it (the level shell's s > 0)
        if c.need == POSITIVE:
            text, con = f"{_show(g)} > 0", Constraint(g, "<=")
        elif c.need == NONNEGATIVE:
            text, con = f"{_show(g)} >= 0", Constraint(g, "<")
        else:  # NONZERO: by its sign at the centre when the set is the (connected) box
            sign = 0
            if not where:
                if centre is None:
                    from .expr import exact_value

                    centre = {s: (exact_value(a) + exact_value(b)) / 2
                              for s, a, b in zip(variables, lower, upper)}
                sign = _sign_at(g, centre)
            if sign > 0:
                text, con = f"{_show(g)} > 0", Constraint(g, "<=")
            elif sign < 0:
                text, con = f"{_show(g)} < 0", Constraint(g, ">=")
            else:
                text, con = f"{_show(g)} != 0", Constraint(g, "==")
        name = f"defined on {place}: {text} (for {term})"
        if len(name) > NAME_LIMIT:  # a file keeps names to 200 characters: shorter prints
            short = f"{_show(g, 40)} {text.rsplit(' ', 2)[-2]} {text.rsplit(' ', 1)[-1]}"
            name = f"defined on {place}: {short} (for {_show(c.term, 40)})"[:NAME_LIMIT]
        out.append(Check(name, Query(variables, tuple(lower), tuple(upper), where + (con,),
                                     name)))
    return out


def _by_bounds(need: str, lo: float, hi: float) -> bool:
    """Whether a variable's bounds [lo, hi] (doubles, compared exactly) give ``need``."""
    if need == POSITIVE:
        return lo > 0
    if need == NONNEGATIVE:
        return lo >= 0
    return need == NONZERO and (lo > 0 or hi < 0)


def query_conditions(query: Query, proven: set) -> list[tuple[int, Condition]]:
    """The conditions of ``query``'s constraints whose keys are not in ``proven`` (those
    proven on a set containing the query's), each with the index of the first constraint
    it occurs in (ask it under the constraints before that one)."""
    seen = set(proven)
    out = []
    for k, con in enumerate(query.constraints):
        for c in conditions([con.expr]):
            if c.key not in seen:
                seen.add(c.key)
                out.append((k, c))
    return out


def policy_expressions(policy) -> tuple[sp.Expr, ...]:
    """What a policy's closed loop rests on: ``F(x, sat(pi(x)))``, the unsaturated
    ``pi(x)`` and the basis's monomials (a term with a zero coefficient included: the
    policy file describes it)."""
    return (tuple(policy.closed_loop()) + tuple(policy.raw_expressions())
            + tuple(policy.basis.monomials))
