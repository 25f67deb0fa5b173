"""Regenerate the paper's Table I: the car with l = 1..4, affine and linear policies.

    .venv/bin/python benchmarks/table1.py                # all 8 rows, the paper's falsifier
    .venv/bin/python benchmarks/table1.py --rows 1a,1l   # some rows (cars + a|l)
    .venv/bin/python benchmarks/table1.py --samples 100000 --quick

Each row runs the counterexample-guided loop (`fpl_verify.loop.learn`) with
the MPC demonstrator and the falsifier (10^6 random simulations and 10^3
adversarial iterations per candidate, as in the paper). Columns: cars, K,
iterations, where the time goes (demonstrator: the initial MPC trace; witnesses:
the demonstrator queries of the witness walks; falsifier; learner: the MVE and
Chebyshev LPs), total seconds, and the paper's figures. Each learned policy is
written to benchmarks/results/table1_policies/ and checked by an independent
`fpl-verify falsify --samples 1000000 --seed 12345` (another process, another seed).
Rows are written to benchmarks/results/table1.md as they finish, with the load
average of the machine before and after each row.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples"))

# The paper's Table I: (cars, K) -> (iterations, witness s, falsification s, total s).
PAPER = {
    (1, 8): (2, 3, 59, 66), (1, 10): (10, 22, 40, 65),
    (2, 32): (13, 115, 98, 233), (2, 36): (33, 423, 55, 492),
    (3, 72): (16, 274, 364, 680), (3, 78): (44, 1903, 141, 2084),
    (4, 128): (47, 1360, 257, 1697), (4, 136): (62, 6766, 187, 7087),
}


def run_row(cars: int, kind: str, args) -> dict:
    import car

    from fpl_verify.basis import Basis
    from fpl_verify.demonstrator import Demonstrator
    from fpl_verify.loop import FalsifierVerifier, learn

    problem = car.make_problem(cars)
    basis = Basis.affine(problem) if kind == "affine" else Basis.linear(problem)
    demonstrator = Demonstrator(problem)
    load_before = os.getloadavg()[0]
    verifier = FalsifierVerifier(samples=args.samples, searches=args.searches,
                                 iterations=args.iterations,
                                 max_counterexamples=args.counterexamples)
    t0 = time.perf_counter()
    r = learn(problem, basis, demonstrator=demonstrator, verifier=verifier, seed=args.seed,
              max_iterations=args.max_iter, max_seconds=args.max_seconds,
              block_rows=args.block_rows, saturation_rows=args.saturation_rows,
              report=(lambda msg: print(f"  [{cars}{kind[0]}] {msg}", flush=True))
              if args.verbose else None)
    total = time.perf_counter() - t0
    demonstrator.close()
    load_after = os.getloadavg()[0]
    t = r.totals()
    row = {
        "cars": cars, "kind": kind, "K": problem.m * basis.size, "outcome": r.outcome,
        "reason": r.reason, "iterations": len(r.iterations), "demonstrations": len(r.samples),
        "witness_s": t["seconds_witness"] + t["seconds_initial"], "falsify_s": t["seconds_verifier"],
        "learner_s": t["seconds_learner"], "initial_s": t["seconds_initial"],
        "walks_s": t["seconds_witness"], "total_s": total, "seed": args.seed,
        "load": [round(load_before, 1), round(load_after, 1)],
        "no_witness": sum(s.outcome == "no-witness" for s in r.iterations),
        "block_rows": args.block_rows, "counterexamples": args.counterexamples,
        "saturation_rows": args.saturation_rows, "rows": r.iterations[-1].rows
        if r.iterations else 0,
    }
    if r.outcome == "SUCCESS" and r.policy is not None and args.check:
        row["check"] = independent_check(r.policy, cars, kind, args)
    return row


def independent_check(policy, cars: int, kind: str, args) -> dict:
    """Save the policy (problem embedded) and run `fpl-verify falsify` on it in a new process."""
    import subprocess

    from fpl_verify.files import save_policy

    name = (f"car{cars}_{kind}_seed{args.seed}_{args.block_rows}"
            f"{'_allrows' if args.saturation_rows == 'all' else ''}.policy.json")
    out = HERE / "results" / "table1_policies" / name
    out.parent.mkdir(parents=True, exist_ok=True)
    save_policy(policy, out)
    exe = Path(sys.executable).with_name("fpl-verify")
    cmd = [str(exe), "falsify", str(out), "--samples", "1000000", "--seed", "12345", "--json",
           "--quiet"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    try:
        summary = json.loads(p.stdout)["summary"]
    except (ValueError, KeyError):
        summary = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]
        summary = summary[0]
    return {"exit": p.returncode, "summary": summary, "seconds": round(seconds, 1),
            "file": str(out.relative_to(HERE.parent))}


def write_table(rows: list[dict], args, path: Path) -> None:
    lines = [
        "# Table I, regenerated",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}."
        f" Falsifier per candidate: {args.samples} random simulations (corners and faces of I first),"
        f" {args.searches} adversarial searches, {args.iterations} adversarial iterations;"
        f" horizon T = 10 s at step 0.05 s. Seed {args.seed}. Paper: a MacBook Pro, up to 4 GHz i7."
        f" Load average (1 min) before/after each row: the machine is shared with other"
        f" engineers; a row measured under load says so there.",
        "Command: `.venv/bin/python benchmarks/table1.py" + (f" {' '.join(sys.argv[1:])}`"
                                                               if sys.argv[1:] else "`"),
        "",
        "| #cars | K | policy | decrease rows | outcome | #itr | demos "
        "| demonstrator s (initial + witnesses) "
        "| fals. s | learner s | total s | load before/after "
        "| paper #itr | paper wit. s | paper fals. s | paper total s | speed-up "
        "| independent falsify |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        p = PAPER.get((r["cars"], r["K"]), ("-",) * 4)
        speedup = (f"{p[3] / r['total_s']:.0f}x" if p[3] != "-" and r["total_s"] > 0
                   and r["outcome"] == "SUCCESS" else "-")  # only a finished row compares
        split = (f"{r['witness_s']:.1f} ({r.get('initial_s', 0):.1f} + {r.get('walks_s', 0):.1f})"
                 if "walks_s" in r else f"{r['witness_s']:.1f}")
        load = "/".join(f"{v:.1f}" for v in r.get("load", [])) or "-"
        check = r.get("check")
        check = ("-" if check is None else
                 ("survives" if check["exit"] == 0 else f"exit {check['exit']}") +
                 f" ({check['seconds']:.0f} s)")
        lines.append(
            f"{r['cars']} | {r['K']} | {r['kind']} | {r.get('block_rows', 'joint (old)')}"
            f"{', ' + str(r['counterexamples']) + ' cx' if r.get('counterexamples', 1) > 1 else ''} | "
            f"{r['outcome']} | {r['iterations']} | "
            f"{r['demonstrations']} | {split} | {r['falsify_s']:.1f} | "
            f"{r.get('learner_s', 0):.1f} | {r['total_s']:.1f} | {load} | "
            f"{p[0]} | {p[1]} | {p[2]} | {p[3]} | {speedup} | {check} |")
    total = sum(r["total_s"] for r in rows)
    lines += ["", f"All rows: {total:.0f} s (the paper's: 12404 s)."]
    notes = [r for r in rows if r["outcome"] != "SUCCESS"]
    if notes:
        lines += ["", "Rows that did not succeed:"]
        lines += [f"- {r['cars']} cars, K = {r['K']}: {r['outcome']}: {r['reason']}" for r in notes]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    path.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")


def _merged(rows: list[dict], output: Path) -> list[dict]:
    """This run's rows over the rows of an earlier run (same #cars and policy kind)."""
    earlier = output.with_suffix(".json")
    old = json.loads(earlier.read_text()) if earlier.exists() else []
    mine = {(r["cars"], r["kind"]) for r in rows}
    out = [r for r in old if (r["cars"], r["kind"]) not in mine] + rows
    return sorted(out, key=lambda r: (r["cars"], r["K"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", default="1l,1a,2l,2a,3l,3a,4l,4a",
                    help="comma-separated rows: cars then l (linear) or a (affine)")
    ap.add_argument("--samples", type=int, default=10**6)
    ap.add_argument("--searches", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-iter", type=int, default=400)
    ap.add_argument("--max-seconds", type=float, default=3600)
    ap.add_argument("--output", default=str(HERE / "results" / "table1.md"))
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--block-rows", default="fallback",
                    choices=("fallback", "always", "never", "adaptive"),
                    help="decrease rows per independent car (see fpl_verify.loop.learn)")
    ap.add_argument("--saturation-rows", default="lazy", choices=("lazy", "all"),
                    help="a sample's saturation-relaxed rows: as the learner's centres need "
                         "them (lazy, the default) or all 2^p of them (all)")
    ap.add_argument("--counterexamples", type=int, default=1,
                    help="counterexamples (distinct x0) the falsifier returns per candidate, "
                         "one witness each")
    ap.add_argument("--no-check", dest="check", action="store_false",
                    help="skip the independent `fpl-verify falsify` of each learned policy")
    args = ap.parse_args()
    rows = []
    for spec in args.rows.split(","):
        cars, kind = int(spec[:-1]), {"a": "affine", "l": "linear"}[spec[-1]]
        print(f"row: {cars} car(s), {kind}", flush=True)
        row = run_row(cars, kind, args)
        print(f"  -> {row['outcome']}: {row['iterations']} iterations, {row['demonstrations']} "
              f"demonstrations, witness {row['witness_s']:.1f} s, falsification "
              f"{row['falsify_s']:.1f} s, total {row['total_s']:.1f} s", flush=True)
        rows.append(row)
        write_table(_merged(rows, Path(args.output)), args, Path(args.output))
    print(Path(args.output).read_text())


if __name__ == "__main__":
    main()
