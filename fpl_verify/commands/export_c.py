"""fpl-verify export-c POLICY -o policy.c: the policy as a self-contained C99 function."""

from __future__ import annotations

import json

HELP = ("write the policy as self-contained C99, void policy(const double x[n], double u[m]) "
        "(basis terms, parameters printed to round-trip exactly, saturation), plus a header")


def configure(p) -> None:
    p.add_argument("policy", help="a policy JSON file")
    p.add_argument("-o", "--output", required=True, metavar="POLICY.c",
                   help="the C file to write; the header goes next to it (.h)")
    p.add_argument("--header", default=None, metavar="POLICY.h",
                   help="where to write the header (default: OUTPUT with .h)")
    p.add_argument("--json", action="store_true", help="print what was written")


def run(args) -> int:
    from .. import api
    from ..files import load_policy

    policy = load_policy(args.policy)
    out, header = api.export_c(args.policy, args.output, header=args.header)
    p = policy.problem
    if args.json:
        print(json.dumps({"c": str(out), "header": str(header), "n": p.n, "m": p.m,
                          "K": policy.basis.size, "function": "policy"}))
    else:
        print(f"wrote {out} and {header}: void policy(const double x[{p.n}], double u[{p.m}]) "
              f"({policy.basis.size} basis monomials per input); compile with -std=c99 ... -lm")
    return 0
