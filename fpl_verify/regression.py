"""The paper's regression baseline: least squares on MPC (x, u*) pairs along M optimal traces.

min_theta sum_i || Theta phi(x_i) - u_i ||^2, solved per input block with numpy's
least squares; the result is handed to the same falsifier as the loop's candidates.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .basis import Basis, Policy
from .errors import DemonstratorFailure
from .files import provenance


@dataclass(frozen=True)
class RegressionResult:
    policy: Policy
    traces: int
    pairs: int
    residual: float  # RMS of Theta phi(x) - u* on the training pairs
    seconds_demonstrator: float
    seconds_fit: float


def fit_regression(problem, basis: Basis, demonstrator, *, traces: int, seed: int = 0,
                   report=None) -> RegressionResult:
    rng = np.random.default_rng(seed)
    X0 = problem.initial_set.sample(rng, traces)
    xs, us = [], []
    t0 = time.perf_counter()
    for i, x0 in enumerate(X0):
        try:
            tr = demonstrator.trajectory(x0)
        except DemonstratorFailure:
            continue
        k = len(tr.inputs)
        xs.append(np.asarray(tr.states)[:k])
        us.append(np.asarray(tr.inputs))
        if report and (i + 1) % max(1, traces // 10) == 0:
            report(f"regression: {i + 1}/{traces} MPC traces")
    t_dem = time.perf_counter() - t0
    t0 = time.perf_counter()
    X, U = np.vstack(xs), np.vstack(us)
    Phi = basis.features(X)
    theta, *_ = np.linalg.lstsq(Phi, U, rcond=None)  # (K, m)
    theta = theta.T
    residual = float(np.sqrt(np.mean((Phi @ theta.T - U) ** 2)))
    pol = Policy(problem, basis, theta, provenance(seed=seed, method="regression", traces=traces))
    return RegressionResult(pol, len(xs), len(X), residual, t_dem, time.perf_counter() - t0)
