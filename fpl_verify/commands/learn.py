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
    p.add_argument("--backend", default="codac", help="formal verifier backend")
    p.add_argument("--method", choices=["cegis", "regression"], default="cegis")
    p.add_argument("--traces", type=int, default=100, help="MPC traces for --method regression")
    p.add_argument("--checkpoint", default=None, help="checkpoint file (default OUTPUT.ckpt.json)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def _basis(problem, spec, terms=None, degree=None):
    from ..basis import Basis
    from ..errors import BadInput

    if terms is not None:
        from ..expr import parse

        syms = {s.name: s for s in problem.states} | dict(problem.constants)
        parsed = []
        for i, text in enumerate(t for t in terms.split(";") if t.strip()):
            try:
                parsed.append(parse(text, syms))
            except BadInput as exc:
                raise BadInput(f"--terms item {i + 1} ({text.strip()!r}): {exc}") from None
        return Basis(problem.states, tuple(parsed), degree or 1, spec != "linear")
    if degree is not None:
        raise BadInput("--degree needs --terms")
    if spec == "affine":
        return Basis.affine(problem)
    if spec == "linear":
        return Basis.linear(problem)
    if spec is None:
        return Basis.default(problem)
    raise BadInput(f"--basis must be 'affine' or 'linear', got {spec!r}")


def _versions() -> dict:
    import casadi
    import numpy
    import scipy

    return {"casadi": casadi.__version__, "numpy": numpy.__version__, "scipy": scipy.__version__}


def run(args) -> int:
    from pathlib import Path

    from ..demonstrator import Demonstrator
    from ..files import load_problem, save_policy
    from ..loop import SUCCESS, FalsifierVerifier, learn

    problem = load_problem(args.problem)
    basis = _basis(problem, args.basis, args.terms, args.degree)
    say = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    demonstrator = Demonstrator(problem, lam=args.lam)
    falsifier = FalsifierVerifier(samples=args.samples, searches=args.searches,
                                  iterations=args.iterations, progress=False)
    if args.method == "regression":
        return _regression(args, problem, basis, demonstrator, falsifier, say)
    verifier = falsifier
    if args.verifier == "formal":
        from ..verifier import FormalLoopVerifier

        verifier = FormalLoopVerifier(backend=args.backend, falsifier=falsifier)
    elif args.verifier == "composite":
        from ..proving.composite import CompositeLoopVerifier

        verifier = CompositeLoopVerifier(falsifier=falsifier)
    checkpoint = Path(args.checkpoint or f"{args.output}.ckpt.json")
    settings = {"samples": args.samples, "searches": args.searches, "verifier": args.verifier,
                "lambda": demonstrator.lam}
    say(f"learning {problem.name}: {basis.describe()} basis, K = {problem.m * basis.size}, "
        f"lambda = {demonstrator.lam}, verifier = {args.verifier}; checkpoint {checkpoint}")
    try:
        r = learn(problem, basis, demonstrator=demonstrator, verifier=verifier, seed=args.seed,
                  max_iterations=args.max_iter, max_seconds=args.max_seconds,
                  checkpoint=checkpoint, resume=args.resume, report=say, settings=settings)
    except KeyboardInterrupt:
        print(f"interrupted: finished iterations are in {checkpoint}; continue with\n"
              f"  fpl-verify learn {args.problem} -o {args.output} --seed {args.seed} --resume",
              file=sys.stderr)
        return 130
    totals = r.totals()
    summary = {
        "outcome": r.outcome, "reason": r.reason, "iterations": len(r.iterations),
        "demonstrations": len(r.samples), "seconds": round(r.seconds, 3),
        **{k: round(v, 3) for k, v in totals.items()},
    }
    if r.policy is not None:
        learning = {
            "outcome": r.outcome, "reason": r.reason, "lambda": demonstrator.lam,
            "verifier": args.verifier, "dataset": [s.__dict__ for s in r.samples],
            "iterations": [s.__dict__ for s in r.iterations], "seconds": r.seconds,
            "solvers": _versions() | {"demonstrator": str(getattr(demonstrator, "solver", "?"))},
        }
        policy = type(r.policy)(r.policy.problem, r.policy.basis, r.policy.theta,
                                dict(r.policy.provenance) | {"outcome": r.outcome}, learning)
        save_policy(policy, args.output, problem_ref=args.problem)
        summary["policy"] = args.output
    # what a SUCCESS established, said once: with the formal verifier the reason is its
    # "VERIFIED by ...: ... within T ... (proves G within ... s, the horizon T is ... s)"
    success = "SUCCESS" if args.verifier in ("formal", "composite") else \
        "SUCCESS: likely correct (the falsifier found no counterexample)"
    verdict = {"SUCCESS": success, "FAIL": "FAIL", "BUDGET": "STOPPED"}[r.outcome]
    if r.outcome == SUCCESS and r.policy is not None:
        from ..verifier import settles_outside_goal

        x_e = settles_outside_goal(r.policy)
        summary["equilibrium_outside_goal"] = None if x_e is None else [float(v) for v in x_e]
        if x_e is not None and not args.json:
            print("note: the closed loop settles at " + ", ".join(f"{v:.4g}" for v in x_e) +
                  ", outside G: its traces reach G only in passing, and no Lyapunov "
                  "certificate can prove it (check --method reach, or learn again with "
                  "another --seed)", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{verdict}: {r.reason}")
        print(f"{len(r.iterations)} iterations, {len(r.samples)} demonstrations, {r.seconds:.1f} s "
              f"(learner {totals['seconds_learner']:.1f} s, verifier {totals['seconds_verifier']:.1f} s,"
              f" witnesses {totals['seconds_witness']:.1f} s)" + (f"; wrote {args.output}"
                                                                  if r.policy is not None else ""))
    return 0 if r.outcome == SUCCESS else 2


def _regression(args, problem, basis, demonstrator, falsifier, say) -> int:
    from ..files import save_policy
    from ..regression import fit_regression

    fit = fit_regression(problem, basis, demonstrator, traces=args.traces, seed=args.seed, report=say)
    verdict = falsifier(fit.policy, seed=args.seed)
    save_policy(fit.policy, args.output, problem_ref=args.problem)
    summary = {"method": "regression", "traces": fit.traces, "pairs": fit.pairs,
               "rms_residual": fit.residual, "falsified": not verdict.accepted,
               "falsifier": verdict.summary, "policy": args.output}
    if args.json:
        print(json.dumps(summary))
    else:
        state = "FALSIFIED" if not verdict.accepted else "likely correct"
        print(f"regression on {fit.pairs} pairs from {fit.traces} MPC traces "
              f"(RMS residual {fit.residual:.3g}): {state}: {verdict.summary}")
    return 1 if not verdict.accepted else 0
