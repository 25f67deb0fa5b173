"""The compiled interval kernel (backend ``ivk``) against codac, same machine, same run.

    .venv/bin/python benchmarks/interval_kernel.py [--budget 60] [--no-car-check]

1. Boxes per second on decrease pieces, each backend on one core and on two (codac:
   ``processes``; ivk: ``threads``), every query with the same delta (1e-3) and a time
   budget: the shipped duffing proof's decrease pieces, two of the learned car's on the
   shrunk I (|y|, |v| <= 0.5, |a|, |b| <= 0.2; certificate from synthesize_candidate,
   as benchmarks/shell.py builds it) and the ducted fan's (a Lyapunov quadratic of the
   learned policy's linearisation on a small level set: no certificate is shipped for
   it). Queries are asked over the level shell, as the verifier asks interval backends.
   A codac box is one branch-and-contract step (every contractor once), an ivk box one
   evaluation (natural and mean-value forms of every constraint): ivk needs more boxes
   for the same query, so the time to the answer, where both finish, is shown too.
2. The shipped proof re-checked end to end: ``fpl-verify recheck <cert> --backend B``
   (a new process each time: imports, the kernel loaded from the on-disk cache) and
   check_certificate in a warm process.
3. Unless --no-car-check: the learned car's whole certificate on the shrunk I with ivk
   (codac did not finish it in 47 minutes, benchmarks/results/shell.md).

Writes benchmarks/results/interval_kernel.md and .json. The machine is shared: the load
average is printed with the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = [("codac", {"processes": 1}, 1), ("codac", {"processes": 2}, 2),
           ("ivk", {"threads": 1}, 1), ("ivk", {"threads": 2}, 2)]


def car_shrunk():
    from fpl_verify.files import load_policy
    from fpl_verify.problem import Box
    from fpl_verify.verifier import synthesize_candidate

    pol = load_policy(ROOT / "examples" / "car.learned.policy.json")
    small = Box((-0.5, -0.5, -0.2, -0.2), (0.5, 0.5, 0.2, 0.2))
    # T raised to 1000 s: this measures the queries' speed. Under the car's own T = 10 s
    # no candidate meets the time obligation (the samples allow 12.8 s at best), so the
    # certificate below proves "reaches G" on the shrunk I, not "within T".
    pol = dataclasses.replace(pol, problem=dataclasses.replace(pol.problem, initial_set=small,
                                                               horizon=1000.0))
    cert = synthesize_candidate(pol, samples=20000, seed=0)
    if isinstance(cert, str):
        raise SystemExit(f"car (shrunk I): no candidate: {cert}")
    return cert, pol


def fan_local():
    """A quadratic V of the learned ducted fan's linearisation, on a small level set."""
    from fpl_verify.certificate import Certificate
    from fpl_verify.files import load_policy
    from fpl_verify.verifier import (
        closed_loop_equilibrium,
        closed_loop_jacobian,
        lyapunov_candidates,
        outward_box,
    )

    pol = load_policy(ROOT / "examples" / "ducted_fan.learned.policy.json")
    p = pol.problem
    center = closed_loop_equilibrium(pol)
    A = closed_loop_jacobian(pol, center)
    cands = lyapunov_candidates(pol, center, A)
    if not cands:
        raise SystemExit("ducted fan: the linearisation is not Hurwitz")
    P = cands[0][1] / np.max(np.linalg.eigvalsh(cands[0][1]))
    c_out, c_in = 1e-2, 2.5e-3
    half = 1.05 * np.sqrt(c_out) * np.sqrt(np.diag(np.linalg.inv(P)))
    box = outward_box(center - half, center + half, p.domain)
    cert = Certificate.quadratic(p.states, P, center, box, c_in, c_out, 1e-6,
                                 origin="benchmark: lyapunov(Q=identity), small levels")
    return cert, pol


def decrease_queries(cert, pol, names=None):
    from fpl_verify.certificate import policy_obligations

    out = []
    for o in policy_obligations(cert, pol):
        if o.kind == "decrease" and (names is None or o.name in names):
            out.append((o.name, o.shell_query or o.query))
    return out


