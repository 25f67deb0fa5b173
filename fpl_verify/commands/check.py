"""fpl-verify check POLICY: the falsifier, then the formal verifier (a Lyapunov certificate).

``fpl-verify check --certificate proof.json`` (no POLICY) re-checks a certificate file
from the files alone, like ``fpl-verify recheck``.
"""

from __future__ import annotations

import json

HELP = ("falsify, then prove a policy with a Lyapunov certificate (exit 0 VERIFIED, "
        "1 FALSIFIED, 2 LIKELY CORRECT/UNKNOWN, 3 bad input, 4 solver error)")


def configure(p) -> None:
    p.add_argument("policy", nargs="?", help="policy JSON file (omit to re-check --certificate)")
    p.add_argument("--backend", default=None,
                   choices=["auto", "codac", "z3", "cvc5", "dreal", "ivk"],
                   help="formal backend (default auto: ivk, codac where ivk refuses; with "
                        "--certificate alone, as recheck chooses)")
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
    p.add_argument("--method", default="lyapunov", choices=["lyapunov", "reach", "composite"],
                   help="lyapunov: a certificate V proved by --backend (default); reach: "
                        "validated flowpipes (codac intervals) from a cover of I into G; "
                        "composite: a region of attraction around the equilibrium (ivk) and "
                        "flowpipes from a cover of I into it (budget --reach-seconds)")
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
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the reach method's cells on this Dask scheduler "
                        "(tcp://HOST:PORT; default: $FPL_VERIFY_SCHEDULER, else local processes)")
    p.add_argument("--confirm", type=int, default=200, metavar="N",
                   help="after a VERIFIED, simulate the closed loop independently (scipy, "
                        "tight tolerances) from the corners of I and N random states; a "
                        "contradiction is an internal error, exit 4 (default 200; -1 skips)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--progress", action="store_true",
                   help="progress on stderr even with --json")


def _check_args(args) -> None:
    from ..api import check_settings

    check_settings(delta=args.delta, timeout=args.timeout, rounds=args.rounds,
                   reach_seconds=args.reach_seconds, reach_step=args.reach_step,
                   reach_boxes=args.reach_boxes, workers=args.workers, confirm=args.confirm,
                   samples=args.samples, searches=args.searches, iterations=args.iterations,
                   seed=args.seed, spell=lambda name: "--" + name.replace("_", "-"))


def run(args) -> int:
    from .. import api
    from ..errors import BadInput, InternalError, SolverTimeout

    _check_args(args)
    if args.policy is None:
        if not args.certificate:
            raise BadInput("give a POLICY file, or --certificate FILE to re-check a proof")
        from .recheck import report

        return report([args.certificate], backend=args.backend, json_out=args.json,
                      confirm=args.confirm)
    try:
        v = api.check(args.policy, backend=args.backend or "auto", delta=args.delta,
                      timeout=args.timeout, lyapunov=args.lyapunov, samples=args.samples,
                      searches=args.searches, iterations=args.iterations, rounds=args.rounds,
                      method=args.method, reach_seconds=args.reach_seconds,
                      reach_step=args.reach_step, reach_boxes=args.reach_boxes,
                      workers=args.workers, confirm=args.confirm, seed=args.seed,
                      certificate=args.certificate, reach_engine=args.reach_engine,
                      progress=not args.quiet and (args.progress or not args.json))
    except (SolverTimeout, InternalError) as exc:  # no verdict: exit 4, said on stdout
        if not isinstance(exc.result, api.Verdict):
            raise
        v = exc.result
    if args.json:
        print(json.dumps({"policy": args.policy} | v.to_json()))
    else:
        print(v.summary())
    return v.exit_code


def bind_certificate(cert, policy_path, cert_path, policy):
    """The certificate with the policy's path (relative to the certificate) and hashes."""
    from ..api import bind_certificate

    return bind_certificate(cert, policy_path, cert_path, policy)
