"""The formal verifier in the learning loop (``fpl-verify learn --verifier formal``)."""

from __future__ import annotations

import time

import numpy as np

from ..basis import Policy
from .scheduling import DEFAULT_BACKEND, DEFAULT_DELTA
from .search import verify

# --- in the learning loop -----------------------------------------------------------------


def abstract_verdict(policy: Policy, states, note: str, falsifier, seed: int, t0: float,
                     detail: dict):
    """A formal verifier's rejection for the loop: the abstract counterexample ``states``
    (each a (1, n) "trace"), and the falsifier's real traces after them when it finds one
    (sub-sampled at the MPC step), since an abstract point may be compatible with the
    demonstrator."""
    from ..loop import VerifierVerdict, _trace_step, trace_at_step

    traces = [np.asarray(p, float)[None, :] for p in states]
    if falsifier is not None:
        fv = falsifier(policy, seed=seed)
        if not fv.accepted:
            problem = policy.problem
            traces += [trace_at_step(t, _trace_step(problem), problem.mpc.step)
                       for t in fv.traces]
            note += f"; falsifier: {fv.summary}"
    return VerifierVerdict(False, note, tuple(traces), "abstract", time.perf_counter() - t0,
                           detail)


class FormalLoopVerifier:
    """The formal verifier as the loop's verifier (``fpl-verify learn --verifier formal``).

    Accepts a candidate only when it is VERIFIED. Otherwise it returns the abstract
    counterexample points (each a (1, n) "trace") for the loop's witness search, and,
    since an abstract point may be compatible with the demonstrator, the falsifier's
    real trace after them when it finds one (sub-sampled at the MPC step)."""

    name = "formal"

    def __init__(self, backend: str = DEFAULT_BACKEND, *, falsifier=None,
                 delta: float = DEFAULT_DELTA, timeout: float = 120.0, rounds: int = 2):
        self.backend, self.falsifier = backend, falsifier
        self.delta, self.timeout, self.rounds = delta, timeout, rounds

    def __call__(self, policy: Policy, *, seed: int):
        from ..loop import VerifierVerdict

        t0 = time.perf_counter()
        r = verify(policy, backend=self.backend, delta=self.delta, timeout=self.timeout,
                   rounds=self.rounds, seed=seed % (2**32))
        if r.verified:
            return VerifierVerdict(True, r.summary(), seconds=time.perf_counter() - t0,
                                   detail={"verdict": r.verdict})
        return abstract_verdict(policy, r.abstract_states(), r.summary(), self.falsifier, seed,
                                t0, {"verdict": r.verdict,
                                     "abstract_points": len(r.abstract_states())})
