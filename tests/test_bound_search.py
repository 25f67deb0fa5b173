"""The time-bound search (fpl_verify/proving/bound_search.py): a heuristic proposing a
quadratic V whose sampled bound is shorter; its candidates are proved like any other."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fpl_verify.files import load_policy
from fpl_verify.proving.bound_search import (
    INVALID,
    PENALTY,
    sampled_bound,
    shortest_bound_quadratic,
)
from fpl_verify.verifier import closed_loop_equilibrium

ROOT = Path(__file__).resolve().parents[1]


def _setup(samples=1000):
    pol = load_policy(ROOT / "proofs" / "duffing_pd.policy.json")
    center = closed_loop_equilibrium(pol)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(samples, 2))
    d /= np.linalg.norm(d, axis=1)[:, None]
    return pol, center, d, rng.uniform(size=samples)


def test_search_never_lengthens_the_bound():
    pol, center, d, u = _setup()
    P0 = np.array([[1.0, 0.3], [0.3, 0.6]])
    start = sampled_bound(pol, P0, center, d, u, 0.75)
    got = shortest_bound_quadratic(pol, center, P0, samples=1000, seed=0, evaluations=120)
    assert not isinstance(got, str), got
    P, bound = got
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert bound <= start and bound < PENALTY


def test_penalties():
    pol, center, d, u = _setup()
    # a sublevel set covering I that leaves X (far too long in x2): no levels
    assert sampled_bound(pol, np.diag([1.0, 1e-6]), center, d, u, 0.75) == INVALID
    # V increasing somewhere on the annulus (a rotated, very flat shape): penalised
    flat = np.array([[1.0, 0.999], [0.999, 1.0]])
    assert sampled_bound(pol, flat, center, d, u, 0.75) >= PENALTY
    assert isinstance(shortest_bound_quadratic(pol, center, -np.eye(2)), str)
