"""The same reach cover from the local process pool and from a Dask LocalCluster.

    .venv/bin/python benchmarks/cluster.py [--workers 2] [--whole]

Cases: the small case of tests/test_cluster.py (I = [0.6, 1]^2, G = [-0.8, 0.8]^2,
enclosures at most 0.18 wide, u = sat(-2.75 (x1 + x2))); the duffing policy of proofs/
on the corner [-1, -0.5]^2 of its I, where its cover is finest; with ``--whole``, on
all of its I (the shipped reach proof, 212 leaves; 39 s on a quiet machine, about 15
minutes per run at a load of 19). Per case: ``reach.prove`` on the local pool of
``--workers`` processes; then twice on a ``distributed.LocalCluster`` of as many
worker processes (one thread each; the first run of the first case is on fresh
workers, which import the package on their first cell); then the recheck of the cover
on both. Times, the ratio to the local run, whether the cover tree and the leaves'
times are identical, and the machine's load (``uptime``: the machine is shared) before
and after each row. Writes benchmarks/results/cluster.md after every row.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import subprocess
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def load() -> str:
    out = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    return out.split("load average:")[-1].strip() if "load average" in out else out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--whole", action="store_true", help="also the whole I of proofs/ (slow)")
    args = ap.parse_args()

    import numpy as np
    from distributed import LocalCluster

    from fpl_verify import reach
    from fpl_verify.basis import Basis, Policy
    from fpl_verify.files import load_policy, load_problem
    from fpl_verify.problem import Box

    duffing = load_problem(ROOT / "examples" / "duffing.json")
    small = dataclasses.replace(duffing, initial_set=Box((0.6, 0.6), (1.0, 1.0)),
                                goal_set=Box((-0.8, -0.8), (0.8, 0.8)))
    cases = [("small (tests/test_cluster.py)", Policy(small, Basis.affine(small),
                                                      np.array([[0.0, -2.75, -2.75]])),
              reach.ReachSettings(max_width=0.03))]
    shipped = load_policy(ROOT / "proofs" / "duffing.policy.json")
    corner = dataclasses.replace(shipped.problem, initial_set=Box((-1.0, -1.0), (-0.5, -0.5)))
    cases.append(("proofs/duffing.policy.json, I's corner [-1, -0.5]^2",
                  dataclasses.replace(shipped, problem=corner), reach.ReachSettings()))
    if args.whole:
        cases.append(("proofs/duffing.policy.json, whole I", shipped, reach.ReachSettings()))

    rows = []
    t = time.perf_counter()
    with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0") as cl:
        startup = time.perf_counter() - t
        address = cl.scheduler_address
        for name, policy, settings in cases:
            def run(where, name=name, policy=policy, settings=settings, **kw):
                before = load()
                t0 = time.perf_counter()
                r = reach.prove(policy, settings=settings, max_seconds=1800, **kw)
                s = time.perf_counter() - t0
                row = {"case": name, "where": where, "what": "prove", "verdict": r.verdict,
                       "seconds": s, "leaves": len(r.cover.leaves) if r.cover else None,
                       "load": f"{before} / {load()}"}
                rows.append(row)
                write(rows, startup)
                print(name, where, r.verdict, f"{s:.1f} s", row["leaves"], row["load"], flush=True)
                return r

            local = run(f"local pool, {args.workers} processes", workers=args.workers)
            for k in (1, 2):
                r = run(f"LocalCluster, {args.workers} workers (run {k})", scheduler=address)
                rows[-1]["same"] = (r.cover is not None and local.cover is not None
                                    and r.cover.tree == local.cover.tree
                                    and [p.time for p in r.cover.leaves]
                                    == [p.time for p in local.cover.leaves])
            if local.cover is None:
                continue
            for where, kw in ((f"local pool, {args.workers} processes", {"workers": args.workers}),
                              (f"LocalCluster, {args.workers} workers", {"scheduler": address})):
                before = load()
                t0 = time.perf_counter()
                verdict, _, rt = reach.recheck_cover(policy, local.cover.tree, settings, 4,
                                                     timeout=1800, **kw)
                s = time.perf_counter() - t0
                rows.append({"case": name, "where": where, "what": "recheck", "verdict": verdict,
                             "seconds": s, "leaves": len(local.cover.leaves),
                             "load": f"{before} / {load()}",
                             "same": rt == local.reach_time})
                write(rows, startup)
                print(name, where, "recheck", verdict, f"{s:.1f} s", flush=True)

    write(rows, startup, done=True)
    print(HERE / "results" / "cluster.md")


def write(rows, startup, done=False) -> None:
    base: dict = {}
    lines = ["# Reach proofs on the local pool and on a Dask LocalCluster", "",
             "`.venv/bin/python benchmarks/cluster.py` on "
             f"{platform.node() or 'this machine'} ({os.cpu_count()} cores, shared with other "
             f"jobs: the load is `uptime`'s 1/5/15-minute averages before / after each row), "
             f"Python {platform.python_version()}. LocalCluster start: {startup:.1f} s "
             "(not counted below). `same`: the cover tree and every leaf's time equal the "
             "local run's (prove), or the recomputed reach time equals it (recheck).", "",
             "| case | run | where | verdict | leaves | seconds | ratio to local | same | load |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        key = (row["case"], row["what"])
        base.setdefault(key, row["seconds"])
        same = "" if "same" not in row else ("yes" if row["same"] else "NO")
        lines.append(f"| {row['case']} | {row['what']} | {row['where']} | {row['verdict']} | "
                     f"{row['leaves']} | {row['seconds']:.1f} | {row['seconds'] / base[key]:.2f} "
                     f"| {same} | {row['load']} |")
    lines += ["", "Both run the same cells (I cut into 4 parts per worker, each part's cover "
              "searched by one worker); the cluster adds the pickling of each part's cover, "
              "the scheduler's round trips and, on fresh workers, each worker's first import "
              "of fpl_verify, sympy and codac. Its workers persist between runs, while the "
              "local pool forks fresh processes for every call, which pay again what a warm "
              "worker has done once (the closed loop's sympy derivation, 0.5 s cold and 0.04 s "
              "warm for this policy; the first import of scipy.linalg in the integrator; "
              "codac's first calls): hence the cluster's second run is faster than the local "
              "pool on the same machine. Its real point is more machines.", ""]
    if not done:
        lines.append("(a partial run: the rows so far)")
    (HERE / "results" / "cluster.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
