"""The paper's regression baseline: least squares on MPC pairs along M traces, then the falsifier.

    .venv/bin/python benchmarks/regression.py [--traces 10,100,1000] [--samples 1000000]

For the car (affine) and the ducted fan (the problem's basis) and each M, fit
theta by least squares on (x, u*) along M closed-loop MPC traces from random
states of I, and run the same falsifier as the loop (corners and faces of I,
10^6 random simulations, 8 adversarial searches). The paper reports that the
falsifier broke every regression policy for 10 < M < 1000. Writes
benchmarks/results/regression.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def latest_arrival(policy, step, samples: int = 10**5) -> float:
    """The latest time at which a trace from the corners of I or ``samples`` uniform states
    of I (seed 1) enters G, at the integration step ``step``; inf if one does not."""
    import numpy as np

    from fpl_verify.simulate import batch_simulate

    I = policy.problem.initial_set
    X = np.vstack([I.corners(), I.sample(np.random.default_rng(1), samples)])
    r = batch_simulate(policy, X, step=step)
    if not np.all(r.reached):
        return float("inf")
    return float(r.steps.max() * r.step)


def main() -> None:
    from fpl_verify.basis import Basis
    from fpl_verify.demonstrator import Demonstrator
    from fpl_verify.files import load_problem
    from fpl_verify.loop import FalsifierVerifier
    from fpl_verify.regression import fit_regression

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--traces", default="10,100,1000")
    ap.add_argument("--samples", type=int, default=10**6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--problems", default="car,ducted_fan")
    ap.add_argument("--output", default=str(HERE / "results" / "regression.md"))
    args = ap.parse_args()
    lines = ["# Regression baseline", "",
             f"Falsifier: corners and faces of I, {args.samples} random simulations, 8 searches, "
             f"1000 adversarial iterations. Seed {args.seed}. Integration step calibrated per "
             "policy (as in the loop).",
             f"Command: `.venv/bin/python benchmarks/regression.py --traces {args.traces} "
             f"--samples {args.samples}`", "",
             "Margin (a policy that is not falsified): over the corners of I and 10^5 "
             "uniform states of I (seed 1) at the falsifier's step, the latest time a trace "
             "enters G, against the horizon T.", "",
             "| problem | M traces | pairs | RMS residual | falsified | margin | falsifier "
             "| seconds |",
             "|---|---|---|---|---|---|---|---|"]
    for name in args.problems.split(","):
        problem = load_problem(ROOT / "examples" / f"{name}.json")
        basis = Basis.default(problem)
        demonstrator = Demonstrator(problem)
        falsifier = FalsifierVerifier(samples=args.samples)
        for M in map(int, args.traces.split(",")):
            t0 = time.perf_counter()
            fit = fit_regression(problem, basis, demonstrator, traces=M, seed=args.seed)
            verdict = falsifier(fit.policy, seed=args.seed)
            seconds = time.perf_counter() - t0
            margin = "-"
            if verdict.accepted:
                latest = latest_arrival(fit.policy, verdict.detail.get("step"))
                margin = (f"all reach G by {latest:.2f} s of T = {problem.horizon:g} s "
                          f"({problem.horizon - latest:.2f} s to spare)")
            row = (f"{name} | {M} | {fit.pairs} | {fit.residual:.3g} | "
                   f"{'yes' if not verdict.accepted else 'no'} | {margin} | {verdict.summary} | "
                   f"{seconds:.1f} |")
            print(row, flush=True)
            lines.append(row)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
