"""The symbolic control problem: plant, sets, MPC settings, default basis.

A :class:`Problem` is an immutable value built from sympy objects. It is checked
on construction (errors name the field) and compiled lazily, once, into

* ``rhs(X, U)``: the working-coordinate right-hand side for batches (numpy),
* ``casadi_rhs``: a casadi ``Function`` ``(x, u) -> xdot`` for the MPC,
* ``f``: the sympy expressions themselves, which the verifier backends take.

Working coordinates: if a :class:`CoordinateChange` is given, the user writes
the dynamics ``F(x, u)`` in physical units and every set, weight and policy is
in the scaled coordinates ``z = s o (x - x*)``, ``w = u - u*`` (the paper's
ducted fan). Then ``z' = s o F(x* + z / s, u* + w)``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import sympy as sp

from .errors import BadInput
from .expr import DOUBLE_MAX, as_expr, check_name, exact_value

MAX_SIMULATION_STEPS = 10**7  # integration steps of one simulated trace, at most
_DOUBLE_MAX = exact_value(DOUBLE_MAX)  # exactly


def _floats(values: Sequence[float], where: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError, OverflowError) as exc:
        raise BadInput(f"expected a list of numbers ({exc})", path=where) from None
    if not all(math.isfinite(v) for v in out):
        raise BadInput("numbers must be finite", path=where)
    return out


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``{x : lo <= x <= hi}``."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def __post_init__(self):
        lo, hi = _floats(self.lo, "lo"), _floats(self.hi, "hi")
        if len(lo) != len(hi):
            raise BadInput(f"lo has {len(lo)} entries but hi has {len(hi)}")
        if not lo:
            raise BadInput("a box needs at least one dimension")
        for i, (a, b) in enumerate(zip(lo, hi)):
            if a > b:
                raise BadInput(f"empty box: lo[{i}] = {a} > hi[{i}] = {b}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def symmetric(cls, radius: Sequence[float] | float, dim: int | None = None) -> Box:
        r = np.broadcast_to(np.asarray(radius, float), (dim,) if dim else np.shape(radius))
        return cls(tuple(-r), tuple(r))

    @property
    def dim(self) -> int:
        return len(self.lo)

    @property
    def lower(self) -> np.ndarray:
        return np.array(self.lo)

    @property
    def upper(self) -> np.ndarray:
        return np.array(self.hi)

    @property
    def center(self) -> np.ndarray:
        return (self.lower + self.upper) / 2

    @property
    def width(self) -> np.ndarray:
        return self.upper - self.lower

    def contains(self, X: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Membership of points ``X`` of shape (B, n) -> bool (B,)."""
        X = np.asarray(X)
        return np.all((X >= self.lower - tol) & (X <= self.upper + tol), axis=-1)

    def contains_box(self, other: Box) -> bool:
        return bool(np.all(other.lower >= self.lower) and np.all(other.upper <= self.upper))

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """``count`` uniform points, shape (count, n)."""
        return rng.uniform(self.lower, self.upper, size=(count, self.dim))

    def corners(self) -> np.ndarray:
        """All 2^n vertices, shape (2^n, n)."""
        return np.array(list(itertools.product(*zip(self.lo, self.hi))), dtype=float)

    def clip(self, X: np.ndarray) -> np.ndarray:
        return np.clip(X, self.lower, self.upper)


