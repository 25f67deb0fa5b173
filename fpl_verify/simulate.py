"""Closed-loop simulation of a saturated policy: one trace, or a batch of initial states.

The closed loop is ``x' = F(x, sat_U(pi(x)))`` with the policy evaluated
continuously (at every Runge-Kutta stage), integrated by classical RK4 at a
fixed step ``h`` (default: the MPC step delta / 4) over the falsification
horizon T. A trace from x(0) *reaches* G if some integration point
``x(k h)``, ``k = 0..T/h``, lies in G, and *fails* if it leaves the domain X
(or becomes NaN/inf) first, or never reaches G within T.

Two implementations of the batch simulation check each other:

* a numba kernel (``@njit(nogil=True)``, run over ranges of initial states by a
  thread pool: the same speed as ``parallel=True`` with ``prange`` here, and a
  third of its compile time) built from the problem's sympy dynamics and the basis monomials
  (:func:`generated_function`); theta, the sets and the weights are run-time arguments,
  so one kernel serves every policy of a (problem, basis) pair and is cached
  in-process, and on disk: the kernel is a generated module in the user's cache
  directory (:func:`kernel_cache_dir`) compiled with numba ``cache=True``, so a new
  process loads machine code instead of compiling;
* a numpy reference (broadcasting over the states still running).

Every trace stops as soon as it reaches G or leaves X, which makes most traces
of a good policy short. Besides reached/failed, the batch returns a failure
score (see :func:`batch_simulate`).
"""

from __future__ import annotations

import io
import math
import os
import re
import threading
import time
import tokenize
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import sympy as sp

from .basis import Basis, Policy
from .cache_dir import kernel_cache_dir  # (here since the kernels were the first users)
from .errors import BadInput
from .expr import as_expr
from .problem import Problem

REACHED, TIMEOUT, LEFT_DOMAIN = 0, 1, 2  # batch status codes


# --- one trace ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Trace:
    """One closed-loop run from ``states[0]``.

    ``times`` (T+1,), ``states`` (T+1, n), ``inputs`` (T+1, m): the saturated input
    ``sat_U(pi(x))`` at each recorded state. A trace that leaves X is cut at the
    first state outside X (that state is the last row); otherwise it runs to the
    horizon, also after reaching G (useful for plots).
    """

    times: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    reached_goal_at: float | None  # first integration time with x in G
    left_domain_at: float | None  # first integration time with x outside X (or non-finite)
    left_by: str | None = None  # which coordinate left X, e.g. "y = -10.3 outside [-10, 10]"

    @property
    def ok(self) -> bool:
        """Reached G before leaving X (the reach property of the paper)."""
        if self.reached_goal_at is None:
            return False
        return self.left_domain_at is None or self.reached_goal_at < self.left_domain_at

    @property
    def horizon(self) -> float:
        return float(self.times[-1])

    @property
    def reason(self) -> str | None:
        """Why the trace fails (None if it is ok)."""
        if self.ok:
            return None
        if self.left_domain_at is not None:
            x = self.states[-1]
            if not np.all(np.isfinite(x)):
                return f"the state became non-finite at t = {self.left_domain_at:.4g} s"
            detail = f" ({self.left_by})" if self.left_by else ""
            return f"left the domain X at t = {self.left_domain_at:.4g} s{detail}"
        return f"did not reach G within the horizon T = {self.horizon:.4g} s"

    def __repr__(self) -> str:
        what = f"reached G at t = {self.reached_goal_at:.4g} s" if self.ok else self.reason
        return f"Trace({len(self.times)} states, {what})"

    def to_json(self) -> dict:
        return {
            "ok": self.ok,
            "reached_goal_at": self.reached_goal_at,
            "left_domain_at": self.left_domain_at,
            "reason": self.reason,
            "initial_state": [float(v) for v in self.states[0]],
            "final_state": [float(v) for v in self.states[-1]],
            "final_time": float(self.times[-1]),
        }


def default_step(problem: Problem) -> float:
    """The integration step: the MPC step delta / 4 (car: 0.2 / 4 = 0.05 s)."""
    return problem.mpc.step / 4


@dataclass(frozen=True)
class StepChoice:
    """The integration step the falsifier uses, and how it was chosen."""

    step: float
    halvings: int
    samples: int
    changed: int  # sampled states whose outcome changed at the first step tried
    note: str
    failing: tuple = ()  # ((x0, "corner"|"random"), ...) failing at every step tried


