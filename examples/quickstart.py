"""Quickstart: a plant written in sympy, learned, checked, simulated and plotted from Python.

    .venv/bin/python examples/quickstart.py [OUT_DIR]

The plant is an inverted pendulum (upright is unstable: theta'' = sin(theta) - theta'/10 + u,
|u| <= 2). From every state of I = [-0.3, 0.3]^2 the policy must bring the pendulum into
G = [-0.1, 0.1]^2 within T = 10 s without leaving X = [-1.5, 1.5]^2. The script learns an
affine policy from the MPC, checks it (falsifier, then a Lyapunov proof: VERIFIED),
simulates one run and writes two figures to OUT_DIR (default: the current directory).
About half a minute on a laptop (the first run also compiles the simulator).
"""

from __future__ import annotations

import sys
from pathlib import Path

import sympy as sp

import fpl_verify as fpl


def make_problem() -> fpl.Problem:
    theta, omega, u = sp.symbols("theta omega u", real=True)
    return fpl.Problem(
        name="pendulum",
        description="inverted pendulum: theta'' = sin(theta) - theta'/10 + u",
        states=(theta, omega),
        inputs=(u,),
        dynamics=(omega, sp.sin(theta) - omega / 10 + u),
        domain=fpl.Box.symmetric(1.5, 2),  # X
        input_box=fpl.Box((-2.0,), (2.0,)),  # U
        initial_set=fpl.Box.symmetric(0.3, 2),  # I
        goal_set=fpl.Box.symmetric(0.1, 2),  # G
        horizon=10.0,  # T, seconds
        # MPC: stage weights over [u; x], terminal weights over x, step, horizon (steps)
        mpc=fpl.MPCSettings((0.5, 1, 1), (10, 10), step=0.2, horizon=10),
    )


def main(out_dir: str | Path = ".", progress: bool = False) -> fpl.Verdict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    problem = make_problem()
    # learn: the counterexample-guided loop, 10^4 falsifier simulations per candidate
    result = fpl.learn(problem, samples=10**4, searches=2, progress=progress)
    print(result)
    policy = result.raise_for_outcome().policy  # LearningFailed or BudgetExhausted if not
    assert policy is not None  # (a SUCCESS always has its policy)
    # check: the falsifier, then a Lyapunov certificate proved by interval arithmetic
    verdict = fpl.check(policy, samples=10**4, searches=2, progress=progress)
    print(verdict)
    if verdict.certificate is not None:
        print("V =", verdict.certificate.V)
    # one closed-loop run, and the figures
    run = fpl.simulate(policy, [0.3, -0.3])
    print(run)
    fpl.save(fpl.plot_trace(run), out / "quickstart_run.png")
    fpl.save(fpl.plot_traces(policy, 12), out / "quickstart_traces.png")
    fpl.save(policy, out / "quickstart.policy.json")
    return verdict


if __name__ == "__main__":
    v = main(sys.argv[1] if len(sys.argv) > 1 else ".", progress=True)
    sys.exit(v.exit_code)
