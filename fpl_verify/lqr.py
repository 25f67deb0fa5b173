"""LQR with the MPC's weights, for comparison with the demonstrator (paper, case study I:
"a LQR controller with the same cost function fails").

The linearisation (A, B) at the goal equilibrium (x_e, u_e) with Q = diag(Q'[m:]) and
R = diag(Q'[:m]) (the MPC's stage weights, inputs first) gives

* continuous time: P from ``A'P + PA - PBR^-1B'P + Q = 0``, K = R^-1 B'P;
* sampled at a step h (zero-order hold): the exact discretisation
  ``[Ad Bd; 0 I] = expm([A B; 0 0] h)``, P from the discrete ARE with the same Q and R
  per step (the MPC's stage cost has no h factor either), K = (R + Bd'PBd)^-1 Bd'P Ad.

The policy is u = u_e - K (x - x_e), saturated to U by :class:`Policy`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from .basis import Basis, Policy
from .errors import BadInput, SolverFailure
from .problem import Problem


@dataclass(frozen=True)
class LQRDesign:
    """K (m, n), P (n, n), the model it was designed on and the residual of its ARE."""

    K: np.ndarray
    P: np.ndarray
    A: np.ndarray  # continuous A, or Ad when discrete
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    discrete_step: float | None
    residual: float  # max |ARE(P)| / max(1, max |Q|)

    @property
    def closed_loop_eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.A - self.B @ self.K)

    @property
    def stable(self) -> bool:
        ev = self.closed_loop_eigenvalues
        return bool(np.all(np.abs(ev) < 1) if self.discrete_step else np.all(ev.real < 0))


def zoh(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of x' = Ax + Bu at step h: (Ad, Bd)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = sla.expm(M * h)
    return E[:n, :n], E[:n, n:]


def lqr_design(problem: Problem, *, discrete_step: float | None = None) -> LQRDesign:
    """The LQR of the MPC weights on the linearisation at the equilibrium."""
    m = problem.m
    w = np.array(problem.mpc.stage_weights)
    Q, R = np.diag(w[m:]), np.diag(w[:m])
    if np.any(w[:m] <= 0):
        raise BadInput("the LQR needs positive input weights Q'[:m]", path="$.mpc.stage_weights")
    A, B = problem.linearization()
    try:
        if discrete_step is None:
            P = sla.solve_continuous_are(A, B, Q, R)
            K = np.linalg.solve(R, B.T @ P)
            are = A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T @ P) + Q
        else:
            if not discrete_step > 0:
                raise BadInput("the sampling step must be positive")
            A, B = zoh(A, B, float(discrete_step))
            P = sla.solve_discrete_are(A, B, Q, R)
            S = R + B.T @ P @ B
            K = np.linalg.solve(S, B.T @ P @ A)
            are = A.T @ P @ A - P - A.T @ P @ B @ np.linalg.solve(S, B.T @ P @ A) + Q
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SolverFailure(f"no LQR for {problem.name}: the Riccati equation has no "
                            f"stabilising solution ({exc})") from None
    residual = float(np.abs(are).max() / max(1.0, np.abs(Q).max()))
    return LQRDesign(K, P, A, B, Q, R, discrete_step, residual)


def lqr_gain(problem: Problem, *, discrete_step: float | None = None) -> np.ndarray:
    """K (m, n): continuous-time LQR, or discrete-time at ``discrete_step`` (ZOH)."""
    return lqr_design(problem, discrete_step=discrete_step).K


def lqr_policy(problem: Problem, *, discrete_step: float | None = None,
               K: np.ndarray | None = None) -> Policy:
    """The saturated affine policy u = u_e - K (x - x_e) as a :class:`Policy` with
    :meth:`Basis.affine` (theta = [u_e + K x_e | -K]; [0 | -K] at the origin)."""
    if K is None:
        K = lqr_gain(problem, discrete_step=discrete_step)
    K = np.asarray(K, float)
    xe, ue = np.array(problem.equilibrium_state), np.array(problem.equilibrium_input)
    basis = Basis.affine(problem)
    theta = np.hstack([(ue + K @ xe)[:, None], -K])
    kind = "continuous" if discrete_step is None else f"discrete, step {discrete_step}"
    return Policy(problem, basis, theta, {"method": f"LQR ({kind})"})


@dataclass(frozen=True)
class PolicyRuns:
    """Closed-loop runs of a policy from X0 (B, n), G checked every ``sample`` seconds.

    reached (B,) bool, time (B,) seconds to the first sample in G (nan if none),
    left_domain (B,) bool (a sample outside X), final (B, n) the last sample state.
    """

    reached: np.ndarray
    time: np.ndarray
    left_domain: np.ndarray
    final: np.ndarray


def simulate_policy(policy: Policy, X0: np.ndarray, *, sample: float, hold: float | None,
                    horizon: float, substeps: int = 4) -> PolicyRuns:
    """RK4 at sample/substeps of x' = F(x, pi(x)) from every row of X0 (B, n).

    ``hold=None``: the policy acts continuously (evaluated at every RK4 stage);
    ``hold=h``: zero-order hold, the input is recomputed every h seconds (h a multiple
    of the integration step). The run of a state stops at its first sample in G.
    """
    P = policy.problem
    X = np.array(X0, float, ndmin=2)
    dt = sample / substeps
    every = None if hold is None else max(1, int(round(hold / dt)))
    steps = int(np.ceil(horizon / sample - 1e-9))
    reached = P.goal_set.contains(X)
    time = np.where(reached, 0.0, np.nan)
    left = ~P.domain.contains(X)
    alive = ~reached
    U = policy(X)
    k = 0
    with np.errstate(all="ignore"):
        for s in range(steps):
            for _ in range(substeps):
                idx = np.flatnonzero(alive)
                if idx.size == 0:
                    break
                x = X[idx]
                if every is None:
                    def f(z):
                        return P.rhs(z, policy(z))
                else:
                    if k % every == 0:
                        U[idx] = policy(x)
                    u = U[idx]

                    def f(z, u=u):
                        return P.rhs(z, u)
                k1 = f(x)
                k2 = f(x + dt / 2 * k1)
                k3 = f(x + dt / 2 * k2)
                k4 = f(x + dt * k3)
                X[idx] = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                k += 1
            bad = ~np.all(np.isfinite(X), axis=1)
            alive &= ~bad
            left |= alive & ~P.domain.contains(np.nan_to_num(X))
            hit = alive & P.goal_set.contains(np.nan_to_num(X, nan=np.inf))
            time[hit] = (s + 1) * sample
            reached |= hit
            alive &= ~hit
            if not alive.any():
                break
    return PolicyRuns(reached, time, left, X)
