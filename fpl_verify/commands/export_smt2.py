"""fpl-verify export-smt2 POLICY [--certificate C] -o DIR: every obligation query as SMT-LIB2."""

from __future__ import annotations

import json
import re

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


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "query"


def run(args) -> int:
    from pathlib import Path

    from ..certificate import load_certificate, policy_obligations
    from ..errors import EXIT_INCONCLUSIVE, BadInput
    from ..expr import to_text
    from ..files import load_policy, sha256_file, write_json_atomic
    from ..solvers.base import OutOfDoubleRange
    from ..solvers.smtlib import to_smt2
    from ..verifier import load_bound, synthesize_candidate

    if args.certificate and args.policy is None:
        cert, policy = load_bound(args.certificate)
    elif args.policy is None:
        raise BadInput("give a POLICY file and/or --certificate FILE")
    else:
        policy = load_policy(args.policy)
        if args.certificate:
            cert = load_certificate(args.certificate)
            if cert.policy_sha256 and cert.policy_sha256 != sha256_file(args.policy):
                raise BadInput(f"the certificate {args.certificate} is not for this policy file "
                               "(its sha256 differs): the proof must be regenerated")
        else:
            cert = synthesize_candidate(policy, V=args.lyapunov, seed=args.seed)
            if isinstance(cert, str):
                print(f"no certificate candidate to export: {cert}")
                return EXIT_INCONCLUSIVE
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    index = {"format": "fpl-verify/smt2-index/1", "V": to_text(cert.V), "c_in": cert.c_in,
             "c_out": cert.c_out, "eps": cert.eps, "box": {"lo": list(cert.box.lo),
                                                            "hi": list(cert.box.hi)},
             "queries": []}
    k = 0
    refused: list[str] = []
    for ob in policy_obligations(cert, policy):
        if ob.for_shell:  # the exported decrease queries are in state coordinates
            continue
        entry = {"kind": ob.kind, "name": ob.name}
        if ob.query is None:
            entry.update(decided=ob.decided, note=ob.note)
        else:
            try:
                text = to_smt2(ob.query, logic=args.logic)
            except OutOfDoubleRange as exc:
                entry["refused"] = str(exc)
                refused.append(ob.name)
                index["queries"].append(entry)
                continue
            k += 1
            fname = f"{k:03d}_{_safe(ob.name)[:100]}.smt2"
            header = (f"; fpl-verify obligation {ob.name} ({ob.kind}): must be unsat\n"
                      f"; policy {args.policy or cert.policy_path}\n")
            (out / fname).write_text(header + text)
            entry["file"] = fname
        index["queries"].append(entry)
    write_json_atomic(out / "index.json", index)
    if args.json:
        print(json.dumps(index))
    else:
        print(f"wrote {k} SMT-LIB2 queries to {out} (index.json lists them; every one must be "
              "unsat)")
    if refused:
        print(f"not exported ({len(refused)}): {', '.join(refused)}: a constant beyond the "
              "double range (see index.json)")
        return EXIT_INCONCLUSIVE
    return 0
