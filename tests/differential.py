"""The differential check in the tests: a VERIFIED closed loop, simulated independently.

"VERIFIED" means every trace from I reaches G within T and never leaves X (before it
reaches G). :mod:`fpl_verify.crosscheck` rebuilds the closed loop from the user's
physical dynamics, the coordinate change's raw numbers, the basis monomials and theta
(lambdify over placeholder symbols, numpy's clip for the saturation), shares no code
with the provers or the simulation kernels, and integrates it with scipy's DOP853 at
rtol 1e-10, atol 1e-12 from the corners of I and random states of I. A VERIFIED that
fails it is a bug.

Usage: ``failures = reach_failures(policy)``; ``assert not failures, failures[:3]``.
"""

from __future__ import annotations

import functools

import numpy as np

from fpl_verify.crosscheck import crosscheck


@functools.lru_cache(maxsize=64)
def _cached(key, policy_ref, samples, seed, horizon):
    result = crosscheck(policy_ref(), random_states=samples, seed=seed, horizon=horizon)
    return tuple(f"x0 = {list(x0)}: {why}" for x0, why in result.failures)


def reach_failures(policy, samples: int = 1000, seed: int = 0,
                   horizon: float | None = None) -> list[str]:
    """The traces from I's corners and ``samples`` random states of I that fail the
    property (empty: the check passes). Cached per closed loop (theta, basis, problem)."""
    p = policy.problem
    key = (np.asarray(policy.theta, float).tobytes(), tuple(map(str, policy.basis.monomials)),
           tuple(map(str, p.dynamics)), p.coordinates, p.initial_set, p.goal_set, p.domain,
           p.input_box, float(p.horizon), tuple(s.name for s in p.states))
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
