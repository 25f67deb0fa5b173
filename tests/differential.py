"""The differential check: a VERIFIED closed loop, simulated independently of the toolkit.

"VERIFIED" means every trace from I reaches G within T and never leaves X (before it
reaches G; a Lyapunov certificate gives more, but this is the property every method
claims). Here the closed loop is rebuilt from the problem's sympy dynamics, the basis
monomials and theta (lambdify, then numpy's clip for the saturation), without the
project's simulation kernels, and integrated by scipy's ``solve_ivp`` (DOP853,
rtol 1e-10, atol 1e-12) from the corners of I and random states of I, with one event
for the entry into G and one for the exit from X. A VERIFIED that fails it is a bug.

Usage: ``failures = reach_failures(policy)``; ``assert not failures, failures[:3]``.
"""

from __future__ import annotations

import functools

import numpy as np
import sympy as sp
from scipy.integrate import solve_ivp


def _closed_loop(policy):
    problem = policy.problem
    xs, us = tuple(problem.states), tuple(problem.inputs)
    F = sp.lambdify((xs, us), list(problem.f), modules="math")
    mons = sp.lambdify((xs,), list(policy.basis.monomials), modules="math")
    theta = np.asarray(policy.theta, float)
    lo = np.asarray(problem.input_box.lo, float)
    hi = np.asarray(problem.input_box.hi, float)

    def rhs(t, x):
        u = np.clip(theta @ np.asarray(mons(x), float), lo, hi)
        return F(x, u)

    return rhs


def _outside(box):
    """g(x) < 0 inside the (closed) box, > 0 outside: the largest violation of a bound."""
    lo, hi = np.asarray(box.lo, float), np.asarray(box.hi, float)
    return lambda t, x: float(np.max(np.maximum(lo - x, x - hi)))


def trace_failure(policy, x0, horizon: float | None = None) -> str | None:
    """Why the trace from x0 fails "reaches G within T without leaving X" (None if not)."""
    problem = policy.problem
    T = float(problem.horizon if horizon is None else horizon)
    G, X = problem.goal_set, problem.domain
    x0 = np.asarray(x0, float)
    if G.contains(x0[None])[0]:
        return None
    into_goal = _outside(G)
    into_goal.terminal, into_goal.direction = True, -1.0
    g_out = _outside(X)
    out_of_domain = lambda t, x: g_out(t, x)  # noqa: E731 - an event needs attributes
    out_of_domain.terminal, out_of_domain.direction = True, 1.0
    run = solve_ivp(_closed_loop(policy), (0.0, T), x0, method="DOP853", rtol=1e-10,
                    atol=1e-12, events=(into_goal, out_of_domain))
    if run.status == -1:
        return f"x0 = {x0.tolist()}: the integration failed ({run.message})"
    if len(run.t_events[1]) and (not len(run.t_events[0]) or
                                 run.t_events[1][0] < run.t_events[0][0]):
        return f"x0 = {x0.tolist()}: leaves X at t = {run.t_events[1][0]:.6g} s"
    if not len(run.t_events[0]):
        return f"x0 = {x0.tolist()}: not in G at T = {T:g} s (x = {run.y[:, -1].tolist()})"
    return None


@functools.lru_cache(maxsize=64)
def _cached(key, policy_ref, samples, seed, horizon):
    policy = policy_ref()
    I = policy.problem.initial_set
    rng = np.random.default_rng(seed)
    X0 = np.vstack([I.corners(), I.sample(rng, samples)])
    out = []
    for x0 in X0:
        why = trace_failure(policy, x0, horizon)
        if why:
            out.append(why)
    return tuple(out)


def reach_failures(policy, samples: int = 1000, seed: int = 0,
                   horizon: float | None = None) -> list[str]:
    """The traces from I's corners and ``samples`` random states of I that fail the
    property (empty: the check passes). Cached per closed loop (theta, basis, problem)."""
    p = policy.problem
    key = (np.asarray(policy.theta, float).tobytes(), tuple(map(str, policy.basis.monomials)),
           tuple(map(str, p.f)), p.initial_set, p.goal_set, p.domain, p.input_box,
           float(p.horizon))
    return list(_cached(key, _Ref(policy), samples, seed, horizon))


class _Ref:
    """Holds the policy for the cache without making it part of the key."""

    def __init__(self, policy):
        self.policy = policy

    def __call__(self):
        return self.policy

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, _Ref)
