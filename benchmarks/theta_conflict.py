"""Why Theta is empty: an irreducible infeasible subset of a learning run's samples.

    .venv/bin/python benchmarks/theta_conflict.py CHECKPOINT --cars 3 --basis linear [--level 0]

CHECKPOINT is the file `learn(..., checkpoint=...)` (or `fpl-verify learn --checkpoint`)
wrote for the car with ``--cars`` cars. Each sample's rows on theta are rebuilt as the
loop builds them at the given relaxation level (fpl_verify.loop.RELAXATION) inside
Theta_0 = [-Delta, Delta]^K; a deletion filter (HiGHS feasibility LPs) then drops every
sample whose removal leaves the rest infeasible, leaving a subset in which every sample
is needed for the contradiction. Prints the subset: source, state, u*, V*.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples"))


def main() -> int:
    import car
    from scipy.optimize import linprog

    from fpl_verify.basis import Basis
    from fpl_verify.learner import sample_constraints
    from fpl_verify.loop import RELAXATION, compatibility_rows

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--cars", type=int, default=1)
    ap.add_argument("--basis", choices=("linear", "affine"), default="linear")
    ap.add_argument("--level", type=int, default=0, choices=range(len(RELAXATION)))
    args = ap.parse_args()
    problem = car.make_problem(args.cars)
    basis = Basis.affine(problem) if args.basis == "affine" else Basis.linear(problem)
    m, n = problem.m, problem.m * basis.size
    samples = json.loads(Path(args.checkpoint).read_text())["samples"]
    blocks = []
    for s in samples:
        A, b = (s.get("joint") or (s["A"], s["b"])) if args.level >= 1 else (s["A"], s["b"])
        A, b = compatibility_rows(np.array(A), np.array(b), m, u_star=np.array(s["u_star"]),
                                  relax="preferred" if args.level >= 2 else "bound")
        blocks.append(sample_constraints(A, b, basis.block_features(np.array(s["x"]), m)))
    bound = problem.learning.theta_bound

    def feasible(idx) -> bool:
        if not idx:
            return True
        G = np.vstack([blocks[i][0] for i in idx])
        h = np.concatenate([blocks[i][1] for i in idx])
        r = linprog(np.zeros(n), A_ub=G, b_ub=h, bounds=[(-bound, bound)] * n, method="highs")
        return r.status == 0

    everything = list(range(len(samples)))
    print(f"{len(samples)} samples, level {args.level} ({RELAXATION[args.level]}): "
          f"{'feasible' if feasible(everything) else 'infeasible'}")
    if feasible(everything):
        return 0
    core = everything
    for i in everything:
        trial = [j for j in core if j != i]
        if not feasible(trial):
            core = trial
    print(f"an irreducible infeasible subset of {len(core)} samples:")
    for i in core:
        s = samples[i]
        print(f"  #{i} {s['source']}: x = {np.round(s['x'], 3).tolist()}, "
              f"u* = {np.round(s['u_star'], 3).tolist()}, V* = {s['value']:.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
