"""The closed loop numerically: its right-hand side, equilibrium, Jacobian and settling
point, an LQR baseline policy, and the tube of simulated traces from I."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..basis import Basis, Policy
from ..problem import Problem

# --- the closed loop, numerically ---------------------------------------------------------


def closed_loop_rhs(policy: Policy) -> Callable[[np.ndarray], np.ndarray]:
    """x -> f(x) = F(x, sat_U(pi(x))) for batches (B, n) -> (B, n)."""
    problem = policy.problem
    return lambda X: problem.rhs(X, policy(X))


def closed_loop_equilibrium(policy: Policy) -> np.ndarray:
    """A zero of f, shape (n,): the nominal equilibrium when f vanishes there; else Newton
    (hybr) from it; else the end of a long closed-loop run from it, polished by Newton.

    A learned policy need not vanish at the nominal point, and where an input saturates
    there Newton from it fails (the learned ducted-fan policies: both inputs at their bounds
    at x = 0, where f is not 0); the run finds the point the traces settle at instead. The
    zero may lie outside G (callers check). With no zero found, the nominal point is
    returned: callers check |f| there (:func:`is_equilibrium`)."""
    from scipy.optimize import root

    f = closed_loop_rhs(policy)
    x0 = np.array(policy.problem.equilibrium_state, float)
    if is_equilibrium(policy, x0, 1e-12):
        return x0

    def polish(start: np.ndarray) -> np.ndarray | None:
        if is_equilibrium(policy, start):
            return start
        # hybr may report "not making good progress" at a residual of 1e-18 (the learned
        # car policy): the residual, not the flag, decides
        sol = root(lambda x: f(x[None])[0], start, method="hybr", tol=1e-14)
        ok = policy.problem.domain.contains(sol.x[None])[0]
        return sol.x if ok and is_equilibrium(policy, sol.x) else None

    found = polish(x0)
    if found is None:
        end = settling_point(policy, x0)
        if end is not None:
            found = polish(end)
    return x0 if found is None else found


def settling_point(policy: Policy, x0: np.ndarray) -> np.ndarray | None:
    """Where the closed loop from x0 is after 10 T (LSODA, tight tolerances), or None when
    the run fails or blows up."""
    from scipy.integrate import solve_ivp

    f = closed_loop_rhs(policy)
    run = solve_ivp(lambda t, x: f(x[None])[0], (0.0, 10.0 * policy.problem.horizon),
                    np.asarray(x0, float), method="LSODA", rtol=1e-10, atol=1e-12)
    end = run.y[:, -1]
    return end if run.success and np.all(np.isfinite(end)) else None


def settles_outside_goal(policy: Policy, x_e: np.ndarray | None = None) -> np.ndarray | None:
    """The equilibrium outside G where the closed loop from the centre of I settles, or
    None (it settles in G, or no equilibrium was found). ``x_e``: the closed loop's
    equilibrium if already known (:func:`closed_loop_equilibrium`). Such a policy can
    satisfy "reach G within T" (its traces cross G on the way) but has no certificate of
    the form of :mod:`fpl_verify.certificate` (see :func:`verify`)."""
    if x_e is None:
        x_e = closed_loop_equilibrium(policy)
    if not is_equilibrium(policy, x_e) or policy.problem.goal_set.contains(x_e[None])[0]:
        return None
    end = settling_point(policy, policy.problem.initial_set.center)
    return x_e if end is not None and np.max(np.abs(end - x_e)) < 1e-6 else None


def is_equilibrium(policy: Policy, x: np.ndarray, tol: float = 1e-9) -> bool:
    """|f(x)| < tol in every component (f the saturated closed loop)."""
    fx = closed_loop_rhs(policy)(np.asarray(x, float)[None])[0]
    return bool(np.all(np.isfinite(fx)) and np.max(np.abs(fx)) < tol)


def closed_loop_jacobian(policy: Policy, x: np.ndarray) -> np.ndarray:
    """df/dx at x by central differences, shape (n, n). Where an input is saturated its
    row of d sat(pi)/dx is zero, which the differences reproduce."""
    f = closed_loop_rhs(policy)
    h = 1e-6 * np.maximum(1.0, np.abs(x))
    E = np.diag(h)
    fp = f(x[None, :] + E)
    fm = f(x[None, :] - E)
    return ((fp - fm) / (2 * h[:, None])).T


def lqr_policy(problem: Problem, Q: np.ndarray | None = None, R: np.ndarray | None = None,
               scale: float = 1.0) -> Policy:
    """The continuous-time LQR ``u = u* + K (x - x*)`` as an affine policy (the MPC's
    stage weights by default), ``scale`` multiplying K. A baseline and a test policy."""
    from scipy.linalg import solve_continuous_are

    A, B = problem.linearization()
    w = np.array(problem.mpc.stage_weights, float)
    m = problem.m
    Q = np.diag(np.maximum(w[m:], 1e-6)) if Q is None else np.asarray(Q, float)
    R = np.diag(np.maximum(w[:m], 1e-6)) if R is None else np.asarray(R, float)
    S = solve_continuous_are(A, B, Q, R)
    K = -scale * np.linalg.solve(R, B.T @ S)
    xe = np.array(problem.equilibrium_state)
    ue = np.array(problem.equilibrium_input)
    theta = np.hstack([(ue - K @ xe)[:, None], K])
    return Policy(problem, Basis.affine(problem), theta, {"origin": f"lqr(scale={scale})"})


# --- the tube of traces from I -------------------------------------------------------------


@dataclass(frozen=True)
class Tube:
    """Simulated closed-loop traces from I (corners, then random states), RK4.

    ``points`` (k, n): states along the traces before they first enter G (where a
    certificate needs V to decrease); ``lo``, ``hi`` (n,): the box of every state seen;
    ``left``: (x0, t, x) of the first trace that left the domain X, else None (S must
    contain every trace from I, so then no certificate with B inside X exists)."""

    points: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    left: tuple | None = None
    unreached: int = 0
    traces: int = 0


def simulate_tube(policy: Policy, rng: np.random.Generator, traces: int = 400,
                  keep: int = 4000) -> Tube:
    problem = policy.problem
    I, G, X = problem.initial_set, problem.goal_set, problem.domain
    f = closed_loop_rhs(policy)
    corners = I.corners() if problem.n <= 8 else I.sample(rng, 256)
    X0 = np.vstack([corners, I.sample(rng, max(traces - len(corners), 0))])
    T = float(problem.horizon)
    dt = min(0.02, T / 500)
    steps = int(math.ceil(T / dt))
    Z = X0.copy()
    alive = ~G.contains(Z)
    lo, hi = Z.min(0), Z.max(0)
    pts = [Z[alive]]
    left = None
    every = max(1, steps // 200)
    for k in range(steps):
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging trace: below
            k1 = f(Z)
            k2 = f(Z + dt / 2 * k1)
            k3 = f(Z + dt / 2 * k2)
            k4 = f(Z + dt * k3)
            Z = Z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not np.all(np.isfinite(Z)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(Z), 1))[0])
            left = (X0[bad], (k + 1) * dt, Z[bad])
            break
        lo, hi = np.minimum(lo, Z.min(0)), np.maximum(hi, Z.max(0))
        out = ~X.contains(Z)
        if out.any() and left is None:
            j = int(np.flatnonzero(out)[0])
            left = (X0[j], (k + 1) * dt, Z[j].copy())
        alive &= ~G.contains(Z)
        if k % every == 0:
            pts.append(Z[alive])
        if not alive.any():
            break
    P = np.vstack(pts)
    if len(P) > keep:
        P = P[rng.choice(len(P), keep, replace=False)]
    return Tube(P, lo, hi, left, int(alive.sum()), len(X0))
