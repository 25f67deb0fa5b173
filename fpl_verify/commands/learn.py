"""fpl-verify learn PROBLEM -o policy.json: the counterexample-guided loop (or the baseline)."""

from __future__ import annotations

import json
import sys

HELP = ("learn a policy from the MPC demonstrator (counterexample-guided; "
        "exit 0 SUCCESS, 2 FAIL or budget, 1 regression falsified)")


def configure(p) -> None:
    p.add_argument("problem", help="problem JSON file")
    p.add_argument("-o", "--output", required=True, help="policy file to write")
    p.add_argument("--basis", default=None,
                   help="'affine', 'linear', or omit for the problem's own basis")
    p.add_argument("--terms", default=None,
                   help="basis terms, ';'-separated expressions over the states, e.g. 'v;gamma;sin(beta)'")
    p.add_argument("--degree", type=int, default=None, help="monomial degree of --terms (default 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-iter", type=int, default=200, help="iteration budget (default 200)")
    p.add_argument("--max-seconds", type=float, default=float("inf"), help="time budget")
    p.add_argument("--samples", type=int, default=10**6,
                   help="falsifier random simulations per candidate (default 10^6)")
    p.add_argument("--searches", type=int, default=8, help="adversarial searches per candidate")
    p.add_argument("--iterations", type=int, default=1000, help="adversarial iterations in total")
    p.add_argument("--lam", type=float, default=None, help="lambda of U_lambda (default: problem's)")
    p.add_argument("--verifier", choices=["falsifier", "formal", "composite"],
                   default="falsifier", help="composite: Omega and flowpipes into it; the "
                   "unproven cells of I are the witness states (300 s per candidate)")
    p.add_argument("--backend", default="auto", help="formal verifier backend (default auto)")
    p.add_argument("--method", choices=["cegis", "regression"], default="cegis")
    p.add_argument("--traces", type=int, default=100, help="MPC traces for --method regression")
    p.add_argument("--checkpoint", default=None, help="checkpoint file (default OUTPUT.ckpt.json)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def run(args) -> int:
    from .. import api
    from ..files import save_policy

    checkpoint = args.checkpoint or f"{args.output}.ckpt.json"
    try:
        r = api.learn(args.problem, basis=args.basis, terms=args.terms, degree=args.degree,
                      seed=args.seed, max_iterations=args.max_iter,
                      max_seconds=args.max_seconds, samples=args.samples,
                      searches=args.searches, iterations=args.iterations, lam=args.lam,
                      verifier=args.verifier, backend=args.backend, method=args.method,
                      traces=args.traces, checkpoint=checkpoint, resume=args.resume,
                      progress=not args.quiet)
    except KeyboardInterrupt:
        if args.method == "regression":
            raise
        print(f"interrupted: finished iterations are in {checkpoint}; continue with\n"
              f"  fpl-verify learn {args.problem} -o {args.output} --seed {args.seed} --resume",
              file=sys.stderr)
        return 130
    summary = r.to_json()
    if r.policy is not None:
        save_policy(r.policy, args.output, problem_ref=args.problem)
        summary["policy"] = args.output
    x_e = r.equilibrium_outside_goal
    if x_e is not None and not args.json:
        print("note: the closed loop settles at " + ", ".join(f"{v:.4g}" for v in x_e) +
              ", outside G: its traces reach G only in passing, and no Lyapunov "
              "certificate can prove it (check --method reach, or learn again with "
              "another --seed)", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    elif r.method == "regression":
        print(r.summary())
    else:
        totals = r.totals
        print(r.summary())
        print(f"{len(r.iterations)} iterations, {len(r.samples)} demonstrations, {r.seconds:.1f} s "
              f"(learner {totals['seconds_learner']:.1f} s, verifier {totals['seconds_verifier']:.1f} s,"
              f" witnesses {totals['seconds_witness']:.1f} s)" + (f"; wrote {args.output}"
                                                                  if r.policy is not None else ""))
    return r.exit_code
