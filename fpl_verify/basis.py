"""Policies that are linear in their parameters (the paper's section "Learner").

``pi_theta(x) = sat_U( Theta phi(x) )`` with ``phi(x)`` the K monomials of the
user's terms up to a degree (``|alpha|_1 <= d``) and ``Theta`` of shape (m, K):
one parameter block per input. The learner sees theta flattened row by row,
``theta_flat = Theta.ravel()`` of length m*K, and the block-diagonal feature
matrix ``Phi(x)`` of shape (m, m*K) so that ``Theta phi(x) = Phi(x) theta_flat``.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import sympy as sp

from .errors import BadInput
from .expr import as_expr, exact_value
from .problem import Problem


def monomial_exponents(n_terms: int, degree: int, constant: bool = True) -> tuple[tuple[int, ...], ...]:
    """Exponent vectors alpha with |alpha|_1 <= degree, graded then lexicographic."""
    out = []
    for total in range(0 if constant else 1, degree + 1):
        for combo in itertools.combinations_with_replacement(range(n_terms), total):
            alpha = [0] * n_terms
            for i in combo:
                alpha[i] += 1
            out.append(tuple(alpha))
    return tuple(out)


@dataclass(frozen=True, eq=False)
class Basis:
    """Monomials of ``terms`` (sympy expressions over the states) up to ``degree``."""

    states: tuple[sp.Symbol, ...]
    terms: tuple[sp.Expr, ...]
    degree: int = 1
    constant: bool = True

    def __post_init__(self):
        if not isinstance(self.degree, int) or isinstance(self.degree, bool):
            raise BadInput("degree must be an integer", path="$.basis.degree")
        if not 1 <= self.degree <= 6:
            raise BadInput("degree must be between 1 and 6", path="$.basis.degree")
        if not self.terms:
            raise BadInput("the basis needs at least one term", path="$.basis.terms")
        object.__setattr__(self, "terms", tuple(as_expr(t) for t in self.terms))
        for t in self.terms:
            extra = t.free_symbols - set(self.states)
            if extra:
                raise BadInput(
                    f"term {t} uses non-state symbol(s) {sorted(s.name for s in extra)}",
                    path="$.basis.terms",
                )
        if len(self.exponents) > 2000:
            raise BadInput("the basis has more than 2000 monomials", path="$.basis")

    @classmethod
    def affine(cls, problem: Problem) -> Basis:
        return cls(problem.states, problem.states, 1, True)

    @classmethod
    def linear(cls, problem: Problem) -> Basis:
        return cls(problem.states, problem.states, 1, False)

    @classmethod
    def default(cls, problem: Problem) -> Basis:
        """The problem's own basis spec, else affine in the states."""
        if problem.basis is None:
            return cls.affine(problem)
        b = problem.basis
        return cls(problem.states, b.terms, b.degree, b.constant)

    @cached_property
    def exponents(self) -> tuple[tuple[int, ...], ...]:
        return monomial_exponents(len(self.terms), self.degree, self.constant)

    @property
    def size(self) -> int:
        """K per input."""
        return len(self.exponents)

    @cached_property
    def monomials(self) -> tuple[sp.Expr, ...]:
        return tuple(
            sp.Mul(*[t**a for t, a in zip(self.terms, alpha) if a]) if any(alpha) else sp.Integer(1)
            for alpha in self.exponents
        )

    @cached_property
    def _term_fn(self):
        from .terms import numpy_function

        return numpy_function((self.states,), self.terms)

    @cached_property
    def _plan(self) -> tuple[tuple[int, int, np.ndarray], ...]:
        """(term j, power p, the monomials' columns with t_j^p) for features()."""
        E = np.array(self.exponents, dtype=int)  # (K, n_terms)
        return tuple((j, p, cols) for j in range(E.shape[1]) for p in range(1, self.degree + 1)
                     if len(cols := np.flatnonzero(E[:, j] == p)))

    def features(self, X: np.ndarray) -> np.ndarray:
        """phi(x) for a batch: X (B, n) -> (B, K)."""
        X = np.atleast_2d(np.asarray(X, float))
        B = X.shape[0]
        T = np.empty((B, len(self.terms)))
        for j, c in enumerate(self._term_fn(X.T)):
            T[:, j] = c  # a term constant in x broadcasts
        out = np.ones((B, len(self.exponents)))
        for j, p, cols in self._plan:
            out[:, cols] *= (T[:, j] if p == 1 else T[:, j] ** p)[:, None]
        return out

    def block_features(self, x: np.ndarray, m: int) -> np.ndarray:
        """Phi(x) of shape (m, m*K), block diagonal, for one state x (n,)."""
        phi = self.features(np.asarray(x, float)[None, :])[0]
        return np.kron(np.eye(m), phi[None, :])

    def describe(self) -> str:
        kind = "affine" if self.constant else "linear"
        if self.degree == 1 and tuple(self.terms) == tuple(self.states):
            return kind
        return f"degree-{self.degree} monomials of {len(self.terms)} terms"