def calibrated_step(policy: Policy, *, horizon: float | None = None, samples: int = 2048,
                    seed: int = 0, max_halvings: int = 3, margin: float = 0.02,
                    backend: str = "auto") -> StepChoice:
    """The largest step ``h = default_step / 2^k`` at which no sampled trace from I changes
    its outcome (reached G or not) robustly when the step is refined to h/2 and h/4.

    A falsifier that integrates too coarsely can report traces reaching G that the
    continuous closed loop never does (measured: a learned ducted-fan policy converges
    to an equilibrium just outside G, which RK4 at delta/4 = 0.075 s steps over into
    G). Corners of I and ``samples`` random states are simulated at three steps, each
    over the horizon shortened and lengthened by ``margin``; a change counts when one
    step reaches G within the shortened horizon and another not even within the
    lengthened one (traces that reach G just at T change with any step, and halving
    does not help them). Where a change counts the step is halved, at most
    ``max_halvings`` times."""
    problem = policy.problem
    I = problem.initial_set
    rng = np.random.default_rng([seed, 97])
    corners = I.corners() if problem.n <= 10 else np.empty((0, problem.n))
    extra = 0 if problem.n <= 10 else 1024  # past 2^10 corners: more random states instead
    X = np.vstack([corners, I.sample(rng, samples + extra)])
    T = float(problem.horizon if horizon is None else horizon)
    h0 = default_step(problem)

    def outcomes(h):
        # one run over the lengthened horizon gives both: a run stops at G (or outside X),
        # so it reached G within the shortened horizon iff it stopped in G by then
        late = batch_simulate(policy, X, step=h, horizon=(1 + margin) * T, backend=backend)
        early = late.reached & (late.steps * late.step <= (1 - margin) * T * (1 + 1e-12))
        return early, late.reached

    def changed(a, b) -> int:
        return int(np.sum((a[0] & ~b[1]) | (b[0] & ~a[1])))

    h = h0
    runs = [outcomes(h / 2**k) for k in range(3)]
    first = None
    count = 0
    for k in range(max_halvings + 1):
        count = max(changed(runs[0], runs[1]), changed(runs[0], runs[2]),
                    changed(runs[1], runs[2]))
        if first is None:
            first = count
        note = "" if k == 0 else (
            f"integration step {h:.4g} s: at {h0:.4g} s (delta/4) the outcome of {first} of "
            f"{len(X)} sampled traces changed when the step was refined")
        # a state failing at all three steps, even over the lengthened horizon, is a
        # counterexample whatever the step: no need to refine for it
        bad = np.flatnonzero(~runs[0][1] & ~runs[1][1] & ~runs[2][1])
        if bad.size:
            where = tuple((X[i].copy(), "corner" if i < len(corners) else "random")
                          for i in bad[:8])
            return StepChoice(h, k, len(X), first, note, where)
        if count == 0:
            return StepChoice(h, k, len(X), first, note)
        if k == max_halvings:
            break
        h /= 2
        runs = runs[1:] + [outcomes(h / 4)]
    return StepChoice(h, max_halvings, len(X), first or 0,
                      f"integration step {h:.4g} s: the outcome of {count} of {len(X)} sampled "
                      f"traces still changes at finer steps (the closed loop is sensitive; "
                      f"give --step)")


def resolve_grid(problem: Problem, step: float | None, horizon: float | None) -> tuple[float, int]:
    """(h, steps): the largest h <= step with ``steps * h = horizon`` exactly."""
    step = default_step(problem) if step is None else float(step)
    horizon = problem.horizon if horizon is None else float(horizon)
    if not (math.isfinite(step) and step > 0):
        raise BadInput(f"the integration step must be a positive number, got {step}")
    if not (math.isfinite(horizon) and horizon > 0):
        raise BadInput(f"the horizon must be a positive number of seconds, got {horizon}")
    ratio = horizon / step  # inf for a subnormal step: compared before ceil() overflows
    if not ratio <= 10**7 + 1e-9:
        raise BadInput(f"horizon / step = {ratio:.4g} steps is too many (at most 10^7)")
    steps = max(1, math.ceil(ratio - 1e-9))
    return horizon / steps, steps


def _closed_loop_numpy(policy: Policy):
    problem = policy.problem

    def f(X: np.ndarray) -> np.ndarray:
        return problem.rhs(X, policy(X))

    return f