@dataclass(frozen=True)
class MPCSettings:
    """The demonstrator's finite-horizon problem, the paper's eq. (opt-demonstrator).

    ``stage_weights`` is diag(Q') over ``[u; x]`` (inputs first, as in the paper),
    ``terminal_weights`` is diag(H') over ``x``.
    """

    stage_weights: tuple[float, ...]
    terminal_weights: tuple[float, ...]
    step: float
    horizon: int
    integrator: str = "rk4"

    def __post_init__(self):
        object.__setattr__(self, "stage_weights", _floats(self.stage_weights, "$.mpc.stage_weights"))
        object.__setattr__(
            self, "terminal_weights", _floats(self.terminal_weights, "$.mpc.terminal_weights")
        )
        if any(w < 0 for w in self.stage_weights + self.terminal_weights):
            raise BadInput("weights must be non-negative", path="$.mpc")
        if not (isinstance(self.step, (int, float)) and math.isfinite(self.step) and self.step > 0):
            raise BadInput("step must be a positive number", path="$.mpc.step")
        if not isinstance(self.horizon, int) or isinstance(self.horizon, bool):
            raise BadInput("horizon must be an integer", path="$.mpc.horizon")
        if not 1 <= self.horizon <= 1000:
            raise BadInput("horizon must be between 1 and 1000 steps", path="$.mpc.horizon")
        if self.integrator not in ("rk4", "euler"):
            raise BadInput("integrator must be 'rk4' or 'euler'", path="$.mpc.integrator")


@dataclass(frozen=True)
class CoordinateChange:
    """``z = state_scale o (x - state_shift)``, ``w = u - input_shift``."""

    state_shift: tuple[float, ...]
    state_scale: tuple[float, ...]
    input_shift: tuple[float, ...]

    def __post_init__(self):
        for name in ("state_shift", "state_scale", "input_shift"):
            object.__setattr__(self, name, _floats(getattr(self, name), f"$.coordinates.{name}"))
        if any(s == 0 for s in self.state_scale):
            raise BadInput("scales must be non-zero", path="$.coordinates.state_scale")

    def to_physical(self, Z: np.ndarray) -> np.ndarray:
        return np.asarray(self.state_shift) + np.asarray(Z) / np.asarray(self.state_scale)

    def inputs_to_physical(self, W: np.ndarray) -> np.ndarray:
        return np.asarray(self.input_shift) + np.asarray(W)


@dataclass(frozen=True)
class LearningSettings:
    """Settings of the counterexample-guided loop (paper: lambda, Delta, delta)."""

    lam: float = 0.5  # lambda in (0, 1] of eq. (U-extraction)
    theta_bound: float = 100.0  # Delta: Theta_0 = [-Delta, Delta]^K
    min_radius: float = 1e-4  # delta: FAIL when no K-ball of this radius fits in Theta_i

    def __post_init__(self):
        if not (0 < self.lam <= 1):
            raise BadInput("lambda must lie in (0, 1]", path="$.learning.lambda")
        if not (self.theta_bound > 0 and math.isfinite(self.theta_bound)):
            raise BadInput("theta_bound must be positive", path="$.learning.theta_bound")
        if not (0 < self.min_radius < self.theta_bound):
            raise BadInput("min_radius must lie in (0, theta_bound)", path="$.learning.min_radius")


@dataclass(frozen=True)
class BasisSpec:
    """Default policy basis: monomials of ``terms`` (sympy, over the states) up to ``degree``."""

    terms: tuple[sp.Expr, ...]
    degree: int = 1
    constant: bool = True


