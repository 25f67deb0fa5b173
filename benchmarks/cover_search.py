"""The compiled engine's cover search into a proven Omega, on its own (no falsifier, Omega
found once and cached), for trying flowpipe settings on a case study.

    nice .venv/bin/python benchmarks/cover_search.py [--policy examples/car.learned.policy.json]
        [--seconds 150] [--parts 256] [--nodes 2000000] [--omega out/omega.json]
        [SETTING=VALUE ...]          (TaylorSettings fields: order=3 straddle_split=0.03 ...)

Prints the proven fraction of I's volume when the budget ran out, why the unproven cells
failed, and the steps taken by kind (smooth, first-order, chord-Taylor). Figures:
benchmarks/results/composite_car_chord.md.
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def omega_of(policy, path: Path) -> tuple:
    """(target, reach time) of the Omega find_roa proves (cached in ``path``)."""
    from fpl_verify.proving import composite, flowpipe, roa

    if path.exists():
        d = json.loads(path.read_text())
        return flowpipe.Target.from_json(d["target"]), d["reach_time"]
    om = roa.find_roa(policy, log=print)
    if not om.verified:
        raise SystemExit(f"no Omega: {om.reason}")
    target = composite.omega_target(om.certificate)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"target": target.to_json(), "reach_time": om.reach_time}))
    return target, om.reach_time


def main() -> None:
    from fpl_verify import reach
    from fpl_verify.files import load_policy
    from fpl_verify.proving import flowpipe as fp

    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default=str(ROOT / "examples" / "car.learned.policy.json"))
    ap.add_argument("--seconds", type=float, default=150.0)
    ap.add_argument("--parts", type=int, default=256)
    ap.add_argument("--nodes", type=int, default=2_000_000)
    ap.add_argument("--omega", default=str(ROOT / "out" / "omega.json"))
    ap.add_argument("--wide", action="store_true", help="breadth-first rounds (search deep=False)")
    ap.add_argument("settings", nargs="*", help="TaylorSettings fields, NAME=VALUE")
    args = ap.parse_args()
    fields = fp.TaylorSettings.__dataclass_fields__
    kw = {}
    for item in args.settings:
        k, v = item.split("=")
        kw[k] = int(v) if fields[k].type == "int" else float(v)
    st = fp.TaylorSettings(**({"min_step": 1e-4} | kw))
    policy = load_policy(args.policy)
    pr = policy.problem
    target, t_omega = omega_of(policy, Path(args.omega))
    print(st)
    loop = fp.loop_of(policy, st.order)
    _, cells = reach.presplit(pr.initial_set, args.parts)
    t0 = time.monotonic()
    res = fp.search(loop, cells, st, target, pr.domain, float(pr.horizon) - t_omega,
                    deadline=t0 + args.seconds, threads=2, max_nodes=args.nodes,
                    deep=not args.wide,
                    progress=lambda s: print(f"{s} ({time.monotonic() - t0:.0f} s)", flush=True))
    vol = np.array([np.prod(np.subtract(c.hi, c.lo)) for c in res])
    frac = float(np.dot(vol, [c.fraction for c in res]) / vol.sum())
    print(f"{time.monotonic() - t0:.0f} s: {frac:.2%} of I's volume proven, "
          f"{sum(c.reached for c in res)} of {len(res)} cells")
    print(collections.Counter(c.why.split(" at t")[0] for c in res if not c.reached))
    print("steps (smooth, first-order, chord-Taylor):",
          np.sum([c.kinds for c in res], axis=0).tolist())


if __name__ == "__main__":
    main()
