"""fpl-verify export-smt2 POLICY [--certificate C] -o DIR: every obligation query as SMT-LIB2."""

from __future__ import annotations

import json

HELP = ("write each certificate obligation's queries as .smt2 files (for z3, cvc5, the dreal "
        "command line), with an index.json")


def configure(p) -> None:
    p.add_argument("policy", nargs="?", help="policy JSON file (optional with --certificate)")
    p.add_argument("--certificate", default=None,
                   help="export this certificate's obligations (else a candidate is "
                        "synthesised by sampling, without a solver)")
    p.add_argument("--lyapunov", default=None, metavar="EXPR", help="use this V instead")
    p.add_argument("-o", "--output", required=True, help="directory to write")
    p.add_argument("--logic", default=None, help="SMT-LIB logic (default: chosen per query)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the index on stdout")


def run(args) -> int:
    from .. import api
    from ..errors import EXIT_INCONCLUSIVE, Inconclusive

    try:
        index = api.export_smt2(args.policy, args.output, certificate=args.certificate,
                                lyapunov=args.lyapunov, logic=args.logic, seed=args.seed)
    except Inconclusive as exc:
        print(exc)
        return EXIT_INCONCLUSIVE
    refused = index.pop("refused")
    k = sum("file" in q for q in index["queries"])
    if args.json:
        print(json.dumps(index))
    else:
        from pathlib import Path

        print(f"wrote {k} SMT-LIB2 queries to {Path(args.output)} (index.json lists them; every one "
              "must be unsat)")
    if refused:
        print(f"not exported ({len(refused)}): {', '.join(refused)}: a constant beyond the "
              "double range (see index.json)")
        return EXIT_INCONCLUSIVE
    return 0