def rate_row(case, name, query, budget):
    from fpl_verify.solvers import get_backend

    from fpl_verify.verifier import solve_guarded

    row = {"case": case, "query": name, "vars": len(query.variables), "runs": {}}
    for backend, options, cores in CONFIGS:
        be = get_backend(backend, **options)
        t = time.perf_counter()
        a = solve_guarded(be, query, delta=1e-3, timeout=budget)
        dt = time.perf_counter() - t
        boxes = int(a.stats.get("boxes", 0))
        row["runs"][f"{backend}/{cores}"] = {"status": a.status, "seconds": round(dt, 3),
                                             "boxes": boxes,
                                             "boxes_per_s": round(boxes / max(dt, 1e-9))}
        print(f"  {case} {name} {backend}/{cores}: {a.status} {dt:.2f}s {boxes} boxes "
              f"({boxes / max(dt, 1e-9):,.0f}/s)", flush=True)
    for cores in (1, 2):
        c, k = row["runs"][f"codac/{cores}"], row["runs"][f"ivk/{cores}"]
        row[f"rate_ratio_{cores}"] = round(k["boxes_per_s"] / max(c["boxes_per_s"], 1), 1)
        if c["status"] == k["status"] == "unsat":
            row[f"time_ratio_{cores}"] = round(c["seconds"] / max(k["seconds"], 1e-9), 1)
    return row


def recheck_rows():
    cert = ROOT / "proofs" / "duffing_pd.cert.json"
    exe = str(Path(sys.executable).with_name("fpl-verify"))
    rows = []
    from fpl_verify.certificate import load_certificate
    from fpl_verify.files import load_policy
    from fpl_verify.verifier import check_certificate

    c = load_certificate(cert)
    pol = load_policy(ROOT / "proofs" / "duffing_pd.policy.json")
    for backend in ("codac", "ivk"):
        subprocess.run([exe, "recheck", str(cert), "--backend", backend], capture_output=True)
        walls = []
        for _ in range(3):
            t = time.perf_counter()
            r = subprocess.run([exe, "recheck", str(cert), "--backend", backend],
                               capture_output=True, text=True)
            walls.append(time.perf_counter() - t)
        check_certificate(c, pol, backend=backend)  # warm
        warm = []
        for _ in range(3):
            t = time.perf_counter()
            v = check_certificate(c, pol, backend=backend).verdict
            warm.append(time.perf_counter() - t)
        rows.append({"certificate": "proofs/duffing_pd.cert.json", "backend": backend,
                     "exit": r.returncode, "line": r.stdout.strip(),
                     "process_seconds": round(min(walls), 3), "verdict": v,
                     "in_process_seconds": round(min(warm), 4)})
        print(f"  recheck {backend}: {r.stdout.strip()} process {min(walls):.2f}s, "
              f"in-process {min(warm):.3f}s", flush=True)
    return rows


def car_check():
    from fpl_verify.verifier import check_certificate

    cert, pol = car_shrunk()
    t = time.perf_counter()
    c = check_certificate(cert, pol, backend="ivk", timeout=3600)
    dt = time.perf_counter() - t
    dec = [r for r in c.results if r.kind == "decrease"]
    hardest = max(dec, key=lambda r: r.seconds)
    out = {"verdict": c.verdict, "seconds": round(dt, 1), "hardest": hardest.name,
           "hardest_seconds": round(hardest.seconds, 2),
           "hardest_boxes": hardest.stats.get("boxes"),
           "decrease_boxes": sum(int(r.stats.get("boxes", 0)) for r in dec),
           "unsat": sum(r.status == "unsat" for r in c.results), "obligations": len(c.results)}
    print(f"  car shrunk I, ivk: {c.verdict} in {dt:.1f}s", flush=True)
    return out


