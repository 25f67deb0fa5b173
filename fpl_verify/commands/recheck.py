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


def report(targets, *, backend=None, timeout=None, json_out: bool = False,
           confirm: int = 64) -> int:
    """Re-check every certificate among ``targets``; the worst exit code. A VERIFIED is
    confirmed by an independent simulation (``confirm`` random states besides I's
    corners; -1 skips): a contradiction is reported as CONTRADICTED, exit 4."""
    from ..errors import BadInput
    from ..verifier import certificate_files, recheck

    files = certificate_files(targets)
    if not files:
        raise BadInput("no certificate files found in " + ", ".join(map(str, targets)))
    worst = 0
    for f in files:
        r = recheck(f, backend=backend, timeout=timeout)
        if r.verdict == "VERIFIED" and confirm >= 0:
            r = _confirmed(r, f, confirm)
        worst = max(worst, r.exit_code)
        if json_out:
            print(json.dumps({"certificate": str(f), "verdict": r.verdict,
                              "seconds": round(r.seconds, 3), "reason": r.reason}))
        else:
            print(r.line(), flush=True)
    return worst


def _confirmed(r, path, states: int):
    """The recheck result, with the simulation's confirmation (or contradiction) added."""
    import time
    from dataclasses import replace

    from ..crosscheck import CONTRADICTED, crosscheck
    from ..verifier import certified_policy

    t0 = time.perf_counter()
    result = crosscheck(certified_policy(path), random_states=states)
    seconds = r.seconds + time.perf_counter() - t0
    if result.ok:
        return replace(r, seconds=seconds, reason=f"{r.reason}; confirmed by simulation: "
                       f"{result.traces} traces" if r.reason else
                       f"confirmed by simulation: {result.traces} traces")
    return replace(r, verdict=CONTRADICTED, seconds=seconds,
                   reason="the proof re-checks, but an independent simulation contradicts it "
                          f"({result.summary()}): a bug in fpl-verify")


def run(args) -> int:
    if args.confirm < -1:
        from ..errors import BadInput

        raise BadInput("--confirm must be -1 (skip) or a number of random states")
    return report(args.targets, backend=args.backend, timeout=args.timeout, json_out=args.json,
                  confirm=args.confirm)
