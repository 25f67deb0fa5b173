"""Confirm a verdict the boring way: integrate the closed loop with scipy.

A proof says every trace of ``x' = F(x, sat_U(pi(x)))`` from I reaches G within T and
never leaves X. This module checks that claim on finitely many traces, with tools that
share nothing with the provers but the sympy model: the right-hand side is built here
from the user's own dynamics (``Problem.dynamics``, physical coordinates) and the raw
numbers of the coordinate change, the policy from its basis monomials and theta, both
printed by ``sympy.lambdify`` over placeholder symbols (so no user name reaches the
generated code), and integrated by ``scipy.integrate.solve_ivp`` (DOP853) at tight
tolerances. A trace that fails is not a proof of anything by itself (it is a float
simulation), but a VERIFIED that it contradicts is a bug in the prover.

Traces are integrated in batches as one stacked ODE. scipy measures the error as an RMS
over all components, so the tolerance is divided by sqrt(batch size) to bound each
component's error as if it were integrated alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import sympy as sp
from scipy.integrate import solve_ivp

BATCH = 32  # traces per stacked ODE
FIRST_SEGMENT = 0.5  # seconds; each next segment is as long as all before it (finished
# traces drop out between segments, so a batch stops soon after its last trace reaches G)
GRID = 400  # dense-output points per segment at which G and X are tested

@dataclass(frozen=True)
class CrossCheck:
    """The outcome on ``traces`` initial states; ``failures`` lists (x0, why)."""

    traces: int
    failures: tuple[tuple[tuple[float, ...], str], ...]
    worst_time: float  # the latest first entry into G over the traces that reached it

    @property
    def ok(self) -> bool:
        return not self.failures

    def summary(self) -> str:
        if self.ok:
            return (f"{self.traces} simulated traces reach G within T inside X "
                    f"(latest entry {self.worst_time:.4g} s)")
        x0, why = self.failures[0]
        return (f"{len(self.failures)} of {self.traces} simulated traces fail; first: "
                f"x0 = [{', '.join(f'{v:.17g}' for v in x0)}]: {why}")


def closed_loop(policy) -> Callable[[np.ndarray], np.ndarray]:
    """``f(X)``: (N, n) working-coordinate states -> (N, n) derivatives, built from the
    physical dynamics and the coordinate change's raw numbers (not ``Problem.f``)."""
    problem = policy.problem
    n, m = problem.n, problem.m
    xs = sp.symbols(f"x0:{n}", real=True)  # placeholders: the user's names never print
    us = sp.symbols(f"u0:{m}", real=True)
    rename = dict(zip(problem.states, xs)) | dict(zip(problem.inputs, us))
    F = sp.lambdify((xs, us), [sp.Integer(0) + e.xreplace(rename) for e in problem.dynamics],
                    modules="numpy", dummify=True)
    phi = sp.lambdify((xs,), [sp.Integer(1) * v.xreplace(rename)
                              for v in policy.basis.monomials], modules="numpy", dummify=True)
    theta = np.array(policy.theta, dtype=float)
    lo, hi = np.array(problem.input_box.lo, float), np.array(problem.input_box.hi, float)
    c = problem.coordinates
    shift = np.array(c.state_shift, float) if c else np.zeros(n)
    scale = np.array(c.state_scale, float) if c else np.ones(n)
    ushift = np.array(c.input_shift, float) if c else np.zeros(m)

    K = len(policy.basis.monomials)

    def f(Z: np.ndarray) -> np.ndarray:
        Z = np.atleast_2d(Z)
        N = Z.shape[0]
        Phi = np.empty((N, K))
        for i, v in enumerate(phi(tuple(Z.T))):
            Phi[:, i] = v  # a constant monomial broadcasts
        W = np.clip(Phi @ theta.T, lo, hi)  # sat_U(pi(z)), working inputs
        X = shift + Z / scale
        U = ushift + W
        dX = np.empty((N, n))
        for i, v in enumerate(F(tuple(X.T), tuple(U.T))):
            dX[:, i] = v
        return scale * dX

    return f


