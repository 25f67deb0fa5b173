"""The paper's case study II: the ducted fan with and without the trigonometric terms.

    .venv/bin/python benchmarks/ducted_fan.py [--samples 1000000] [--seed 0]

Runs the counterexample-guided loop on examples/ducted_fan.json (lambda = 0.1,
degree 2) with the terms {v, gamma, beta, beta_dot, h, sin beta, cos beta}
(the paper: SUCCESS with 46 demonstrations) and with {v, gamma, beta,
beta_dot, h} (the paper: FAIL in 20 iterations). The falsifier runs 10^6
random simulations and 10^3 adversarial iterations per candidate over the
problem's horizon (T = 40 s). Writes benchmarks/results/ducted_fan.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

CASES = [
    ("trig", "v;gamma;beta;beta_dot;h;sin(beta);cos(beta)", "SUCCESS, 46 demonstrations"),
    ("states", "v;gamma;beta;beta_dot;h", "FAIL in 20 iterations"),
]


def run(terms: str, args):
    from fpl_verify.basis import Basis
    from fpl_verify.demonstrator import Demonstrator
    from fpl_verify.expr import parse
    from fpl_verify.files import load_problem
    from fpl_verify.loop import FalsifierVerifier, learn

    problem = load_problem(ROOT / "examples" / "ducted_fan.json")
    syms = {s.name: s for s in problem.states}
    basis = Basis(problem.states, tuple(parse(t, syms) for t in terms.split(";")), 2, True)
    t0 = time.perf_counter()
    r = learn(problem, basis, demonstrator=Demonstrator(problem),
              verifier=FalsifierVerifier(samples=args.samples, searches=args.searches,
                                         iterations=args.iterations),
              seed=args.seed, max_iterations=args.max_iter,
              report=(lambda m: print("  " + m, flush=True)) if args.verbose else None)
    return problem, basis, r, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=10**6)
    ap.add_argument("--searches", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-iter", type=int, default=300)
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--output", default=str(HERE / "results" / "ducted_fan.md"))
    args = ap.parse_args()
    rows = []
    for name, terms, paper in CASES:
        print(f"case {name}: terms {terms}", flush=True)
        problem, basis, r, total = run(terms, args)
        t = r.totals()
        rows.append({"case": name, "terms": terms, "K": problem.m * basis.size,
                     "outcome": r.outcome, "reason": r.reason, "iterations": len(r.iterations),
                     "demonstrations": len(r.samples), "total_s": total,
                     "falsify_s": t["seconds_verifier"],
                     "witness_s": t["seconds_witness"] + t["seconds_initial"], "paper": paper})
        print(f"  -> {r.outcome}: {len(r.iterations)} iterations, {len(r.samples)} demonstrations, "
              f"{total:.1f} s", flush=True)
    lines = ["# Case study II: the ducted fan", "",
             f"Horizon T = {problem.horizon:g} s; integration step calibrated per candidate (from "
             f"delta/4 = {problem.mpc.step / 4:g} s, halved while sampled outcomes change); lambda = "
             f"{problem.learning.lam}; falsifier per candidate: {args.samples} simulations, "
             f"{args.searches} searches, {args.iterations} adversarial iterations; seed {args.seed}. "
             "The aerodynamic constants are calibrated, not the published ones.",
             f"Command: `.venv/bin/python benchmarks/ducted_fan.py --samples {args.samples} "
             f"--seed {args.seed}`", "",
             "| terms | K | outcome | #itr | demos | wit. gen. s | fals. s | total s | paper |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"{{{r['terms'].replace(';', ', ')}}} | {r['K']} | {r['outcome']} | "
                     f"{r['iterations']} | {r['demonstrations']} | {r['witness_s']:.1f} | "
                     f"{r['falsify_s']:.1f} | {r['total_s']:.1f} | {r['paper']} |")
    lines += ["", "Outcome reasons:"] + [f"- {r['case']}: {r['reason']}" for r in rows]
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")
    print(out.read_text())


if __name__ == "__main__":
    main()
