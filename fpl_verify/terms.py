"""Sympy trees folded into the algebras of casadi and numba-compiled numpy code, and
compiled into numpy functions."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import sympy as sp

from .expr import as_expr, fold


def numpy_function(args: Sequence[Sequence[sp.Symbol]], exprs):
    """``sympy.lambdify`` with numpy over the argument groups ``args`` (each a sequence of
    symbols, passed as one sequence of arrays), from our own sympy trees (never file text).

    ``dummify`` is the name boundary (see fpl_verify.expr): every argument is printed as
    a placeholder, so no user name reaches the generated code, where it could shadow
    the printer's names (``e`` is how lambdify prints exp(1); ``exp``, ``numpy``, ...).
    A symbol that is not an argument would be printed by its name: refused."""
    declared = {s for a in args for s in a}
    trees = exprs if isinstance(exprs, (list, tuple)) else (exprs,)
    free = set().union(*(as_expr(e).free_symbols for e in trees)) if trees else set()
    if free - declared:
        raise ValueError(f"symbols {sorted(map(str, free - declared))} are not arguments")
    return sp.lambdify(tuple(tuple(a) for a in args), exprs, modules="numpy", dummify=True)


def to_casadi(e: sp.Expr, env: Mapping[sp.Symbol, object]):
    """A casadi SX/MX expression for ``e``; ``env`` maps each symbol to its casadi term."""
    import casadi as ca

    def power(base, exponent):
        if exponent.is_Integer:
            k = int(exponent)
            return ca.constpow(base, k) if k >= 0 else 1 / ca.constpow(base, -k)
        return ca.power(base, float(exponent))

    ops = {
        "add": lambda *a: _reduce(lambda p, q: p + q, a),
        "mul": lambda *a: _reduce(lambda p, q: p * q, a),
        "pow": power,
        "sin": ca.sin,
        "cos": ca.cos,
        "tan": ca.tan,
        "exp": ca.exp,
        "log": ca.log,
        "sqrt": ca.sqrt,
        "abs": ca.fabs,
        "tanh": ca.tanh,
        "min": ca.fmin,
        "max": ca.fmax,
        "pi": lambda: math.pi,
    }
    return fold(e, lambda s: env[s], lambda c: float(c), ops)


def _reduce(op, args):
    acc = args[0]
    for a in args[1:]:
        acc = op(acc, a)
    return acc
