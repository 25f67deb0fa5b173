"""fpl-verify recheck DIR|FILES: re-prove every certificate from its files alone."""

from __future__ import annotations

import json

HELP = ("re-check certificate files (no synthesis): one line per certificate, exit 0 if all "
        "are VERIFIED (1 a proof broke, 3 refused: files changed, 4 solver failure)")


def configure(p) -> None:
    p.add_argument("targets", nargs="+", help="certificate files or directories of them")
    p.add_argument("--backend", default=None,
                   choices=["auto", "codac", "z3", "cvc5", "dreal", "ivk"],
                   help="the backend (default: auto for a certificate proved by auto, ivk "
                        "or codac; otherwise the one it records)")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds per query of a Lyapunov certificate (default: the "
                        "certificate's), or in total for a reach certificate (default 600)")
    p.add_argument("--confirm", type=int, default=64, metavar="N",
                   help="after a VERIFIED, simulate the closed loop independently from the "
                        "corners of I and N random states; a contradiction is exit 4 "
                        "(default 64; -1 skips)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="re-integrate a reach certificate's leaves on this Dask scheduler "
                        "(tcp://HOST:PORT; default: $FPL_VERIFY_SCHEDULER, else local processes)")


def report(targets, *, backend=None, timeout=None, json_out: bool = False,
           confirm: int = 64) -> int:
    """Re-check every certificate among ``targets`` (api.recheck_each), one line each as
    it is done; the worst exit code. A VERIFIED is confirmed by an independent simulation
    (``confirm`` random states besides I's corners; -1 skips): a contradiction is
    reported as CONTRADICTED, exit 4."""
    from .. import api

    worst = 0
    for r in api.recheck_each(targets, backend=backend, timeout=timeout, confirm=confirm):
        worst = max(worst, r.exit_code)
        if json_out:
            print(json.dumps({"certificate": r.path, "verdict": r.verdict,
                              "seconds": round(r.seconds, 3), "reason": r.reason}))
        else:
            print(r.line(), flush=True)
    return worst


def run(args) -> int:
    if args.confirm < -1:
        from ..errors import BadInput

        raise BadInput("--confirm must be -1 (skip) or a number of random states")
    return report(args.targets, backend=args.backend, timeout=args.timeout, json_out=args.json,
                  confirm=args.confirm)
