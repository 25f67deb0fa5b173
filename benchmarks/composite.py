"""The composite method (a region of attraction Omega, then flowpipes into it) on the case
studies, with a time budget each.

    nice .venv/bin/python benchmarks/composite.py [--seconds 600] [--workers 2] [--only car]

Rows: duffing (proofs/duffing.policy.json), the learned car (examples/car.learned.policy.json)
and the learned ducted fan (examples/ducted_fan.learned.policy.json): Omega's level, c_in,
shape, reach time and volume as a fraction of I's; the proven fraction of I's volume when the
budget (Omega's search included) ran out; the verdict. Writes
benchmarks/results/composite.md and composite.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CASES = {
    "duffing": ROOT / "proofs" / "duffing.policy.json",
    "car": ROOT / "examples" / "car.learned.policy.json",
    "ducted_fan": ROOT / "examples" / "ducted_fan.learned.policy.json",
}


def run(name: str, seconds: float, workers: int, engine: str = "taylor4") -> dict:
    from fpl_verify.files import load_policy
    from fpl_verify.proving import composite

    policy = load_policy(CASES[name])
    t0 = time.perf_counter()
    r = composite.prove(policy, max_seconds=seconds, max_leaves=200_000, workers=workers,
                        engine=engine, progress=lambda s: print(f"  {name}: {s}", flush=True))
    row = {"case": name, "verdict": r.verdict, "reason": r.reason[:300],
           "seconds": round(time.perf_counter() - t0, 1), "proved_fraction": r.fraction,
           "budget": seconds, "workers": workers, "engine": engine}
    if r.omega is not None:
        row["omega_seconds"] = round(r.omega.seconds, 1)
        if r.omega.verified:
            c = r.omega.certificate
            row |= {"omega_level": c.c_out, "omega_c_in": c.c_in, "omega_shape": c.origin,
                    "omega_reach_time": r.omega.reach_time,
                    "omega_volume_fraction": r.omega.volume_fraction(policy.problem.initial_set)}
        else:
            row["omega_reason"] = r.omega.reason[:300]
    if r.cover is not None:
        row |= {"cells_proved": len(r.cover.leaves), "cells_unproven": len(r.cover.unproven),
                "flowpipes": r.cover.integrations}
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", choices=sorted(CASES), action="append")
    ap.add_argument("--engine", default="taylor4", help="taylor<p> or codac")
    args = ap.parse_args()
    rows = [run(k, args.seconds, args.workers, args.engine) for k in (args.only or CASES)]
    out = HERE / "results"
    tag = "_".join(args.only) if args.only else ""
    stem = "composite" + (f"_{tag}" if tag else "") + f"_{args.engine}"
    (out / f"{stem}.json").write_text(json.dumps(
        {"machine": platform.platform(), "rows": rows}, indent=1))
    lines = [f"# The composite method ({platform.platform()}, budget {args.seconds:g} s, "
             f"{args.workers} workers, engine {args.engine})", "",
             "| case | Omega level (c_in) | Omega reach time | vol(Omega)/vol(I) | proven "
             "fraction of I | cells | verdict | seconds |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lv = (f"{r['omega_level']:.4g} ({r['omega_c_in']:.3g})" if "omega_level" in r
              else "none")
        lines.append(f"| {r['case']} | {lv} | {r.get('omega_reach_time', float('nan')):.4g} s | "
                     f"{r.get('omega_volume_fraction', 0):.3g} | {r['proved_fraction']:.4%} | "
                     f"{r.get('cells_proved', 0)} proven, {r.get('cells_unproven', 0)} not | "
                     f"{r['verdict']} | {r['seconds']:.0f} |")
    lines += [""] + [f"- {r['case']}: {r['reason'] or r['verdict']}" for r in rows]
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
