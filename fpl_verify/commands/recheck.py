"""fpl-verify recheck DIR|FILES: re-prove every certificate from its files alone."""

from __future__ import annotations

import json

HELP = ("re-check certificate files (no synthesis): one line per certificate, exit 0 if all "
        "are VERIFIED (1 a proof broke, 3 refused: files changed, 4 solver failure)")


def configure(p) -> None:
    p.add_argument("targets", nargs="+", help="certificate files or directories of them")
    p.add_argument("--backend", default=None, choices=["codac", "z3", "cvc5", "dreal", "ivk"],
                   help="override the backend each certificate records")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds per query of a Lyapunov certificate (default: the "
                        "certificate's), or in total for a reach certificate (default 600)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")


def report(targets, *, backend=None, timeout=None, json_out: bool = False) -> int:
    """Re-check every certificate among ``targets``; the worst exit code."""
    from ..errors import BadInput
    from ..verifier import certificate_files, recheck

    files = certificate_files(targets)
    if not files:
        raise BadInput("no certificate files found in " + ", ".join(map(str, targets)))
    worst = 0
    for f in files:
        r = recheck(f, backend=backend, timeout=timeout)
        worst = max(worst, r.exit_code)
        if json_out:
            print(json.dumps({"certificate": str(f), "verdict": r.verdict,
                              "seconds": round(r.seconds, 3), "reason": r.reason}))
        else:
            print(r.line(), flush=True)
    return worst


def run(args) -> int:
    return report(args.targets, backend=args.backend, timeout=args.timeout, json_out=args.json)
