"""fpl-verify check POLICY: the falsifier, then the formal verifier (a Lyapunov certificate).

``fpl-verify check --certificate proof.json`` (no POLICY) re-checks a certificate file
from the files alone, like ``fpl-verify recheck``.
"""

from __future__ import annotations

import json
import sys

HELP = ("falsify, then prove a policy with a Lyapunov certificate (exit 0 VERIFIED, "
        "1 FALSIFIED, 2 LIKELY CORRECT/UNKNOWN, 3 bad input, 4 solver error)")


def configure(p) -> None:
    p.add_argument("policy", nargs="?", help="policy JSON file (omit to re-check --certificate)")
    p.add_argument("--backend", default="codac", choices=["codac", "z3", "cvc5", "dreal", "ivk"],
                   help="formal backend (default codac)")
    p.add_argument("--delta", type=float, default=1e-3,
                   help="box width of the interval search / dReal's delta (default 1e-3)")
    p.add_argument("--timeout", type=float, default=300.0,
                   help="seconds per solver query (default 300)")
    p.add_argument("--certificate", default=None,
                   help="with POLICY: write the certificate here when VERIFIED; "
                        "without: re-check this certificate file")
    p.add_argument("--lyapunov", default=None, metavar="EXPR",
                   help="use this V (file grammar, over the states) instead of synthesis")
    p.add_argument("--samples", type=int, default=10**5,
                   help="falsifier random simulations (default 10^5; 0 with --searches 0 "
                        "skips the falsifier)")
    p.add_argument("--searches", type=int, default=8, help="falsifier adversarial searches")
    p.add_argument("--iterations", type=int, default=1000,
                   help="falsifier adversarial iterations in total")
    p.add_argument("--rounds", type=int, default=4,
                   help="candidate certificates sent to the backend at most (default 4)")
    p.add_argument("--method", default="lyapunov", choices=["lyapunov", "reach"],
                   help="lyapunov: a certificate V proved by --backend (default); reach: "
                        "validated flowpipes (codac intervals) from a cover of I into G")
    p.add_argument("--reach-seconds", type=float, default=600.0,
                   help="time budget of the reach cover search (default 600)")
    p.add_argument("--reach-step", type=float, default=0.02,
                   help="initial integration step of the reach method (default 0.02)")
    p.add_argument("--reach-engine", default="taylor3",
                   choices=["taylor3", "taylor4", "taylor5", "taylor6", "codac"],
                   help="taylor<p>: the compiled validated Taylor integrator of order p "
                        "(default taylor3); codac: the original engine (with --reach-step)")
    p.add_argument("--reach-boxes", type=int, default=4096,
                   help="most boxes in the reach cover of I (default 4096)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes for the reach method (default: the cores, at most 4)")
    p.add_argument("--confirm", type=int, default=200, metavar="N",
                   help="after a VERIFIED, simulate the closed loop independently (scipy, "
                        "tight tolerances) from the corners of I and N random states; a "
                        "contradiction is an internal error, exit 4 (default 200; -1 skips)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def _check_args(args) -> None:
    import math

    from ..errors import BadInput

    if not (args.delta > 0 and math.isfinite(args.delta)):
        raise BadInput(f"--delta must be a positive number, got {args.delta}")
    if not (args.timeout > 0 and math.isfinite(args.timeout)):
        raise BadInput(f"--timeout must be a positive number, got {args.timeout}")
    if args.rounds < 1:
        raise BadInput("--rounds must be at least 1")
    if not (args.reach_seconds > 0 and math.isfinite(args.reach_seconds)):
        raise BadInput(f"--reach-seconds must be a positive number, got {args.reach_seconds}")
    if not (0 < args.reach_step <= 10 and math.isfinite(args.reach_step)):
        raise BadInput(f"--reach-step must be in (0, 10], got {args.reach_step}")
    if args.reach_boxes < 1 or (args.workers is not None and args.workers < 1):
        raise BadInput("--reach-boxes and --workers must be at least 1")
    if args.confirm < -1:
        raise BadInput("--confirm must be -1 (skip) or a number of random states")
    if args.samples < 0 or args.searches < 0 or args.iterations < 0 or args.seed < 0:
        raise BadInput("--samples, --searches, --iterations and --seed must be non-negative")


def run(args) -> int:
    from ..errors import EXIT_COUNTEREXAMPLE, EXIT_INCONCLUSIVE, EXIT_OK, EXIT_SOLVER_ERROR, BadInput

    _check_args(args)
    if args.policy is None:
        if not args.certificate:
            raise BadInput("give a POLICY file, or --certificate FILE to re-check a proof")
        from .recheck import report

        return report([args.certificate], json_out=args.json, confirm=args.confirm)

    from pathlib import Path

    from ..files import load_policy
    from ..verifier import VERIFIED, verify

    policy = load_policy(args.policy)
    say = (lambda s: None) if (args.quiet or args.json) else \
        (lambda s: print(s, file=sys.stderr, flush=True))
    out: dict = {"policy": args.policy}

    falsified = None
    if args.samples or args.searches:
        from ..falsifier import falsify

        say(f"falsifier: {args.samples} simulations, {args.searches} searches")
        fr = falsify(policy, samples=args.samples, searches=args.searches,
                     iterations=args.iterations, seed=args.seed,
                     progress=not (args.quiet or args.json))
        out["falsifier"] = fr.to_json()
        falsified = fr.found
        if fr.found:
            cx = fr.counterexample
            out.update(verdict="FALSIFIED", x0=[float(v) for v in cx.x0], reason=cx.reason)
            if args.json:
                print(json.dumps(out))
            else:
                print(f"FALSIFIED: {fr.summary()}")
            return EXIT_COUNTEREXAMPLE
        say(f"falsifier: {fr.summary()}")

    if args.method == "reach":
        return _reach(args, policy, out, falsified, say)
    say(f"formal verifier: backend {args.backend}, delta {args.delta:g}")
    r = verify(policy, backend=args.backend, delta=args.delta, timeout=args.timeout,
               V=args.lyapunov, rounds=args.rounds, seed=args.seed, log=say)
    out["formal"] = r.to_json()
    if r.verdict == VERIFIED and _contradicted(args, policy, out, say):
        return _report_contradiction(args, out)
    if r.verdict == VERIFIED:
        code, verdict = EXIT_OK, VERIFIED
        if args.certificate:
            cert = bind_certificate(r.certificate, Path(args.policy), Path(args.certificate),
                                    policy)
            cert.save(args.certificate)
            out["certificate"] = args.certificate
            say(f"certificate written to {args.certificate}")
        text = r.summary()
    elif _timeouts(r):
        # A solver that ran out of time is a solver failure (exit 4), never a verdict.
        verdict, code = "SOLVER TIMEOUT", EXIT_SOLVER_ERROR
        text = (f"{verdict}: {_timeouts(r)[0]} (the formal verifier gives no verdict; raise "
                "--timeout or try another --backend)")
    else:
        verdict = "LIKELY CORRECT" if falsified is False else "UNKNOWN"
        code = EXIT_INCONCLUSIVE
        why = f"formal verifier {r.verdict}: {r.reason}"
        text = f"{verdict}: " + ("the falsifier found no counterexample; " if falsified is False
                                 else "") + why
    out.update(verdict=verdict, reason=r.reason)
    if args.json:
        print(json.dumps(out))
    else:
        print(text)
    return code


def _reach(args, policy, out: dict, falsified, say) -> int:
    """The reach method: a cover of I by validated flowpipes (fpl_verify.reach)."""
    from pathlib import Path

    from .. import reach
    from ..errors import EXIT_INCONCLUSIVE, EXIT_OK
    from ..files import write_json_atomic

    settings = reach.ReachSettings(step=args.reach_step)
    say(f"reach: validated flowpipes from a cover of I (step {args.reach_step:g}, budget "
        f"{args.reach_seconds:g} s, at most {args.reach_boxes} boxes)")
    r = reach.prove(policy, settings=settings, max_seconds=args.reach_seconds,
                    max_leaves=args.reach_boxes, workers=args.workers, progress=say,
                    engine=args.reach_engine)
    out["reach"] = {"verdict": r.verdict, "reason": r.reason, "seconds": round(r.seconds, 3),
                    "proved_fraction": r.proved_fraction,
                    "boxes": len(r.cover.leaves) if r.cover else None,
                    "reach_time": r.reach_time}
    if r.verdict == reach.VERIFIED and _contradicted(args, policy, out, say):
        return _report_contradiction(args, out)
    if r.verdict == reach.VERIFIED:
        code, verdict = EXIT_OK, "VERIFIED"
        text = (f"VERIFIED: every trace from I reaches G within T without leaving X "
                f"({reach.time_text(r.reach_time, policy.problem.horizon)}; validated "
                f"flowpipes from {len(r.cover.leaves)} boxes covering I, {r.seconds:.1f} s)")
        if args.certificate:
            d = reach.certificate_dict(r, policy, Path(args.policy), Path(args.certificate))
            write_json_atomic(args.certificate, d)
            out["certificate"] = args.certificate
            say(f"certificate written to {args.certificate}")
        reason = ""
    else:
        verdict = "LIKELY CORRECT" if falsified is False else "UNKNOWN"
        code = EXIT_INCONCLUSIVE
        reason = f"reach {r.verdict}: {r.reason}"
        text = f"{verdict}: " + ("the falsifier found no counterexample; " if falsified is False
                                 else "") + reason
    out.update(verdict=verdict, reason=reason)
    if args.json:
        print(json.dumps(out))
    else:
        print(text)
    return code


def _contradicted(args, policy, out: dict, say) -> bool:
    """Confirm a VERIFIED the boring way (fpl_verify.crosscheck); True if contradicted."""
    from ..crosscheck import confirm

    if args.confirm >= 0:
        say(f"confirming by simulation: the corners of I and {args.confirm} random states")
    result = confirm(policy, args.confirm, seed=args.seed)
    if result is None:
        return False
    out["confirmation"] = result.summary()
    if result.ok:
        say(f"confirmed: {result.summary()}")
    return not result.ok


def _report_contradiction(args, out: dict) -> int:
    from ..crosscheck import CONTRADICTED
    from ..errors import EXIT_SOLVER_ERROR

    text = out["confirmation"]
    out.update(verdict=CONTRADICTED, reason=text)
    if args.json:
        print(json.dumps(out))
    else:
        print("INTERNAL ERROR: the prover said VERIFIED, but an independent simulation "
              f"contradicts it ({text}); no certificate was written")
    return EXIT_SOLVER_ERROR


def _timeouts(result) -> list[str]:
    """'obligation: reason' for every obligation a backend left unanswered for lack of time."""
    out = []
    for attempt in result.attempts:
        cert = attempt.certificate
        for ob in (cert.results if cert is not None else ()):
            if ob.status == "unknown" and "timeout" in ob.reason:
                out.append(f"{ob.name}: {ob.reason}")
    return out


def bind_certificate(cert, policy_path, cert_path, policy):
    """The certificate with the policy's path (relative to the certificate) and hashes."""
    import os

    from ..files import problem_to_dict, sha256_file, sha256_json

    rel = os.path.relpath(policy_path.resolve(), cert_path.resolve().parent)
    return cert.bound_to(rel, sha256_file(policy_path),
                         sha256_json(problem_to_dict(policy.problem)))