def initial_states(policy, random_states: int, seed: int, max_corners: int = 256) -> np.ndarray:
    """The corners of I (a random subset of ``max_corners`` past that) and uniform states."""
    I = policy.problem.initial_set
    rng = np.random.default_rng(seed)
    n = I.dim
    if 2**n <= max_corners:
        corners = I.corners()
    else:
        bits = rng.integers(0, 2, size=(max_corners, n)).astype(bool)
        corners = np.where(bits, I.upper, I.lower)
    return np.vstack([corners, I.sample(rng, random_states)])


def crosscheck(policy, *, random_states: int = 1000, seed: int = 0, rtol: float = 1e-10,
               atol: float = 1e-12, states: np.ndarray | None = None,
               horizon: float | None = None) -> CrossCheck:
    """Simulate from the corners of I and ``random_states`` uniform states of I (or from
    ``states``) over the problem's horizon T (or ``horizon``)."""
    problem = policy.problem
    f = closed_loop(policy)
    T = float(problem.horizon if horizon is None else horizon)
    X0 = initial_states(policy, random_states, seed) if states is None else np.atleast_2d(states)
    G, X = problem.goal_set, problem.domain
    g_lo, g_hi = np.array(G.lo, float), np.array(G.hi, float)
    x_lo, x_hi = np.array(X.lo, float), np.array(X.hi, float)
    slack = 1e-9 * np.maximum(1.0, g_hi - g_lo)  # float rounding on G's faces
    failures: list[tuple[tuple[float, ...], str]] = []
    worst = 0.0
    for start in range(0, len(X0), BATCH):
        chunk = X0[start:start + BATCH]
        alive = list(range(len(chunk)))  # traces that have neither reached G nor left X
        y = chunk.copy()
        t = 0.0
        while alive and t < T:
            t1 = min(T, max(FIRST_SEGMENT, 2 * t))
            N, n = y.shape
            scale = math.sqrt(N * n)

            def rhs(_t, v, N=N, n=n):
                return f(v.reshape(N, n)).ravel()

            sol = solve_ivp(rhs, (t, t1), y.ravel(), method="DOP853", rtol=rtol / scale,
                            atol=atol / scale, dense_output=True)
            if sol.status < 0:
                failures += [(tuple(map(float, chunk[k])), f"solve_ivp failed: {sol.message}")
                             for k in alive]
                alive = []
                break
            grid = np.linspace(t, t1, GRID + 1)
            Y = sol.sol(grid).T.reshape(len(grid), N, n)  # (time, trace, state)
            inside_g = np.all((Y >= g_lo - slack) & (Y <= g_hi + slack), axis=2)
            outside_x = np.any((Y < x_lo) | (Y > x_hi) | ~np.isfinite(Y), axis=2)
            keep = []
            for j, k in enumerate(alive):
                hit = np.flatnonzero(inside_g[:, j])
                left = np.flatnonzero(outside_x[:, j])
                if len(left) and (not len(hit) or left[0] < hit[0]):
                    failures.append((tuple(map(float, chunk[k])),
                                     f"leaves X at t = {grid[left[0]]:.4g} s"))
                elif len(hit):
                    worst = max(worst, float(grid[hit[0]]))
                else:
                    keep.append(j)
            y = sol.y[:, -1].reshape(N, n)[keep]
            alive = [alive[j] for j in keep]
            t = t1
        for j, k in enumerate(alive):  # still outside G at T
            d = float(np.max(np.maximum(g_lo - y[j], y[j] - g_hi)))
            failures.append((tuple(map(float, chunk[k])),
                             f"not in G at T = {T:g} s (distance {d:.3g} at T)"))
    return CrossCheck(len(X0), tuple(failures), worst)


CONTRADICTED = "CONTRADICTED"  # a VERIFIED that the simulation contradicts: a prover bug


def confirm(policy, random_states: int, seed: int = 0) -> CrossCheck | None:
    """The confirmation of a VERIFIED (None when ``random_states`` < 0: skipped)."""
    if random_states < 0:
        return None
    return crosscheck(policy, random_states=random_states, seed=seed)