def _rk4_step(f, X: np.ndarray, h: float) -> np.ndarray:
    k1 = f(X)
    k2 = f(X + 0.5 * h * k1)
    k3 = f(X + 0.5 * h * k2)
    k4 = f(X + h * k3)
    return X + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _in_box(X: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    # NaN compares false, so a NaN state is in no box.
    return np.all((X >= lo) & (X <= hi), axis=-1)


def parse_state(problem: Problem, x0) -> np.ndarray:
    """A finite state of the right length, shape (n,), else BadInput."""
    try:
        x = np.array(x0, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise BadInput(f"the initial state {x0!r} is not a list of numbers") from None
    if x.shape != (problem.n,):
        raise BadInput(f"the initial state has {x.size} entries, expected {problem.n} "
                       f"({', '.join(s.name for s in problem.states)})")
    if not np.all(np.isfinite(x)):
        raise BadInput("the initial state must be finite")
    return x


def simulate(policy: Policy, x0, *, step: float | None = None,
             horizon: float | None = None) -> Trace:
    """RK4 of the saturated closed loop from ``x0`` (n,) (numpy; the batch kernel's reference)."""
    problem = policy.problem
    x = parse_state(problem, x0)
    h, steps = resolve_grid(problem, step, horizon)
    f = _closed_loop_numpy(policy)
    G, X = problem.goal_set, problem.domain
    states = np.empty((steps + 1, problem.n))
    states[0] = x
    reached = left = left_by = None
    last = steps
    with np.errstate(all="ignore"):
        for k in range(steps + 1):
            xk = states[k : k + 1]
            if reached is None and _in_box(xk, G.lower, G.upper)[0]:
                reached = k * h
            if not _in_box(xk, X.lower, X.upper)[0]:
                left, last = k * h, k
                i = int(np.flatnonzero(~((xk[0] >= X.lower) & (xk[0] <= X.upper)))[0])
                left_by = (f"{problem.states[i].name} = {xk[0, i]:.4g} outside "
                           f"[{X.lo[i]:.4g}, {X.hi[i]:.4g}]")
                break
            if k < steps:
                states[k + 1] = _rk4_step(f, xk, h)[0]
        states = states[: last + 1]
        inputs = policy(np.where(np.isfinite(states), states, 0.0))
    times = np.arange(last + 1) * h
    for a in (times, states, inputs):
        a.setflags(write=False)
    return Trace(times, states, inputs, reached, left, left_by)


# --- batches --------------------------------------------------------------------------------


@dataclass(frozen=True)
class BatchOutcome:
    """Outcome of B closed-loop runs.

    ``status`` (B,) int8: 0 reached G, 1 did not reach G within T, 2 left X / non-finite;
    ``steps`` (B,) int: the integration step at which the run stopped (reached or left),
    ``steps`` for a timeout; ``cost`` (B,): the failure score (+inf for a failed run).
    """

    status: np.ndarray
    steps: np.ndarray
    cost: np.ndarray
    step: float
    backend: str

    @property
    def reached(self) -> np.ndarray:
        return self.status == REACHED

    @property
    def state_steps(self) -> int:
        """Integration steps actually taken, summed over the batch."""
        return int(self.steps.sum())


def _weights(problem: Problem, h: float):
    m = problem.m
    w = np.asarray(problem.mpc.stage_weights, float)
    return w[:m].copy(), w[m:].copy(), np.asarray(problem.mpc.terminal_weights, float), \
        h / problem.mpc.step


def _numpy_batch(policy: Policy, X0: np.ndarray, h: float, steps: int) -> tuple:
    problem = policy.problem
    f = _closed_loop_numpy(policy)
    qu, qx, hw, scale = _weights(problem, h)
    G, Xd = problem.goal_set, problem.domain
    B = X0.shape[0]
    status = np.full(B, TIMEOUT, np.int8)
    stop = np.full(B, steps, np.int64)
    cost = np.zeros(B)
    active = np.arange(B)
    X = X0.copy()
    with np.errstate(all="ignore"):
        for k in range(steps + 1):
            in_g = _in_box(X, G.lower, G.upper)
            out = ~in_g & ~_in_box(X, Xd.lower, Xd.upper)
            done = in_g | out
            if done.any():
                idx = active[done]
                status[idx] = np.where(in_g[done], REACHED, LEFT_DOMAIN)
                stop[idx] = k
                cost[idx] += (X[done] ** 2) @ hw
                keep = ~done
                active, X = active[keep], X[keep]
            if active.size == 0:
                break
            if k == steps:
                cost[active] += (X**2) @ hw
                break
            U = policy(X)
            cost[active] += scale * ((U**2) @ qu + (X**2) @ qx)
            X = _rk4_step(f, X, h)
    cost[status != REACHED] = np.inf
    return status, stop, cost


_MATH_NAMES = frozenset({"sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "pi", "e"})
_PLACEHOLDER = re.compile(r"^[a-z]_[0-9]+$")
_OPS = frozenset({"(", ")", ",", "+", "-", "*", "/", "**", "=", "[", "]", ".", ":"})


def generated_function(name: str, args, exprs):
    """The function of :func:`generated_source`, compiled in memory."""
    namespace: dict = {"math": math}
    src = generated_source(name, args, exprs)
    exec(compile(src, f"<fpl-verify {name}>", "exec"), namespace)  # noqa: S102 (checked)
    return namespace[name]


def generated_source(name: str, args, exprs) -> str:
    """``def name(a, b, ..., out): out[i] = e_i`` printed from sympy trees ``exprs``.

    ``args`` is a list of (argument name, symbols): each symbol becomes a placeholder
    ``<arg>_<i>`` read from ``arg[i]``, so no user-chosen name reaches the code.
    Numeric subtrees are evaluated once (``evalf``) and common subexpressions shared
    (``sympy.cse``). The source is printed by sympy's Python printer from our own
    trees (built by the whitelist parser, never from file text) and checked token by
    token: only the placeholders, ``math.<function>``, ``min``, ``max`` and ``abs``
    may appear. Writing into ``out`` instead of returning a tuple matters: numba
    indexes a tuple with a run-time index through a switch, which made the 16-state
    car kernel 5x slower.
    """
    from sympy.printing.pycode import pycode

    subs, lines = {}, []
    argnames = [a for a, _ in args]
    for a, syms in args:
        for i, sym in enumerate(syms):
            subs[sym] = sp.Symbol(f"{a}_{i}")
            lines.append(f"    {a}_{i} = {a}[{i}]")
    trees = [as_expr(e).xreplace(subs).evalf(17) for e in exprs]
    temps, trees = sp.cse(trees, symbols=sp.numbered_symbols("t_"))
    lines += [f"    {t} = {pycode(e)}" for t, e in temps]
    lines += [f"    out[{i}] = {pycode(e)}" for i, e in enumerate(trees)]
    src = f"def {name}({', '.join(argnames)}, out):\n" + "\n".join(lines) + "\n"
    return _checked(src, {"def", "math", "min", "max", "abs", "out", name, *argnames}
                    | _MATH_NAMES)

_KERNEL_TEMPLATE = """\
# Generated by fpl-verify {version} from a problem's dynamics and a basis (see
# fpl_verify/simulate.py, kernel_module_source). Do not edit: a file whose text differs
# from what fpl-verify generates is rewritten before it is imported.
import math

import numba
import numpy as np

N, M, K = {n}, {m}, {k}


@numba.njit(nogil=True, error_model="numpy", cache={cache})
def kernel(X0, lo, hi, status, stop, cost, theta, cols, ulo, uhi, xlo, xhi, glo, ghi,
           qu, qx, hw, h, steps, scale):
    # Runs X0[lo:hi] into status/stop/cost; no GIL, so threads run ranges in parallel.
    # Every state, stage value and input is a scalar local (x_i, z_i, d_i, u_i), the
    # sizes and indices literals: no arrays inside the step loop. (cols, the loop
    # form's index of the non-zero columns of theta, is not used here.)
    hh = 0.5 * h
    h6 = h / 6.0
    for b in range(lo, hi):
{load}
        c = 0.0
        st = 1
        for s in range(steps + 1):
            in_g = {in_g}
            in_x = in_g or ({in_x})
            if in_g or not in_x or s == steps:
                # H(x) where the run stops
                {terminal}
                stop[b] = s
                st = 0 if in_g else (2 if not in_x else 1)
                break
            # stage 1, and the running cost Q(u, x) (eq. opt-falsifier)
{stage1}
            c += scale * ({running})
{k1}
{stage2}
{k2}
{stage3}
{k3}
{stage4}
{update}
        status[b] = st
        cost[b] = c if st == 0 else np.inf
"""


_LOOP_TEMPLATE = """\
# Generated by fpl-verify {version} from a problem's dynamics and a basis (see
# fpl_verify/simulate.py, kernel_module_source; the loop form). Do not edit: a file whose text differs
# from what fpl-verify generates is rewritten before it is imported.
import math

import numba
import numpy as np

N, M, K = {n}, {m}, {k}
JIT = dict(inline="always", error_model="numpy", cache={cache})


{rhs}

{feat}
rhs_into = numba.njit(**JIT)(rhs_into)
feat_into = numba.njit(**JIT)(feat_into)


@numba.njit(**JIT)
def policy_into(x, theta, cols, ulo, uhi, u, phi):
    # sat_U(Theta phi(x)); row i sums over its non-zero columns cols[i, :] (-1 ends)
    feat_into(x, phi)
    for i in range(M):
        acc = 0.0
        for j in range(K):
            c = cols[i, j]
            if c < 0:
                break
            acc += theta[i, c] * phi[c]
        u[i] = min(max(acc, ulo[i]), uhi[i])


@numba.njit(nogil=True, error_model="numpy", cache={cache})
def kernel(X0, lo, hi, status, stop, cost, theta, cols, ulo, uhi, xlo, xhi, glo, ghi,
           qu, qx, hw, h, steps, scale):
    # Runs X0[lo:hi] into status/stop/cost; no GIL, so threads run ranges in parallel.
    x = np.empty(N)
    tmp = np.empty(N)
    u = np.empty(M)
    k1 = np.empty(N)
    k2 = np.empty(N)
    k3 = np.empty(N)
    d = np.empty(N)
    phi = np.empty(K)
    for b in range(lo, hi):
        for i in range(N):
            x[i] = X0[b, i]
        c = 0.0
        st = 1
        for s in range(steps + 1):
            in_g = True
            for i in range(N):
                if not (x[i] >= glo[i] and x[i] <= ghi[i]):  # NaN is in no box
                    in_g = False
                    break
            in_x = True
            if not in_g:
                for i in range(N):
                    if not (x[i] >= xlo[i] and x[i] <= xhi[i]):
                        in_x = False
                        break
            if in_g or not in_x or s == steps:
                for i in range(N):
                    c += hw[i] * x[i] * x[i]  # H(x) where the run stops
                stop[b] = s
                st = 0 if in_g else (2 if not in_x else 1)
                break
            # stage 1, and the running cost Q(u, x) (eq. opt-falsifier)
            policy_into(x, theta, cols, ulo, uhi, u, phi)
            q = 0.0
            for i in range(M):
                q += qu[i] * u[i] * u[i]
            for i in range(N):
                q += qx[i] * x[i] * x[i]
            c += scale * q
            rhs_into(x, u, d)
            for i in range(N):
                k1[i] = d[i]
                tmp[i] = x[i] + 0.5 * h * d[i]
            policy_into(tmp, theta, cols, ulo, uhi, u, phi)
            rhs_into(tmp, u, d)
            for i in range(N):
                k2[i] = d[i]
                tmp[i] = x[i] + 0.5 * h * d[i]
            policy_into(tmp, theta, cols, ulo, uhi, u, phi)
            rhs_into(tmp, u, d)
            for i in range(N):
                k3[i] = d[i]
                tmp[i] = x[i] + h * d[i]
            policy_into(tmp, theta, cols, ulo, uhi, u, phi)
            rhs_into(tmp, u, d)
            for i in range(N):
                x[i] = x[i] + (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + d[i])
        status[b] = st
        cost[b] = c if st == 0 else np.inf
"""


# Past this many policy terms (m K) per evaluation the unrolled scalar form compiles
# slowly (it prints every term four times): the loop form is used instead.
SCALAR_TERMS = 2048


def _checked(text: str, allowed: set[str]) -> str:
    """``text`` printed by sympy from our own trees: only placeholders, math functions,
    min/max/abs and the given names may appear (no user-chosen name reaches the code)."""
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.NAME and tok.string not in allowed \
                and not _PLACEHOLDER.match(tok.string):
            raise ValueError(f"cannot generate code for {tok.string!r}")
        if tok.type == tokenize.OP and tok.string not in _OPS:
            raise ValueError(f"unexpected {tok.string!r} in generated code")
        if tok.type in (tokenize.STRING, tokenize.ERRORTOKEN):
            raise ValueError("unexpected token in generated code")
    return text


def _stage_lines(problem: Problem, basis: Basis, z: str, indent: str) -> list[str]:
    """One evaluation of the closed loop at the scalars ``<z>_i``: features p_j, saturated
    inputs u_i = sat_U(theta phi), derivatives d_i = F_i(z, u) (sympy cse, evalf'd)."""
    from sympy.printing.pycode import pycode

    allowed = {"math", "min", "max", "abs", "theta", "ulo", "uhi"} | _MATH_NAMES
    xs = {s: sp.Symbol(f"{z}_{i}") for i, s in enumerate(problem.states)}
    us = {s: sp.Symbol(f"u_{i}") for i, s in enumerate(problem.inputs)}
    lines = []
    feats = [as_expr(e).xreplace(xs).evalf(17) for e in basis.monomials]
    temps, feats = sp.cse(feats, symbols=sp.numbered_symbols("t_"))
    lines += [f"{t} = {pycode(e)}" for t, e in temps]
    lines += [f"p_{j} = {pycode(e)}" for j, e in enumerate(feats)]
    K = len(feats)
    for i in range(problem.m):  # the same order of sums as the reference (0 + ... left to right)
        acc = " + ".join(f"theta[{i}, {j}] * p_{j}" for j in range(K))
        lines.append(f"u_{i} = min(max({acc}, ulo[{i}]), uhi[{i}])")
    rhs = [as_expr(e).xreplace({**xs, **us}).evalf(17) for e in problem.f]
    temps, rhs = sp.cse(rhs, symbols=sp.numbered_symbols("t_"))
    lines += [f"{t} = {pycode(e)}" for t, e in temps]
    lines += [f"d_{i} = {pycode(e)}" for i, e in enumerate(rhs)]
    return [indent + _checked(line, allowed) for line in lines]


def kernel_module_source(problem: Problem, basis: Basis, *, cache: bool) -> str:
    """The batch simulator of one (problem, basis) as the text of a Python module.

    The problem-specific lines (features, policy, dynamics) are printed by sympy from
    our own trees and token checked (placeholders, math functions, min/max/abs, the
    kernel's own argument names); the rest is this module's fixed template with the
    sizes and indices as literals. Up to :data:`SCALAR_TERMS` policy terms, the scalar
    form (every quantity a local, benchmarks/falsify_throughput.py); past it the loop
    form (arrays, the non-zero columns of theta), which compiles in bounded time."""
    from . import __version__

    n, m = problem.n, problem.m
    if m * basis.size > SCALAR_TERMS:
        rhs = generated_source("rhs_into", [("x", problem.states), ("u", problem.inputs)],
                               problem.f)
        feat = generated_source("feat_into", [("x", problem.states)], basis.monomials)
        return _LOOP_TEMPLATE.format(version=__version__, n=n, m=m, k=basis.size,
                                     cache=bool(cache), rhs=rhs, feat=feat)
    ind = " " * 12
    rn = range(n)

    def block(fmt: str) -> str:
        return "\n".join(ind + fmt.format(i=i) for i in rn)

    def box(lo: str, hi: str) -> str:  # NaN compares false, so a NaN state is in no box
        return " and ".join(f"x_{i} >= {lo}[{i}] and x_{i} <= {hi}[{i}]" for i in rn)

    return _KERNEL_TEMPLATE.format(
        version=__version__, n=n, m=m, k=basis.size, cache=bool(cache),
        load="\n".join(f"        x_{i} = X0[b, {i}]" for i in rn),
        in_g=box("glo", "ghi"), in_x=box("xlo", "xhi"),
        terminal="\n".join((ind + "    " if i else "") + f"c += hw[{i}] * x_{i} * x_{i}"
                           for i in rn),
        running=" + ".join([f"qu[{i}] * u_{i} * u_{i}" for i in range(m)]
                           + [f"qx[{i}] * x_{i} * x_{i}" for i in rn]),
        stage1="\n".join(_stage_lines(problem, basis, "x", ind)),
        k1=block("k_{i} = d_{i}\n" + ind + "z_{i} = x_{i} + hh * d_{i}"),
        stage2="\n".join(_stage_lines(problem, basis, "z", ind)),
        k2=block("k_{i} += 2.0 * d_{i}\n" + ind + "z_{i} = x_{i} + hh * d_{i}"),
        stage3="\n".join(_stage_lines(problem, basis, "z", ind)),
        k3=block("k_{i} += 2.0 * d_{i}\n" + ind + "z_{i} = x_{i} + h * d_{i}"),
        stage4="\n".join(_stage_lines(problem, basis, "z", ind)),
        update=block("x_{i} = x_{i} + h6 * (k_{i} + d_{i})"))


def _cached_module(src: str):
    """Import the module ``src`` from the cache directory (written atomically, and
    rewritten if the file there says anything else), or None without a cache."""
    import hashlib
    import importlib.util

    base = kernel_cache_dir()
    if base is None:
        return None
    digest = hashlib.sha256(src.encode()).hexdigest()[:24]
    name = f"fpl_verify_kernel_{digest}"
    path = base / f"{name}.py"
    try:
        current = path.read_text() if path.is_file() else None
    except OSError:
        current = None
    if current != src:
        tmp = base / f".{name}.{os.getpid()}.{threading.get_ident()}.tmp"
        try:
            tmp.write_text(src)
            os.replace(tmp, path)
        except OSError:
            return None
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        return None
    import sys

    if name in sys.modules:  # the same text was imported before in this process
        return sys.modules[name]
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # numba's cache unpickles by module name
    try:
        spec.loader.exec_module(module)
    except Exception:
        sys.modules.pop(name, None)
        raise
    return module



class _Kernel:
    """A compiled batch simulator for one (problem, basis); theta is an argument."""

    def __init__(self, problem: Problem, basis: Basis):
        self.n, self.m, self.K = problem.n, problem.m, basis.size
        self.error: str | None = None
        self.compile_seconds = 0.0
        self._lock = threading.Lock()
        self._fn = None
        self._problem, self._basis = problem, basis
        self.on_disk = False  # built from the module in the on-disk kernel cache
        self.aot = False  # the ahead-of-time build (fpl_verify.sim_aot), no numba in the call

    def _build(self):
        """The kernel from the generated module (:func:`kernel_module_source`): the
        ahead-of-time build in the kernel cache if there is one (:mod:`fpl_verify.sim_aot`:
        no numba, no code generation; built here on a miss when the mode says so), else
        imported from the on-disk cache (numba ``cache=True``: the next process loads the
        machine code instead of compiling) or, where no cache directory is writable,
        compiled in memory."""
        from . import sim_aot

        base = kernel_cache_dir()
        aot_mode = sim_aot.mode()
        if base is not None and aot_mode != "off":
            key = sim_aot.digest(self._problem, self._basis,
                                 self.m * self.K > SCALAR_TERMS)
            fn = sim_aot.load(base, key)
            if fn is None and aot_mode == "build" and sim_aot.build(
                    base, key, kernel_module_source(self._problem, self._basis, cache=False)):
                fn = sim_aot.load(base, key)  # (None if it cannot load: the JIT below)
            elif fn is None and aot_mode == "background":  # for the next process; the JIT now
                sim_aot.build_in_background(base, key, kernel_module_source(
                    self._problem, self._basis, cache=False))
            if fn is not None:
                self.on_disk = self.aot = True
                n, m, k = self.n, self.m, self.K
                return lambda *args: sim_aot.checked_call(fn, n, m, k, *args)
        src = kernel_module_source(self._problem, self._basis, cache=True)
        module = _cached_module(src)
        if module is None:
            namespace: dict = {}
            src = kernel_module_source(self._problem, self._basis, cache=False)
            exec(compile(src, "<fpl-verify kernel>", "exec"), namespace)  # noqa: S102
            return namespace["kernel"]
        self.on_disk = True
        return module.kernel

    @property
    def attempted(self) -> bool:
        return self._fn is not None or self.error is not None

    def ensure(self) -> bool:
        """Compile once (thread-safe); False if numba could not compile this problem."""
        with self._lock:
            if self._fn is not None or self.error is not None:
                return self._fn is not None
            t0 = time.perf_counter()
            try:
                fn = self._build()
                p = self._problem
                self._fn = fn
                self.run(Policy(p, self._basis, np.zeros((self.m, self.K))),
                         np.zeros((1, self.n)), 0.01, 1)  # compiles
            except Exception as exc:  # numba cannot type or lower something: numpy fallback
                self._fn = None
                self.error = f"{type(exc).__name__}: {str(exc).strip().splitlines()[0][:200]}"
            self.compile_seconds = time.perf_counter() - t0
            return self._fn is not None

    @staticmethod
    def _args(p: Problem, h: float, steps: int) -> tuple:
        qu, qx, hw, scale = _weights(p, h)
        return (p.input_box.lower, p.input_box.upper, p.domain.lower, p.domain.upper,
                p.goal_set.lower, p.goal_set.upper, qu, qx, hw, float(h), int(steps),
                float(scale))

    def run(self, policy: Policy, X0: np.ndarray, h: float, steps: int) -> tuple:
        """status, stop, cost for X0 (B, n): ranges of states run on a thread pool."""
        # Fresh writable C arrays: a read-only array (Policy.theta) is another numba type
        # and would trigger a second compilation.
        theta = np.array(policy.theta, dtype=float, order="C")
        X0 = np.array(X0, dtype=float, order="C")
        B = X0.shape[0]
        status = np.empty(B, np.int8)
        stop = np.empty(B, np.int64)
        cost = np.empty(B)
        # the non-zero columns of each row, -1 padded (the loop form skips the others)
        cols = np.full(theta.shape, -1, np.int64)
        for i, row in enumerate(theta):
            nz = np.flatnonzero(row)
            cols[i, : nz.size] = nz
        args = (status, stop, cost, theta, cols) + self._args(policy.problem, h, steps)
        threads = _threads()
        # Many more ranges than threads balance the load (traces stop at different times);
        # each state's result depends only on that state, so the answer is thread-independent.
        parts = 1 if threads == 1 or B < 256 else min(B // 64, 16 * threads)
        cuts = np.linspace(0, B, parts + 1).astype(np.int64)
        if parts == 1:
            self._fn(X0, 0, B, *args)
        else:
            list(_pool(threads).map(lambda ab: self._fn(X0, ab[0], ab[1], *args),
                                    zip(cuts[:-1].tolist(), cuts[1:].tolist())))
        return status, stop, cost


_POOLS: dict[tuple[int, int], ThreadPoolExecutor] = {}


def _threads() -> int:
    """Worker threads: numba's NUMBA_NUM_THREADS (the variable if set, else the CPUs this
    process may run on), read without importing numba when it is not loaded (the
    ahead-of-time kernel needs no numba)."""
    import sys

    if "numba" in sys.modules:
        return max(1, int(sys.modules["numba"].config.NUMBA_NUM_THREADS))
    env = os.environ.get("NUMBA_NUM_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            pass
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def _pool(threads: int) -> ThreadPoolExecutor:
    # keyed by process id too: a forked child has the parent's pool object but not its threads
    key = (os.getpid(), threads)
    with _KERNELS_LOCK:
        if key not in _POOLS:
            _POOLS[key] = ThreadPoolExecutor(threads, thread_name_prefix="fpl-sim")
        return _POOLS[key]


_KERNELS: dict[tuple, _Kernel] = {}
_KERNELS_LOCK = threading.Lock()


def _kernel_key(problem: Problem, basis: Basis) -> tuple:
    return (tuple(s.name for s in problem.states), tuple(s.name for s in problem.inputs),
            tuple(sp.srepr(e) for e in problem.f), tuple(sp.srepr(e) for e in basis.monomials))


def kernel_for(problem: Problem, basis: Basis) -> _Kernel:
    """The cached kernel of (problem, basis), compiled on first use."""
    key = _kernel_key(problem, basis)
    with _KERNELS_LOCK:
        k = _KERNELS.get(key)
        if k is None:
            k = _KERNELS[key] = _Kernel(problem, basis)
    k.ensure()
    return k


@dataclass(frozen=True)
class BackendInfo:
    name: str  # "numba" or "numpy"
    compile_seconds: float  # spent compiling in this call (0 when the kernel was cached)
    note: str  # why numba is not used, if it is not


def backend_for(policy: Policy, backend: str = "auto") -> BackendInfo:
    """Which batch implementation will run this policy (compiling the kernel if needed)."""
    if backend not in ("auto", "numba", "numpy"):
        raise ValueError(f"unknown backend {backend!r}")
    if backend == "numpy":
        return BackendInfo("numpy", 0.0, "numpy requested")
    key = _kernel_key(policy.problem, policy.basis)
    cached = key in _KERNELS and _KERNELS[key].attempted
    k = kernel_for(policy.problem, policy.basis)
    spent = 0.0 if cached else k.compile_seconds
    if k.error is None:
        return BackendInfo("numba", spent, "")
    if backend == "numba":
        from .errors import SolverFailure

        raise SolverFailure(f"numba could not compile the closed loop: {k.error}")
    return BackendInfo("numpy", spent, f"numba failed, numpy used ({k.error})")


def batch_simulate(policy: Policy, X0: np.ndarray, *, step: float | None = None,
                   horizon: float | None = None, backend: str = "auto") -> BatchOutcome:
    """Simulate B initial states X0 (B, n); every run stops at G, outside X, or at T.

    The failure score (``cost``) is the closed-loop cost of eq. (opt-falsifier)
    over the whole horizon at the MPC sampling: the Riemann sum
    ``sum_k Q(u_k, x_k) h / delta`` of the stage cost ``Q(u, x) = [u; x]' diag(Q') [u; x]``
    (u the saturated input) up to the step where the run enters G, plus
    ``H(x) = x' diag(H') x`` there; it is +inf for a run that fails (leaves X,
    becomes non-finite, or does not reach G within T), so a larger score is worse.
    """
    problem = policy.problem
    X0 = np.atleast_2d(np.asarray(X0, dtype=float))
    if X0.ndim != 2 or X0.shape[1] != problem.n:
        raise BadInput(f"initial states have shape {X0.shape}, expected (B, {problem.n})")
    h, steps = resolve_grid(problem, step, horizon)
    info = backend_for(policy, backend)
    if X0.shape[0] == 0:
        empty = np.zeros(0)
        return BatchOutcome(empty.astype(np.int8), empty.astype(np.int64), empty, h, info.name)
    if info.name == "numba":
        status, stop, cost = kernel_for(problem, policy.basis).run(policy, X0, h, steps)
    else:
        status, stop, cost = _numpy_batch(policy, X0, h, steps)
    return BatchOutcome(status, stop, cost, h, info.name)


def batch_outcome(policy: Policy, X0: np.ndarray, *, step: float | None = None,
                  horizon: float | None = None, backend: str = "auto"):
    """(reached (B,) bool, cost (B,) float) for X0 (B, n); see :func:`batch_simulate`."""
    r = batch_simulate(policy, X0, step=step, horizon=horizon, backend=backend)
    return r.reached, r.cost


# ``fpl_verify.simulate(...)`` (the package attribute is this module) is ``fpl_verify.api.simulate``
from .api import _callable_module  # noqa: E402

_callable_module(__name__, "simulate")