@dataclass(frozen=True, eq=False)
class Policy:
    """A saturated linear-in-parameters policy; theta has shape (m, K)."""

    problem: Problem
    basis: Basis
    theta: np.ndarray
    provenance: Mapping = field(default_factory=dict)
    learning: Mapping | None = None  # dataset and statistics, when learned

    def __post_init__(self):
        theta = np.array(self.theta, dtype=float)
        m, K = self.problem.m, self.basis.size
        if theta.shape == (m * K,):
            theta = theta.reshape(m, K)
        if theta.shape != (m, K):
            raise BadInput(f"theta has shape {theta.shape}, expected ({m}, {K})", path="$.theta")
        if not np.all(np.isfinite(theta)):
            raise BadInput("theta must be finite", path="$.theta")
        theta.setflags(write=False)
        object.__setattr__(self, "theta", theta)

    def __repr__(self) -> str:
        m, K = self.theta.shape
        return (f"Policy({self.problem.name!r}, basis={self.basis.describe()!r}, "
                f"theta={m}x{K})")

    @property
    def flat(self) -> np.ndarray:
        return self.theta.ravel()

    def with_theta(self, theta: np.ndarray, **provenance) -> Policy:
        return Policy(self.problem, self.basis, np.asarray(theta).reshape(self.theta.shape),
                      dict(self.provenance) | provenance, self.learning)

    def raw(self, X: np.ndarray) -> np.ndarray:
        """Unsaturated Theta phi(x): X (B, n) -> (B, m)."""
        return self.basis.features(X) @ self.theta.T

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Saturated input sat_U(Theta phi(x)): X (B, n) -> (B, m)."""
        return self.problem.input_box.clip(self.raw(X))

    def raw_expressions(self) -> tuple[sp.Expr, ...]:
        """Theta phi(x) per input, each theta entry the exact value of its double (a
        sympy Float would round every product it enters to its own precision)."""
        return tuple(
            sp.Add(*[exact_value(c, "theta") * v for c, v in zip(row, self.basis.monomials)
                     if c != 0])
            for row in self.theta
        )

    def expressions(self) -> tuple[sp.Expr, ...]:
        """sympy sat_U(pi(x)) per input: Min(Max(., lo), hi) (bounds exact)."""
        U = self.problem.input_box
        return tuple(
            sp.Min(sp.Max(e, exact_value(lo)), exact_value(hi))
            for e, lo, hi in zip(self.raw_expressions(), U.lo, U.hi)
        )

    def closed_loop(self, saturated: bool = True) -> tuple[sp.Expr, ...]:
        """f(x) = F(x, sat_U(pi(x))) as sympy expressions over the states."""
        u = self.expressions() if saturated else self.raw_expressions()
        sub = dict(zip(self.problem.inputs, u))
        return tuple(e.xreplace(sub) for e in self.problem.f)


def basis_from_spec(problem: Problem, spec: Mapping | str | None, parse_term) -> Basis:
    """Build a Basis from a file spec: "affine", "linear", or {terms, degree, constant}."""
    if spec is None:
        return Basis.default(problem)
    if spec in ("affine", "linear"):
        return Basis.affine(problem) if spec == "affine" else Basis.linear(problem)
    terms: Sequence = spec.get("terms", [s.name for s in problem.states])
    parsed = tuple(parse_term(t, i) for i, t in enumerate(terms))
    return Basis(problem.states, parsed, spec.get("degree", 1), spec.get("constant", True))
