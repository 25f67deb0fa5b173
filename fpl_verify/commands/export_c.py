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
    from pathlib import Path

    from ..errors import BadInput
    from ..export_c import NotPrintable, c_source, header_source
    from ..files import load_policy

    policy = load_policy(args.policy)
    out = Path(args.output)
    header = Path(args.header) if args.header else out.with_suffix(".h")
    if header == out:
        raise BadInput(f"the header would overwrite the C file {out}: give -o FILE.c")
    try:
        src = c_source(policy, source_note=Path(args.policy).name)
        hdr = header_source(policy)
    except NotPrintable as exc:
        raise BadInput(f"{args.policy}: the basis cannot be written as C: {exc}") from None
    try:
        out.write_text(src)
        header.write_text(hdr)
    except OSError as exc:
        raise BadInput(f"cannot write {exc.filename}: {exc.strerror}") from None
    p = policy.problem
    if args.json:
        print(json.dumps({"c": str(out), "header": str(header), "n": p.n, "m": p.m,
                          "K": policy.basis.size, "function": "policy"}))
    else:
        print(f"wrote {out} and {header}: void policy(const double x[{p.n}], double u[{p.m}]) "
              f"({policy.basis.size} basis monomials per input); compile with -std=c99 ... -lm")
    return 0
