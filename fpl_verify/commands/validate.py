"""fpl-verify validate FILE: check a problem, policy or certificate file."""

from __future__ import annotations

import json

HELP = "check a problem or policy file (schema, grammar, dimensions, sets) and compile it"


def configure(p) -> None:
    p.add_argument("file", help="a problem or policy JSON file")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")


def run(args) -> int:
    from .. import api

    summary = api.validate(args.file)
    kind = summary["kind"]
    if args.json:
        print(json.dumps(summary))
    elif kind == "reach certificate":
        print(f"{args.file}: valid reach certificate: a cover of I by {summary['leaves']} "
              "boxes (re-check it with fpl-verify recheck)")
    elif kind == "composite certificate":
        print(f"{args.file}: valid composite certificate: Omega = {{V <= {summary['level']:.4g}}}"
              f" and a cover of I by {summary['leaves']} boxes (re-check it with fpl-verify "
              "recheck)")
    else:
        extra = ""
        if kind != "certificate":
            extra = (f": {summary['name']}, {len(summary['states'])} states, "
                     f"{len(summary['inputs'])} inputs")
            if kind == "policy":
                extra += f", {summary['basis']} basis, {summary['parameters']} parameters"
        print(f"{args.file}: valid {kind}{extra}")
    return 0