@dataclass(frozen=True, eq=False)
class Problem:
    """A reach-avoid control problem (the paper's plant F, sets I and G, MPC costs)."""

    name: str
    states: tuple[sp.Symbol, ...]
    inputs: tuple[sp.Symbol, ...]
    dynamics: tuple[sp.Expr, ...]  # F(x, u) in the user's coordinates
    domain: Box  # X
    input_box: Box  # U
    initial_set: Box  # I
    goal_set: Box  # G
    horizon: float  # falsification horizon T in seconds
    mpc: MPCSettings
    coordinates: CoordinateChange | None = None
    basis: BasisSpec | None = None
    learning: LearningSettings = field(default_factory=LearningSettings)
    equilibrium_state: tuple[float, ...] | None = None  # working coordinates; default 0
    equilibrium_input: tuple[float, ...] | None = None
    description: str = ""
    constants: tuple[tuple[str, sp.Expr], ...] = ()  # kept for writing files back

    def __post_init__(self):
        self._check()

    def __repr__(self) -> str:
        names = lambda syms: "(" + ", ".join(s.name for s in syms) + ("," if len(syms) == 1 else "") + ")"  # noqa: E731
        return f"Problem({self.name!r}, states={names(self.states)}, inputs={names(self.inputs)})"

    # --- validation ---------------------------------------------------------------
    def _check(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise BadInput("name must be a non-empty string", path="$.name")
        states, inputs = tuple(self.states), tuple(self.inputs)
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "inputs", inputs)
        object.__setattr__(self, "dynamics", tuple(as_expr(e) for e in self.dynamics))
        n, m = len(states), len(inputs)
        if n == 0:
            raise BadInput("at least one state is needed", path="$.states")
        if m == 0:
            raise BadInput("at least one input is needed", path="$.inputs")
        for s in states + inputs:  # (a file's names are checked as they are read)
            if not isinstance(s, sp.Symbol):
                raise BadInput(f"{s!r} is not a symbol", path="$.states")
            check_name(s.name, "state" if s in states else "input")
        names = [s.name for s in states + inputs]
        if len(set(names)) != len(names):
            raise BadInput("state and input names must be distinct", path="$.states")
        if len(self.dynamics) != n:
            raise BadInput(f"{len(self.dynamics)} equations for {n} states", path="$.dynamics")
        declared = set(states) | set(inputs)
        for s, e in zip(states, self.dynamics):
            extra = e.free_symbols - declared
            if extra:
                bad = ", ".join(sorted(x.name for x in extra))
                raise BadInput(f"undeclared symbol(s) {bad}", path=f"$.dynamics.{s.name}")
        for field_name, dim in (
            ("domain", n),
            ("input_box", m),
            ("initial_set", n),
            ("goal_set", n),
        ):
            box = getattr(self, field_name)
            if not isinstance(box, Box):
                raise BadInput("expected a Box", path=f"$.{field_name}")
            if box.dim != dim:
                raise BadInput(f"box has dimension {box.dim}, expected {dim}", path=f"$.{field_name}")
        if not self.domain.contains_box(self.initial_set):
            raise BadInput("the initial set I is not inside the domain X", path="$.initial_set")
        if not self.domain.contains_box(self.goal_set):
            raise BadInput("the goal set G is not inside the domain X", path="$.goal_set")
        if not (isinstance(self.horizon, (int, float)) and 0 < self.horizon <= 1e5):
            raise BadInput("horizon must be a positive number of seconds", path="$.horizon")
        # the simulators' default grid (step / 4, at most 10^7 steps: simulate.resolve_grid)
        if 4 * self.horizon > MAX_SIMULATION_STEPS * self.mpc.step:  # (no step / 4 = 0)
            raise BadInput(f"the MPC step {self.mpc.step:g} is too small for the horizon "
                           f"{self.horizon:g} s: simulating with step / 4 would take more than "
                           f"{MAX_SIMULATION_STEPS:.0e} steps", path="$.mpc.step")
        if len(self.mpc.stage_weights) != m + n:
            raise BadInput(
                f"stage_weights has {len(self.mpc.stage_weights)} entries, expected m + n = {m + n}",
                path="$.mpc.stage_weights",
            )
        if len(self.mpc.terminal_weights) != n:
            raise BadInput(
                f"terminal_weights has {len(self.mpc.terminal_weights)} entries, expected {n}",
                path="$.mpc.terminal_weights",
            )
        if self.coordinates is not None:
            c = self.coordinates
            if len(c.state_shift) != n or len(c.state_scale) != n:
                raise BadInput(f"state shift and scale need {n} entries", path="$.coordinates")
            if len(c.input_shift) != m:
                raise BadInput(f"input_shift needs {m} entries", path="$.coordinates.input_shift")
            # exact arithmetic can take the working dynamics past the double range (a scale
            # of 1e200 times a constant 1e200): no backend could enclose such a constant
            for s, e in zip(states, self.f):
                for num in e.atoms(sp.Number):
                    if abs(num) > _DOUBLE_MAX:
                        raise BadInput(f"the working-coordinate equation {s.name}' has a "
                                       "constant beyond the double range (scale or shift "
                                       "too large for the dynamics)", path="$.coordinates")
        xe = _floats(self.equilibrium_state or (0.0,) * n, "$.equilibrium.state")
        ue = _floats(self.equilibrium_input or (0.0,) * m, "$.equilibrium.input")
        if len(xe) != n or len(ue) != m:
            raise BadInput("equilibrium has the wrong dimension", path="$.equilibrium")
        object.__setattr__(self, "equilibrium_state", xe)
        object.__setattr__(self, "equilibrium_input", ue)
        if not self.goal_set.contains(np.array(xe))[()]:
            raise BadInput("the equilibrium state is not in the goal set", path="$.equilibrium")
        if self.basis is not None:
            for t in self.basis.terms:
                if as_expr(t).free_symbols - set(states):
                    raise BadInput(f"basis term {t} uses a non-state symbol", path="$.basis.terms")

    # --- sizes ----------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.states)

    @property
    def m(self) -> int:
        return len(self.inputs)

    # --- working-coordinate dynamics -----------------------------------------------
    @cached_property
    def f(self) -> tuple[sp.Expr, ...]:
        """F in working coordinates, over the same state and input symbols.

        Shifts and scales enter as the exact values of their doubles (the number rule,
        :func:`~fpl_verify.expr.exact_value`): never snapped to a nearby simple number."""
        if self.coordinates is None:
            return self.dynamics
        c = self.coordinates
        shift = [exact_value(v, "state_shift") for v in c.state_shift]
        scale = [exact_value(v, "state_scale") for v in c.state_scale]
        ushift = [exact_value(v, "input_shift") for v in c.input_shift]
        subs = {x: x0 + x / s for x, x0, s in zip(self.states, shift, scale)}
        subs.update({u: u0 + u for u, u0 in zip(self.inputs, ushift)})
        return tuple(s * e.xreplace(subs) for s, e in zip(scale, self.dynamics))

    @cached_property
    def _numpy_rhs(self):
        from .terms import numpy_function

        return numpy_function((self.states, self.inputs), self.f)

    def rhs(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Working-coordinate right-hand side; X (B, n), U (B, m) -> (B, n)."""
        X = np.atleast_2d(np.asarray(X, float))
        U = np.atleast_2d(np.asarray(U, float))
        cols = self._numpy_rhs(X.T, U.T)
        out = np.empty((max(X.shape[0], U.shape[0]), len(cols)))
        for i, c in enumerate(cols):
            out[:, i] = c  # an equation constant in x and u broadcasts
        return out

    @cached_property
    def casadi_rhs(self):
        """casadi Function ``F(x[n], u[m]) -> xdot[n]`` (SX, working coordinates)."""
        import casadi as ca

        from .terms import to_casadi

        x = ca.SX.sym("x", self.n)
        u = ca.SX.sym("u", self.m)
        env = {s: x[i] for i, s in enumerate(self.states)}
        env.update({s: u[i] for i, s in enumerate(self.inputs)})
        out = ca.vertcat(*[to_casadi(e, env) for e in self.f])
        return ca.Function("F", [x, u], [out], ["x", "u"], ["xdot"])

    @cached_property
    def not_input_affine(self) -> str | None:
        """None if f is affine in u (U_lambda is then a polyhedron), else the reason."""
        for i, e in enumerate(self.f):
            for u in self.inputs:
                if any(sp.diff(e, u).has(v) for v in self.inputs):
                    return f"equation {self.states[i].name}' is not affine in {u.name}"
        return None

    def linearization(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of the working dynamics at the equilibrium."""
        xs, us = list(self.states), list(self.inputs)
        point = dict(zip(xs, self.equilibrium_state)) | dict(zip(us, self.equilibrium_input))
        f = sp.Matrix(self.f)
        A = np.array(f.jacobian(xs).subs(point).evalf(), dtype=float)
        B = np.array(f.jacobian(us).subs(point).evalf(), dtype=float)
        return A, B

    def symbol_map(self) -> dict[str, sp.Symbol]:
        return {s.name: s for s in self.states + self.inputs}
