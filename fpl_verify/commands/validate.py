"""fpl-verify validate FILE: check a problem, policy or certificate file."""

from __future__ import annotations

import json

HELP = "check a problem or policy file (schema, grammar, dimensions, sets) and compile it"


def configure(p) -> None:
    p.add_argument("file", help="a problem or policy JSON file")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")


def run(args) -> int:
    import numpy as np

    from ..files import load_any

    kind, obj = load_any(args.file)
    if kind == "reach certificate":
        from ..verifier import load_reach_certificate

        f = load_reach_certificate(args.file)
        summary = {"file": args.file, "kind": kind, "leaves": f.leaves,
                   "verdict": f.data.get("verdict")}
        if args.json:
            print(json.dumps(summary))
        else:
            print(f"{args.file}: valid reach certificate: a cover of I by {f.leaves} boxes "
                  f"(re-check it with fpl-verify recheck)")
        return 0
    if kind == "composite certificate":
        from ..proving.composite import load_composite

        f = load_composite(args.file)
        leaves = len(f.data["cover"]["tree"]) // 2 + 1
        summary = {"file": args.file, "kind": kind, "leaves": leaves, "level": f.omega.c_out}
        print(json.dumps(summary) if args.json else
              f"{args.file}: valid composite certificate: Omega = {{V <= {f.omega.c_out:.4g}}} "
              f"and a cover of I by {leaves} boxes (re-check it with fpl-verify recheck)")
        return 0
    if kind == "certificate":
        from ..certificate import load_certificate

        obj = load_certificate(args.file)
        summary = {"file": args.file, "kind": kind}
    else:
        problem = obj if kind == "problem" else obj.problem
        # Compile once and evaluate at the equilibrium: catches what parsing cannot.
        problem.casadi_rhs  # noqa: B018
        r = problem.rhs(np.array([problem.equilibrium_state]), np.array([problem.equilibrium_input]))
        summary = {
            "file": args.file,
            "kind": kind,
            "name": problem.name,
            "states": [s.name for s in problem.states],
            "inputs": [s.name for s in problem.inputs],
            "equilibrium_residual": float(np.abs(r).max()),
        }
        if kind == "policy":
            summary["basis"] = obj.basis.describe()
            summary["parameters"] = int(obj.theta.size)
    if args.json:
        print(json.dumps(summary))
    else:
        extra = ""
        if kind != "certificate":
            extra = (f": {summary['name']}, {len(summary['states'])} states, "
                     f"{len(summary['inputs'])} inputs")
            if kind == "policy":
                extra += f", {summary['basis']} basis, {summary['parameters']} parameters"
        print(f"{args.file}: valid {kind}{extra}")
    return 0