def write(results, args):
    lines = ["# Compiled interval kernel (ivk) against codac", "",
             f"Command: `.venv/bin/python benchmarks/interval_kernel.py --budget {args.budget:g}"
             + (" --no-car-check" if args.no_car_check else "") + "`; "
             f"{os.cpu_count()} cores, shared (load average at the start "
             f"{results['load'][0]:.1f}, at the end {results['load_end'][0]:.1f}); "
             f"delta 1e-3, {args.budget:g} s per query and configuration.", "",
             "## Boxes per second (decrease pieces, over the level shell)", "",
             "| case | query | codac 1 | ivk 1 | ratio 1 core | codac 2 | ivk 2 | ratio 2 | "
             "time ratio (1 / 2 cores, both unsat) |", "|---|---|---|---|---|---|---|---|---|"]

    def cell(r):
        return f"{r['boxes_per_s']:,}/s ({r['status']}, {r['seconds']:.2f}s, {r['boxes']} boxes)"

    for row in results["rates"]:
        R = row["runs"]
        tr = " / ".join(f"{row[k]}x" if k in row else "-" for k in ("time_ratio_1",
                                                                      "time_ratio_2"))
        lines.append(f"| {row['case']} | {row['query']} | {cell(R['codac/1'])} | "
                     f"{cell(R['ivk/1'])} | {row['rate_ratio_1']}x | {cell(R['codac/2'])} | "
                     f"{cell(R['ivk/2'])} | {row['rate_ratio_2']}x | {tr} |")
    lines += ["", "## Shipped proofs re-checked", "",
              "| certificate | backend | verdict | `fpl-verify recheck` (new process) | "
              "check_certificate (warm process) |", "|---|---|---|---|---|"]
    for r in results["recheck"]:
        lines.append(f"| {r['certificate']} | {r['backend']} | {r['verdict']} | "
                     f"{r['process_seconds']:.2f}s | {r['in_process_seconds']:.3f}s |")
    rc = {r["backend"]: r for r in results["recheck"]}
    if "codac" in rc and "ivk" in rc:
        c, k = rc["codac"], rc["ivk"]
        lines += ["", f"Ratio codac / ivk: {c['process_seconds'] / k['process_seconds']:.1f}x "
                  f"as a new process, {c['in_process_seconds'] / k['in_process_seconds']:.1f}x "
                  "in a warm process."]
    if "car" in results:
        c = results["car"]
        lines += ["", "## The learned car on the shrunk I, whole certificate, ivk", "",
                  f"{c['verdict']} in {c['seconds']} s ({c['unsat']} of {c['obligations']} "
                  f"obligations unsat; decrease pieces {c['decrease_boxes']:,} boxes; the "
                  f"hardest, {c['hardest']}, {c['hardest_seconds']} s over "
                  f"{c['hardest_boxes']:,} boxes). codac did not finish it in 47 minutes "
                  "(benchmarks/results/shell.md)."]
    (ROOT / "benchmarks" / "results" / "interval_kernel.md").write_text("\n".join(lines) + "\n")
    (ROOT / "benchmarks" / "results" / "interval_kernel.json").write_text(
        json.dumps(results, indent=1) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=float, default=60.0, help="seconds per query and run")
    ap.add_argument("--no-car-check", action="store_true")
    args = ap.parse_args()
    import sympy as sp
    from fpl_verify.solvers import Constraint, Query, get_backend

    from fpl_verify.certificate import load_certificate
    from fpl_verify.files import load_policy
    from fpl_verify.interval_kernel import runtime

    runtime()  # compiled once (or loaded from the cache) before anything is timed
    z = sp.Symbol("z")
    get_backend("ivk").solve(Query((z,), (0.0,), (1.0,), (Constraint(z - 2, ">="),)))
    results: dict = {"load": os.getloadavg(), "rates": []}
    duffing = (load_certificate(ROOT / "proofs" / "duffing_pd.cert.json"),
               load_policy(ROOT / "proofs" / "duffing_pd.policy.json"))
    car = car_shrunk()
    fan = fan_local()
    cases = [("duffing", duffing, None),
             ("car (learned, shrunk I)", car,
              ("decrease[u1=lo,u2=free]", "decrease[u1=free,u2=free]")),
             ("ducted fan (learned, small levels)", fan,
              ("decrease[u_c=lo,u_s=lo]", "decrease[u_c=free,u_s=free]"))]
    for case, (cert, pol), names in cases:
        for name, q in decrease_queries(cert, pol, names):
            results["rates"].append(rate_row(case, name, q, args.budget))
    results["recheck"] = recheck_rows()
    if not args.no_car_check:
        results["car"] = car_check()
    results["load_end"] = os.getloadavg()
    write(results, args)


if __name__ == "__main__":
    main()
