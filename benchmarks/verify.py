"""Formal verifier benchmark: seconds per obligation and boxes explored, per backend.

Cases:

* duffing: the small polynomial system with an LQR-like policy (dyadic gains), synthesis
  plus proof by every backend that loads (codac, z3, cvc5);
* car: ``examples/car.policy.json`` on the problem as shipped (the verdict and why), and on
  the same policy with a smaller initial set (|y|, |v| <= 0.5, |a|, |b| <= 0.2), where a
  quadratic certificate exists: each obligation's seconds and boxes with codac; the
  hardest decrease piece again with codac on 1 process and on 2 (the work split);
* ducted fan: ``examples/ducted_fan.policy.json`` if it exists, else an LQR policy of
  the fan's linearisation (Q = I, R = I): the verdict and why.

Usage: ``python benchmarks/verify.py [--quick] [--timeout S] [-o FILE]``. ``--quick``
skips the small-I car proof and the process comparison (minutes of codac time).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fpl_verify.solvers import available_backends  # noqa: E402

from fpl_verify.basis import Basis, Policy  # noqa: E402
from fpl_verify.certificate import policy_obligations  # noqa: E402
from fpl_verify.files import load_policy, load_problem  # noqa: E402
from fpl_verify.problem import Box  # noqa: E402
from fpl_verify.verifier import (  # noqa: E402
    check_certificate,
    lqr_policy,
    solve_guarded,
    synthesize_candidate,
    verify,
)


def rows_of(cert) -> list[dict]:
    return [{"name": r.name, "kind": r.kind, "answer": r.status, "seconds": round(r.seconds, 3),
             "boxes": r.stats.get("boxes"), "backend": r.backend,
             **({"reason": r.reason[:160]} if r.status != "unsat" else {})}
            for r in cert.results]


def show(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    print(f"  {'obligation':34s} {'answer':9s} {'seconds':>9s} {'boxes':>9s}")
    for r in rows:
        boxes = "" if r["boxes"] is None else str(r["boxes"])
        print(f"  {r['name']:34s} {r['answer']:9s} {r['seconds']:9.3f} {boxes:>9s}")


def duffing(timeout: float) -> dict:
    problem = load_problem(ROOT / "examples" / "duffing.json")
    policy = Policy(problem, Basis.affine(problem), np.array([[0.0, -2.75, -2.75]]))
    out = {}
    for backend, (ok, why) in available_backends().items():
        if not ok:
            out[backend] = {"available": False, "reason": why}
            continue
        t0 = time.perf_counter()
        r = verify(policy, backend=backend, timeout=timeout, rounds=2)
        seconds = time.perf_counter() - t0
        rows = rows_of(r.certificate) if r.certificate is not None else []
        out[backend] = {"verdict": r.verdict, "seconds": round(seconds, 3), "reason": r.reason,
                        "obligations": rows}
        print(f"\nduffing / {backend}: {r.verdict} in {seconds:.2f}s (synthesis + proof)")
        if rows:
            show(f"duffing / {backend}", rows)
    return out


def shipped(name: str, policy: Policy, timeout: float) -> dict:
    t0 = time.perf_counter()
    r = verify(policy, backend="codac", timeout=timeout, rounds=2)
    seconds = time.perf_counter() - t0
    print(f"\n{name} / codac: {r.verdict} in {seconds:.2f}s: {r.reason[:400]}")
    d = {"verdict": r.verdict, "seconds": round(seconds, 3), "reason": r.reason,
         "attempts": [{"origin": a.origin, "verdict": a.verdict, "reason": a.reason[:300]}
                      for a in r.attempts]}
    if r.certificate is not None:
        d["obligations"] = rows_of(r.certificate)
        show(f"{name} / codac", d["obligations"])
    return d


def car_small(timeout: float) -> dict:
    policy = load_policy(ROOT / "examples" / "car.policy.json")
    problem = dataclasses.replace(policy.problem,
                                  initial_set=Box((-0.5, -0.5, -0.2, -0.2), (0.5, 0.5, 0.2, 0.2)))
    policy = Policy(problem, policy.basis, policy.theta)
    cert = synthesize_candidate(policy)
    if isinstance(cert, str):
        return {"verdict": "no candidate", "reason": cert}
    out: dict = {"candidate": {"origin": cert.origin, "c_in": cert.c_in, "c_out": cert.c_out,
                               "eps": cert.eps, "box": [list(cert.box.lo), list(cert.box.hi)]}}
    by_backend = {}
    for backend, t in (("codac", timeout), ("cvc5", min(timeout, 30.0)),
                       ("z3", min(timeout, 30.0))):
        if not available_backends()[backend][0]:
            continue
        t0 = time.perf_counter()
        checked = check_certificate(cert, policy, backend=backend, timeout=t)
        seconds = time.perf_counter() - t0
        by_backend[backend] = {"verdict": checked.verdict, "seconds": round(seconds, 3),
                               "obligations": rows_of(checked)}
        print(f"\ncar, small I / {backend}: {checked.verdict} in {seconds:.1f}s")
        show(f"car, small I / {backend} (timeout {t:g}s per query)", rows_of(checked))
    out["backends"] = by_backend
    # the work split: the hardest decrease piece on 1 process and on 2
    codac_rows = by_backend.get("codac", {}).get("obligations", [])
    dec = [r for r in codac_rows if r["kind"] == "decrease"]
    if dec:
        hardest = max(dec, key=lambda r: r["seconds"])["name"]
        query = next(o.query for o in policy_obligations(cert, policy) if o.name == hardest)
        from fpl_verify.solvers.codac_backend import CodacBackend

        split = {}
        for procs in (1, 2):
            be = CodacBackend(processes=procs)
            t0 = time.perf_counter()
            a = solve_guarded(be, query, delta=1e-3, timeout=timeout)
            split[procs] = {"answer": a.status, "seconds": round(time.perf_counter() - t0, 3),
                            "boxes": a.stats.get("boxes")}
        # the verifier's own split: the piece's box cut into 8, over 2 worker processes
        from fpl_verify.certificate import Obligation
        from fpl_verify.verifier import solve_obligations

        t0 = time.perf_counter()
        ob = Obligation("decrease", hardest, query)
        r = solve_obligations([ob], "codac", timeout=timeout, workers=2, split=8)[0]
        split["boxes8_workers2"] = {"answer": r.status,
                                    "seconds": round(time.perf_counter() - t0, 3),
                                    "boxes": r.stats.get("boxes")}
        if split[1]["answer"] == split[2]["answer"] == "unsat":
            split["speedup_2_over_1"] = round(split[1]["seconds"] / split[2]["seconds"], 3)
        if split[1]["answer"] == r.status == "unsat":
            split["speedup_split8_over_1"] = round(
                split[1]["seconds"] / split["boxes8_workers2"]["seconds"], 3)
        out["work_split"] = {"query": hardest, **{str(k): v for k, v in split.items()}}
        print(f"\nwork split on {hardest}: {json.dumps(out['work_split'])}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per query")
    ap.add_argument("-o", "--output", default=str(ROOT / "benchmarks" / "results" /
                                                  "verify.json"))
    args = ap.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    results: dict = {"cpus": os.cpu_count(), "load_average_at_start": load}
    results["duffing"] = duffing(min(args.timeout, 60.0))
    results["car"] = shipped("car (examples/car.policy.json)",
                             load_policy(ROOT / "examples" / "car.policy.json"), args.timeout)
    fan_file = ROOT / "examples" / "ducted_fan.policy.json"
    if fan_file.exists():
        fan = load_policy(fan_file)
        label = "ducted fan (examples/ducted_fan.policy.json)"
    else:
        problem = load_problem(ROOT / "examples" / "ducted_fan.json")
        fan = lqr_policy(problem, Q=np.eye(5), R=np.eye(2))
        label = "ducted fan (LQR, Q = I, R = I)"
    results["fan"] = {"policy": label, **shipped(label, fan, args.timeout)}
    if not args.quick:
        results["car_small_I"] = car_small(args.timeout)
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(results, indent=1) + "\n")
    print(f"\nwritten to {args.output}")


if __name__ == "__main__":
    main()
