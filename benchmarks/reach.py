"""The reach method (validated flowpipes over a cover of I) against the Lyapunov method.

    .venv/bin/python benchmarks/reach.py [--car-seconds 120] [--workers 2]

Rows:
- duffing (proofs/duffing.policy.json): the Lyapunov certificate proved by codac, then
  the reach cover; both VERIFIED, the ratio of their seconds in the same run;
- car (examples/car.learned.policy.json, the learned one-car affine policy): the
  reach cover with a time budget; the fraction of I's volume proved when the budget
  ran out, and the leaf size that needed, which says how far the method is from a
  proof of the whole of I;
- the same car with the flowpipes' target the small initial set I_s of a Lyapunov
  certificate (a chained proof), same budget: how much more of I that proves.
Writes benchmarks/results/reach.md and reach.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SMALL_I = ((-0.5, -0.5, -0.2, -0.2), (0.5, 0.5, 0.2, 0.2))  # as in benchmarks/shell.py


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--car-seconds", type=float, default=120.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()

    from fpl_verify import reach
    from fpl_verify.files import load_policy
    from fpl_verify.problem import Box
    from fpl_verify.verifier import verify

    rows = []
    duff = load_policy(ROOT / "proofs" / "duffing.policy.json")
    t = time.perf_counter()
    lyap = verify(duff, backend="codac", timeout=120)
    t_lyap = time.perf_counter() - t
    r = reach.prove(duff, workers=args.workers, max_seconds=600)
    rows.append({"case": "duffing", "method": "lyapunov (codac)", "verdict": lyap.verdict,
                 "seconds": t_lyap, "boxes": None, "fraction": 1.0 if lyap.verified else 0.0})
    rows.append({"case": "duffing", "method": "reach", "verdict": r.verdict, "seconds": r.seconds,
                 "boxes": len(r.cover.leaves) if r.cover else None, "fraction": r.proved_fraction,
                 "reach_time": r.reach_time})
    print(rows[-2], rows[-1], flush=True)

    car = load_policy(ROOT / "examples" / "car.learned.policy.json")
    r = reach.prove(car, workers=args.workers, max_seconds=args.car_seconds, max_leaves=10**6)
    rows.append({"case": "car (learned)", "method": "reach", "verdict": r.verdict,
                 "seconds": r.seconds, "boxes": None, "fraction": r.proved_fraction,
                 "reason": r.reason})
    print(rows[-1], flush=True)
    # A chained target: the flowpipes need only reach the small initial set I_s of a
    # Lyapunov certificate (from I_s it takes the traces into G), not G itself. Same
    # budget; how much more of I the flowpipes get there.
    small = Box(SMALL_I[0], SMALL_I[1])
    chained = dataclasses.replace(car, problem=dataclasses.replace(car.problem, goal_set=small))
    r = reach.prove(chained, workers=args.workers, max_seconds=args.car_seconds,
                    max_leaves=10**6)
    rows.append({"case": "car (learned), target I_s", "method": "reach into I_s",
                 "verdict": r.verdict, "seconds": r.seconds, "boxes": None,
                 "fraction": r.proved_fraction, "reason": r.reason})
    print(rows[-1], flush=True)

    ratio = rows[1]["seconds"] / rows[0]["seconds"] if rows[0]["seconds"] > 0 else float("nan")
    lines = ["# The reach method against the Lyapunov method", "",
             f"Command: `.venv/bin/python benchmarks/reach.py --car-seconds {args.car_seconds:g} "
             f"--workers {args.workers}`; {platform.machine()}, {args.workers} worker processes, "
             f"{time.strftime('%Y-%m-%d')}.", "",
             "| case | method | verdict | seconds | boxes | I's volume proved |",
             "|---|---|---|---|---|---|"]
    for row in rows:
        boxes = "-" if row["boxes"] is None else str(row["boxes"])
        lines.append(f"| {row['case']} | {row['method']} | {row['verdict']} | "
                     f"{row['seconds']:.1f} | {boxes} | {row['fraction']:.3g} |")
    chain = rows[3]["fraction"] / rows[2]["fraction"] if rows[2]["fraction"] > 0 else float("inf")
    lines += ["", f"Duffing: reach / Lyapunov seconds = {ratio:.1f}x (same run).",
              "", f"Car: {rows[2].get('reason', '')}",
              "", f"Car into I_s = {SMALL_I[0]} .. {SMALL_I[1]} (a chained proof: from I_s a "
              "Lyapunov certificate on I_s would take every trace into G; only the flowpipes' "
              "side is measured here): "
              f"{rows[3].get('reason', '')}; {chain:.3g}x the volume proved into G in the "
              "same budget.", ""]
    (HERE / "results" / "reach.md").write_text("\n".join(lines))
    (HERE / "results" / "reach.json").write_text(json.dumps(
        {"rows": rows, "ratio_duffing_reach_over_lyapunov": ratio}, indent=1, default=float))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
