"""The falsifier: random and adversarial simulation of the closed loop (eq. opt-falsifier).

A trace from x(0) in I is a counterexample if it does not reach G within the
horizon T, or leaves the domain X (or becomes NaN/inf) first. The search runs
in three phases and returns the first counterexample it finds:

1. ``corner`` / ``face``: the 2^n corners of I (a random subset of 2^16 of them
   past n = 16), then the centre and random points of each of its 2n faces.
   Random sampling alone hid MPC failures at the corners of I (DESIGN.md).
2. ``random``: ``samples`` uniform states of I, simulated in chunks of at
   most ``chunk`` states so memory stays bounded (the first of FIRST_CHUNK,
   each next one twice as large, so an early failure is cheap); the first failing sample in
   sampling order is returned, so the answer does not depend on the chunk
   size or the number of threads.
3. ``adversarial``: from the ``searches`` random states with the largest
   closed-loop cost, maximise the cost of eq. (opt-falsifier) over x(0) in I
   with a second-order method (trust-region Newton, exact casadi Hessians; see
   :func:`adversarial_search`), ``iterations`` iterations in total. Each
   search's iterates and optimum are then simulated with the integrator of
   phase 2.

The objective of phase 3 is the paper's ``sum_j Q(u_j, x_j) + H(x_N)`` with
``u_j = sat_U(pi(x_j))``, taken over the whole horizon ``N = T / delta`` at the
MPC step delta (the paper's N-step MPC window, 2 s for the car, cannot tell a
trace that fails at 9 s from one that succeeds). The rollout is RK4 (or Euler,
as the problem's MPC says) of the *continuous* closed loop at step delta, the
policy evaluated at every stage: with the input held over delta it would chase
failures of a sampled-data loop that the continuous closed loop does not have
(DESIGN.md: an LQR held for 0.2 s fails where the continuous one does not).

Every reported counterexample is replayed with :func:`simulate.simulate` (the
numpy reference) before it is returned, so ``fpl-verify simulate --x0`` on it
fails too.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .basis import Policy
from .errors import BadInput
from .progress import Progress
from .simulate import (
    REACHED,
    Trace,
    backend_for,
    batch_simulate,
    calibrated_step,
    resolve_grid,
    simulate,
)

DEFAULT_CHUNK = 1 << 16  # states per kernel call: 65536 x n doubles, a few MB
# The first kernel call of a phase takes this many states, each next one twice as many up
# to the chunk: a candidate that fails early in sampling order (most candidates of a
# learning run) is rejected after a few thousand runs, not a whole chunk's. The states
# and their order are the same for every schedule.
FIRST_CHUNK = 1 << 11
MAX_CORNERS = 1 << 16
FACE_POINTS = 32  # random points per face of I, besides its centre
SOURCES = ("corner", "face", "random", "adversarial")


@dataclass(frozen=True)
class Counterexample:
    """A real failing trace: ``x0`` (n,) in I, its ``trace``, why it fails, which phase found it."""

    x0: np.ndarray
    trace: Trace
    reason: str
    source: str  # 'corner' | 'face' | 'random' | 'adversarial'

    def __repr__(self) -> str:
        x0 = ", ".join(f"{v:.6g}" for v in self.x0)
        return f"Counterexample(x0=[{x0}], source={self.source!r}, reason={self.reason!r})"

    def to_json(self) -> dict:
        return {
            "x0": [float(v) for v in self.x0],
            "reason": self.reason,
            "source": self.source,
            "reached_goal_at": self.trace.reached_goal_at,
            "left_domain_at": self.trace.left_domain_at,
            "final_time": float(self.trace.times[-1]),
            "final_state": [float(v) for v in self.trace.states[-1]],
        }


@dataclass(frozen=True)
class FalsificationResult:
    """What the falsifier did and found; ``simulations`` counts every simulated state."""

    counterexample: Counterexample | None
    simulations: int
    searches: int
    seconds: float
    seed: int
    iterations: int = 0  # Newton iterations used by the adversarial searches
    backend: str = "numba"  # the batch simulator: numba, or numpy (with the reason in note)
    compile_seconds: float = 0.0  # numba compile time, included in seconds (0 if cached)
    state_steps: int = 0  # integration steps taken, summed over all simulations
    note: str = ""
    phase_seconds: tuple[tuple[str, float], ...] = field(default=())
    step: float | None = None  # the integration step used (calibrated unless given)
    # further counterexamples (distinct x0) from the chunk of states where the first was
    # found, when falsify(counterexamples=k > 1) was asked for them
    more: tuple[Counterexample, ...] = ()

    @property
    def counterexamples(self) -> tuple[Counterexample, ...]:
        """Every counterexample found, the first one first."""
        return () if self.counterexample is None else (self.counterexample,) + self.more

    @property
    def found(self) -> bool:
        return self.counterexample is not None

    def __repr__(self) -> str:
        return f"FalsificationResult({self.summary()!r})"

    def summary(self) -> str:
        if self.counterexample is None:
            return (f"no counterexample in {self.simulations} simulations and "
                    f"{self.searches} searches")
        cx = self.counterexample
        x0 = ", ".join(f"{v:.6g}" for v in cx.x0)
        return (f"counterexample from x0 = [{x0}] ({cx.source} phase): {cx.reason} "
                f"(after {self.simulations} simulations and {self.searches} searches)")

    def to_json(self) -> dict:
        return {
            "found": self.found,
            "summary": self.summary(),
            "counterexample": None if self.counterexample is None
            else self.counterexample.to_json(),
            "simulations": self.simulations,
            "searches": self.searches,
            "iterations": self.iterations,
            "seconds": self.seconds,
            "seed": self.seed,
            "backend": self.backend,
            "compile_seconds": self.compile_seconds,
            "state_steps": self.state_steps,
            "note": self.note,
            "step": self.step,
            "phase_seconds": dict(self.phase_seconds),
        }


# --- phase 1: corners and faces -------------------------------------------------------------


def corner_states(box, rng: np.random.Generator, limit: int = MAX_CORNERS) -> np.ndarray:
    """All corners of ``box`` (2^n, n), or ``limit`` random distinct-ish ones past 2^n > limit."""
    n = box.dim
    if 2**n <= limit:
        return box.corners()
    signs = rng.integers(0, 2, size=(limit, n)).astype(bool)
    return np.where(signs, box.upper, box.lower)


def face_states(box, rng: np.random.Generator, per_face: int = FACE_POINTS) -> np.ndarray:
    """The centre and ``per_face`` uniform points of each of the 2n faces: (2n (1 + per_face), n)."""
    out = []
    for i in range(box.dim):
        for value in (box.lo[i], box.hi[i]):
            pts = np.vstack([box.center[None, :], box.sample(rng, per_face)])
            pts[:, i] = value
            out.append(pts)
    return np.vstack(out)


# --- phase 3: the adversarial search ----------------------------------------------------------


def _cost_function(policy: Policy, horizon: float | None):
    """casadi Function x0 -> closed-loop cost of eq. (opt-falsifier) over T at step delta."""
    import casadi as ca

    from .terms import to_casadi

    problem = policy.problem
    n, m = problem.n, problem.m
    delta = problem.mpc.step
    T = problem.horizon if horizon is None else float(horizon)
    N = max(1, math.ceil(T / delta - 1e-9))
    h = T / N
    x = ca.SX.sym("x", n)
    env = {s: x[i] for i, s in enumerate(problem.states)}
    # sat_U(pi(x)) with fmin/fmax: the Hessian is exact almost everywhere. The saturation
    # is applied in casadi (the bounds are doubles): sympy's Min/Max of Policy.expressions()
    # would give the same function, after some 0.05-0.3 s of simplification per process.
    U = problem.input_box
    pi = ca.Function("pi", [x], [ca.vertcat(*[
        ca.fmin(ca.fmax(to_casadi(e, env), float(lo)), float(hi))
        for e, lo, hi in zip(policy.raw_expressions(), U.lo, U.hi)])])
    F = problem.casadi_rhs

    def cl(z):
        return F(z, pi(z))

    w = np.asarray(problem.mpc.stage_weights, float)
    qu, qx = ca.DM(w[:m]), ca.DM(w[m:])
    hw = ca.DM(np.asarray(problem.mpc.terminal_weights, float))
    z, cost = x, 0
    for _ in range(N):
        u = pi(z)
        cost = cost + ca.dot(qu, u * u) + ca.dot(qx, z * z)  # Q(u, x), diag(Q') over [u; x]
        if problem.mpc.integrator == "euler":
            z = z + h * cl(z)
        else:
            k1 = cl(z)
            k2 = cl(z + 0.5 * h * k1)
            k3 = cl(z + 0.5 * h * k2)
            k4 = cl(z + h * k3)
            z = z + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    cost = cost + ca.dot(hw, z * z)  # H(x_N)
    return x, cost


@dataclass(frozen=True)
class SearchOutcome:
    """One adversarial search: its optimum (n,), the iterates visited (k, n) in order."""

    optimum: np.ndarray
    iterates: np.ndarray
    iterations: int
    status: str
    cost: float  # the objective of eq. (opt-falsifier) at the optimum


def _gradient_search(neg, z0: np.ndarray, budget: int, visited: list, to_x,
                     cause: BaseException) -> tuple[np.ndarray, int, str, float]:
    """Minimise ``neg`` (value, gradient) from z0 by L-BFGS-B after trust-exact failed with
    ``cause``: (optimum z, iterations, status, value of the maximised cost or nan)."""
    import warnings

    from scipy.optimize import minimize

    failed = f"trust-exact failed ({type(cause).__name__}: {cause})"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(neg, z0, jac=True, method="L-BFGS-B",
                           callback=lambda zk: visited.append(to_x(zk)),
                           options={"maxiter": max(1, budget)})
    except (ValueError, np.linalg.LinAlgError, RuntimeError) as exc:
        return z0, budget, f"search failed: {failed}; L-BFGS-B: {type(exc).__name__}: {exc}", \
            math.nan
    value = -float(res.fun)
    return res.x, int(res.nit), f"{failed}; L-BFGS-B: {res.message}", \
        value if math.isfinite(value) else math.nan


def _search_note(out: SearchOutcome) -> str:
    """The progress note of one search, in our words (scipy's message, e.g. "Optimization
    terminated successfully.", stays in the outcome's status, out of the progress line)."""
    cost = f"cost {out.cost:.4g}" if math.isfinite(out.cost) else "no cost"
    return f"{cost}, {out.iterations} iterations"


def adversarial_search(policy: Policy, starts: np.ndarray, iterations: int,
                       horizon: float | None = None):
    """Maximise the closed-loop cost over x0 in I from each start (S, n); yields SearchOutcome.

    The box I is removed by the substitution ``x = c + r o sin(z)`` (c, r the centre
    and half widths of I), and ``-J(x(z))`` is minimised by scipy's ``trust-exact``, a
    trust-region Newton method with exact casadi gradients and Hessians: it handles
    the indefinite Hessians of a maximisation, where ipopt on the box constraints
    stalled at interior points (measured on the car: 8 of 24 searches reached a
    failing state with ipopt, 11 of 24 here, in a fifth of the time). The iteration
    budget is shared: iterations a search does not use pass on to the next ones.
    """
    import warnings

    import casadi as ca
    from scipy.optimize import minimize

    problem = policy.problem
    I = problem.initial_set
    c, r = I.center, I.width / 2
    x, cost = _cost_function(policy, horizon)
    z = ca.SX.sym("z", problem.n)
    J = ca.Function("J", [x], [cost])(ca.DM(c) + ca.DM(r) * ca.sin(z))
    fg = ca.Function("fg", [z], [J, ca.gradient(J, z)])
    hess = ca.Function("H", [z], [ca.hessian(J, z)[0]])

    def to_x(zz):
        return I.clip(c + r * np.sin(zz))

    def neg(zz):
        v, g = fg(zz)
        v, g = float(v), np.asarray(g, float).reshape(-1)
        if not (math.isfinite(v) and np.all(np.isfinite(g))):
            return math.inf, np.zeros_like(g)  # outside the model's range: reject the step
        return -v, -g

    def neg_hess(zz):
        H = -np.asarray(hess(zz), float)
        return np.where(np.isfinite(H), H, 0.0)

    remaining = int(iterations)
    S = len(starts)
    for i, x0 in enumerate(starts):
        budget = remaining // (S - i)
        x0 = np.asarray(x0, float)
        safe_r = np.where(r > 0, r, 1.0)
        # start strictly inside: at |sin z| = 1 the gradient in z vanishes
        z0 = np.arcsin(np.clip((x0 - c) / safe_r, -1 + 1e-6, 1 - 1e-6))
        if budget <= 0:
            yield SearchOutcome(x0, np.empty((0, problem.n)), 0, "no iterations left", math.nan)
            continue
        visited = []
        j0 = -neg(z0)[0]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = minimize(neg, z0, jac=True, hess=neg_hess, method="trust-exact",
                               callback=lambda zk, seen=visited: seen.append(to_x(zk)),
                               options={"maxiter": budget,
                                        "gtol": 1e-6 * max(1.0, abs(j0)) if math.isfinite(j0)
                                        else 1e-6})
            zs, used, status = res.x, int(res.nit), str(res.message)
            value = -float(res.fun)
        except (ValueError, np.linalg.LinAlgError, RuntimeError, UnboundLocalError) as exc:
            # scipy's trust-exact can raise UnboundLocalError on an indefinite start (seen
            # on the car and the ducted fan): the same start again with L-BFGS-B (gradients
            # only). A failed local search is not a verdict, the sampling still stands.
            zs, used, status, value = _gradient_search(neg, z0, budget, visited, to_x, exc)
        if not np.all(np.isfinite(zs)):
            zs = z0
        used = min(used, budget)
        remaining -= used
        yield SearchOutcome(to_x(zs), np.array(visited).reshape(-1, problem.n), used, status,
                            value)


# --- the falsifier -----------------------------------------------------------------------------


def _top(costs: np.ndarray, index: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k largest costs (descending, ties by smaller index) and their indices."""
    order = np.lexsort((index, -costs))[:k]
    return costs[order], index[order]


def falsify(policy: Policy, *, samples: int = 10**6, searches: int = 8, iterations: int = 1000,
            seed: int = 0, step: float | None = None, horizon: float | None = None,
            progress: bool = False, chunk: int | None = None, backend: str = "auto",
            face_points: int = FACE_POINTS, boundary: bool = True,
            skip=(), counterexamples: int = 1) -> FalsificationResult:
    """Look for a trace from I that fails to reach G (see the module docstring).

    ``boundary=False`` skips phase 1 (the paper's falsifier: random + adversarial only);
    ``backend`` is 'auto' (numba, else numpy), 'numba' or 'numpy'. ``skip``: initial
    states already known to fail (the learning loop's counterexamples that gave no
    witness); they are simulated as usual but not reported again, the search goes on
    past them (every phase still runs in full). ``counterexamples``: report up to this
    many failing initial states from the batch where the first one is found (the
    search stops at that batch either way: asking for more never makes it look further).
    """
    for name, value, low in (("samples", samples, 0), ("searches", searches, 0),
                             ("counterexamples", counterexamples, 1),
                             ("iterations", iterations, 0), ("face_points", face_points, 0)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
            raise BadInput(f"{name} must be a non-negative integer, got {value!r}")
    if samples > 10**10:
        raise BadInput("samples must be at most 10^10")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise BadInput(f"seed must be a non-negative integer, got {seed!r}")
    chunk = DEFAULT_CHUNK if chunk is None else int(chunk)
    if chunk < 1:
        raise BadInput("chunk must be positive")
    problem = policy.problem
    resolve_grid(problem, step, horizon)  # checks step and horizon
    known = np.asarray(skip, float).reshape(-1, problem.n) if len(skip) else \
        np.empty((0, problem.n))

    def is_known(x) -> bool:
        return bool(known.size) and bool(np.any(np.all(known == np.asarray(x, float), axis=1)))

    I = problem.initial_set
    t0 = time.perf_counter()
    info = backend_for(policy, backend)
    compile_seconds = info.compile_seconds
    notes = [info.note] if info.note else []
    calibration_failures: tuple = ()
    if step is None:
        choice = calibrated_step(policy, horizon=horizon, seed=seed, backend=info.name)
        step = choice.step
        if boundary:  # (boundary=False is the paper's falsifier: random and adversarial only)
            calibration_failures = choice.failing
        if choice.note:
            notes.append(choice.note)
    # Independent streams per phase: the random samples do not depend on face_points.
    rng_corner, rng_face, rng_random = (np.random.default_rng([seed, k]) for k in (1, 2, 3))
    corners = corner_states(I, rng_corner) if boundary else np.empty((0, problem.n))
    faces = face_states(I, rng_face, face_points) if boundary else np.empty((0, problem.n))
    total = len(corners) + len(faces) + samples
    sims = steps_taken = 0
    phases: list[tuple[str, float]] = [("compile", time.perf_counter() - t0)]
    searches_done = iterations_used = 0
    disagreements = 0

    def run(X):
        nonlocal sims, steps_taken
        r = batch_simulate(policy, X, step=step, horizon=horizon, backend=info.name)
        sims += len(X)
        steps_taken += r.state_steps
        return r

    def confirm(X, failed_idx, source):
        """The first ``counterexamples`` candidates (distinct x0) that the numpy reference
        also sees failing (at most 32 + counterexamples tried), in order; None if none."""
        nonlocal disagreements
        if known.size:
            failed_idx = [i for i in failed_idx if not is_known(X[i])]
        found: list[Counterexample] = []
        for i in failed_idx[:32 + counterexamples - 1]:
            if any(np.array_equal(X[i], c.x0) for c in found):
                continue
            tr = simulate(policy, X[i], step=step, horizon=horizon)
            if not tr.ok:
                found.append(Counterexample(np.array(X[i], float), tr, tr.reason, source))
                if len(found) == counterexamples:
                    break
            else:
                disagreements += 1  # a borderline trace: the two integrators round differently
        return found or None

    def result(cx):
        if disagreements:
            notes.append(f"{disagreements} borderline trace(s) failed in the batch simulator "
                         "but not in the reference and were not reported")
        first, more = (cx[0], tuple(cx[1:])) if isinstance(cx, list) else (cx, ())
        return FalsificationResult(first, sims, searches_done, time.perf_counter() - t0,
                                   int(seed), iterations_used, info.name, compile_seconds,
                                   steps_taken, "; ".join(notes), tuple(phases), step, more)

    bar = Progress(total, "falsify", enabled=progress)
    with bar:
        # 0. states the step calibration saw failing at every step
        early: list[Counterexample] = []
        for x0, source in calibration_failures:
            if is_known(x0) or any(np.array_equal(x0, c.x0) for c in early):
                continue
            tr = simulate(policy, x0, step=step, horizon=horizon)
            sims += 1
            if not tr.ok:
                early.append(Counterexample(np.array(x0, float), tr, tr.reason, source))
                if len(early) == counterexamples:
                    break
        if early:
            return result(early)
        # 1. corners and faces of I
        pool_cost, pool_x = [], []
        for source, X in (("corner", corners), ("face", faces)):
            ts = time.perf_counter()
            for a, b in _chunks(len(X), chunk):
                Xc = X[a:b]
                r = run(Xc)
                bar.update(len(Xc), source)
                failed = np.flatnonzero(r.status != REACHED)
                cx = confirm(Xc, failed, source)
                if cx is not None:
                    phases.append((source, time.perf_counter() - ts))
                    return result(cx)
                pool_cost.append(r.cost)
                pool_x.append(Xc)
            phases.append((source, time.perf_counter() - ts))
        # 2. uniform random states of I, in chunks; keep the worst for phase 3
        ts = time.perf_counter()
        worst_cost = np.empty(0)
        worst_idx = np.empty(0, np.int64)
        worst_x = np.empty((0, problem.n))
        for a, b in _chunks(samples, chunk):
            k = b - a
            Xc = I.sample(rng_random, k)  # the same stream of states for any schedule
            r = run(Xc)
            bar.update(k, "random")
            failed = np.flatnonzero(r.status != REACHED)
            cx = confirm(Xc, failed, "random")
            if cx is not None:
                phases.append(("random", time.perf_counter() - ts))
                return result(cx)
            if searches:
                cost = np.concatenate([worst_cost, r.cost])
                idx = np.concatenate([worst_idx, a + np.arange(k)])
                xs = np.vstack([worst_x, Xc])
                order = np.lexsort((idx, -cost))[:searches]
                worst_cost, worst_idx, worst_x = cost[order], idx[order], xs[order]
        phases.append(("random", time.perf_counter() - ts))
    # 3. adversarial searches from the worst random states (then corners/faces if too few)
    if searches:
        ts = time.perf_counter()
        starts = worst_x
        if len(starts) < searches and pool_cost:
            pc, px = np.concatenate(pool_cost), np.vstack(pool_x)
            order = np.lexsort((np.arange(len(pc)), -pc))[: searches - len(starts)]
            starts = np.vstack([starts, px[order]])
        sbar = Progress(len(starts), "adversarial", enabled=progress)
        with sbar:
            for out in adversarial_search(policy, starts, iterations, horizon):
                searches_done += 1
                iterations_used += out.iterations
                sbar.update(1, _search_note(out))
                # the iterates on the way, then the optimum: the first failing one is reported
                Xs = np.vstack([out.iterates, out.optimum[None, :]])
                r = run(Xs)
                cx = confirm(Xs, np.flatnonzero(r.status != REACHED), "adversarial")
                if cx is not None:
                    phases.append(("adversarial", time.perf_counter() - ts))
                    return result(cx)
        phases.append(("adversarial", time.perf_counter() - ts))
    return result(None)


def _chunks(total: int, chunk: int):
    """(start, end) of the kernel calls over ``total`` states: FIRST_CHUNK states first
    (at most ``chunk``), then twice as many each time, up to ``chunk``."""
    a, size = 0, min(chunk, FIRST_CHUNK)
    while a < total:
        b = min(total, a + size)
        yield a, b
        a, size = b, min(chunk, 2 * size)


# --- a baseline policy -------------------------------------------------------------------------


def lqr_policy(problem, state_weights=None, input_weights=None) -> Policy:
    """The continuous-time LQR ``u = -K x`` of the linearisation, as an affine policy.

    The weights default to the MPC's diag(Q') (the paper compares its learned policy
    with "an LQR with the same costs"); theta (m, n + 1) has a zero constant column.
    The equilibrium is the origin of the working coordinates with input u* (added as
    the constant column).
    """
    import scipy.linalg

    from .basis import Basis

    m = problem.m
    w = np.asarray(problem.mpc.stage_weights, float)
    R = np.diag(w[:m] if input_weights is None else np.asarray(input_weights, float))
    Q = np.diag(w[m:] if state_weights is None else np.asarray(state_weights, float))
    A, B = problem.linearization()
    try:
        S = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        from .errors import SolverFailure

        raise SolverFailure(f"no LQR gain for {problem.name}: {exc}") from None
    K = np.linalg.solve(R, B.T @ S)
    K[np.abs(K) < 1e-9 * max(1.0, np.abs(K).max())] = 0.0  # round-off of structural zeros
    xe = np.asarray(problem.equilibrium_state, float)
    ue = np.asarray(problem.equilibrium_input, float)
    theta = np.hstack([(ue + K @ xe)[:, None], -K]) + 0.0  # no -0.0 in files
    return Policy(problem, Basis.affine(problem), theta)
