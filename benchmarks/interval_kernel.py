"""The compiled interval kernel (backend ``ivk``) against codac, same machine, same run.

    .venv/bin/python benchmarks/interval_kernel.py [--budget 60] [--no-car-check]
        [--no-start] [--only-recheck]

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
2. The shipped Lyapunov proof (proofs/duffing_pd.cert.json) re-checked with codac, ivk
   and auto (the default): ``fpl-verify recheck <cert> --backend B`` as a new process
   with a warm kernel cache (the whole command, and the proof time it reports with
   --confirm -1), check_certificate repeated in a warm process, and the backends' own
   solving time there.
3. Unless --no-start: the kernel's start cost, on an empty kernel cache (the one-off
   build, ahead of time or numba's JIT) and then loading it in a new process; the
   recheck command on an empty cache.
4. Unless --no-car-check: the learned car's certificate on the shrunk I with T raised to
   1000 s (the speed of its obligations; codac did not finish it in 47 minutes,
   benchmarks/results/shell.md), and ``fpl-verify check
   benchmarks/car_shrunk/car_shrunk.learned.policy.json`` under the car's own T = 10 s.

Writes benchmarks/results/interval_kernel.md and .json. The machine is shared: `uptime`
is recorded with the figures.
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


def _run(args, env=None, timeout=3600):
    """(wall seconds, CompletedProcess) of a command in a new process."""
    t = time.perf_counter()
    r = subprocess.run(args, capture_output=True, text=True, env=env, timeout=timeout)
    return time.perf_counter() - t, r


RECHECK_BACKENDS = ("codac", "ivk", "auto")


def recheck_rows(repeats=5):
    """The shipped Lyapunov proof re-checked with each backend: the whole command (a new
    process, warm kernel cache, the default confirmation by simulation), the proof time
    it reports (--confirm -1 --json: loading, obligations, solving), check_certificate
    repeated in a warm process, and the backends' own solving time in it."""
    cert = ROOT / "proofs" / "duffing_pd.cert.json"
    exe = str(Path(sys.executable).with_name("fpl-verify"))
    rows = []
    from fpl_verify.certificate import load_certificate
    from fpl_verify.files import load_policy
    from fpl_verify.verifier import check_certificate

    c = load_certificate(cert)
    pol = load_policy(ROOT / "proofs" / "duffing_pd.policy.json")
    for backend in RECHECK_BACKENDS:
        _run([exe, "recheck", str(cert), "--backend", backend])  # caches warm
        walls, proofs, line = [], [], ""
        for _ in range(repeats):
            dt, r = _run([exe, "recheck", str(cert), "--backend", backend])
            walls.append(dt)
            line = r.stdout.strip()
            _, rj = _run([exe, "recheck", str(cert), "--backend", backend, "--confirm", "-1",
                          "--json"])
            proofs.append(json.loads(rj.stdout)["seconds"])
        check_certificate(c, pol, backend=backend)  # warm
        warm, solving = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            checked = check_certificate(c, pol, backend=backend)
            warm.append(time.perf_counter() - t)
            solving.append(sum(x.seconds for x in checked.results))
        by = sorted({x.backend for x in checked.results})
        rows.append({"certificate": "proofs/duffing_pd.cert.json", "backend": backend,
                     "exit": r.returncode, "line": line, "verdict": checked.verdict,
                     "answered_by": by, "process_seconds": round(min(walls), 3),
                     "reported_proof_seconds": round(min(proofs), 3),
                     "in_process_seconds": round(min(warm), 4),
                     "solving_seconds": round(min(solving), 4)})
        print(f"  recheck {backend}: {line} | command {min(walls):.2f}s, reported proof "
              f"{min(proofs):.2f}s, in-process {min(warm):.3f}s (solving {min(solving):.4f}s)",
              flush=True)
    return rows


def start_cost():
    """The interval kernel's per-process cost: a cold kernel cache (the one-off build:
    ahead of time, or numba's JIT with FPL_VERIFY_IVK=jit), then a warm cache in a new
    process (loading it), and the recheck command on a cold cache."""
    import tempfile

    exe = str(Path(sys.executable).with_name("fpl-verify"))
    # the kernel loaded (or built) and one search run: the JIT compiles lazily, at a
    # function's first call; sympy and the backend imported before the clock starts
    load = ("import sys, time; import sympy as sp; from fpl_verify.solvers import "
            "Constraint, Query, get_backend; z = sp.Symbol('z'); "
            "q = Query((z,), (0.0,), (1.0,), (Constraint(z - 2, '>='),)); "
            "be = get_backend('ivk'); t = time.perf_counter(); "
            "from fpl_verify.interval_kernel import runtime; rt = runtime(); "
            "a = be.solve(q); print(rt.kind, time.perf_counter() - t, "
            "'numba' in sys.modules, a.status)")
    out = {}
    for kind in ("aot", "jit"):
        with tempfile.TemporaryDirectory(prefix="ivk-bench-") as tmp:
            env = dict(os.environ, FPL_VERIFY_CACHE=tmp)
            if kind == "jit":
                env["FPL_VERIFY_IVK"] = "jit"
            cold, r = _run([sys.executable, "-c", load], env=env)
            got = r.stdout.split()
            warm = []
            for _ in range(3):
                _, r = _run([sys.executable, "-c", load], env=env)
                warm.append(float(r.stdout.split()[1]))
            row = {"kind": got[0] if got else "?", "cold_seconds": round(cold, 2),
                   "warm_load_seconds": round(min(warm), 3),
                   "numba_imported": r.stdout.split()[2] == "True"}
            if kind == "aot":  # the whole recheck command on a cold cache
                dt, _ = _run([exe, "recheck", str(ROOT / "proofs" / "duffing_pd.cert.json"),
                              "--backend", "auto"],
                             env=dict(os.environ, FPL_VERIFY_CACHE=tmp + "/fresh"))
                row["cold_recheck_seconds"] = round(dt, 2)
            out[kind] = row
            print(f"  kernel {kind}: {row}", flush=True)
    return out


def car_check():
    """The learned car's certificate on the shrunk I with T raised to 1000 s (the speed of
    its four reachability obligations), with ivk."""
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
    print(f"  car shrunk I (T = 1000 s), ivk: {c.verdict} in {dt:.1f}s", flush=True)
    return out


CAR_POLICY = "benchmarks/car_shrunk/car_shrunk.learned.policy.json"


def car_verdict():
    """``fpl-verify check`` of the learned car on the shrunk I under the car's own T."""
    exe = str(Path(sys.executable).with_name("fpl-verify"))
    dt, r = _run([exe, "check", str(ROOT / CAR_POLICY), "--quiet"], timeout=3600)
    line = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr.strip()[-300:]
    verdict, _, reason = line.partition(":")
    out = {"verdict": verdict.split(" by ")[0], "exit": r.returncode, "seconds": round(dt, 1),
           "reason": reason.strip()}
    print(f"  fpl-verify check {CAR_POLICY}: {out['verdict']} in {dt:.1f}s", flush=True)
    return out


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())


def write(results, args):
    lines = ["# Compiled interval kernel (ivk) against codac", "",
             f"Command: `.venv/bin/python benchmarks/interval_kernel.py --budget {args.budget:g}"
             + (" --no-car-check" if args.no_car_check else "")
             + (" --only-recheck" if args.only_recheck else "")
             + (" --no-start" if args.no_start else "")
             + (" --car-verdict" if args.car_verdict else "") + "`; "
             f"{os.cpu_count()} cores, shared by other jobs: `uptime` at the start "
             f"`{results['uptime']}`, at the end `{results['uptime_end']}`. "
             + "".join(f" Section {k!r} kept from an earlier run (`uptime` then: `{u}`)."
                       for k, u in results.get("kept", {}).items()) + " "
             f"delta 1e-3, {results.get('budget', args.budget):g} s per query and configuration "
             "in the boxes-per-second table. The default "
             "backend is `auto` (ivk where it accepts the query, codac otherwise).", "",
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
    if "start" in results:
        lines += ["", "## The kernel's start cost (per process)", "",
                  "| build | first use, cold cache (new process) | later processes: load | "
                  "numba imported |", "|---|---|---|---|"]
        for kind, r in results["start"].items():
            lines.append(f"| {kind} ({r['kind']}) | {r['cold_seconds']:.1f}s | "
                         f"{r['warm_load_seconds']:.3f}s | {r['numba_imported']} |")
        a = results["start"].get("aot", {})
        if "cold_recheck_seconds" in a:
            lines += ["", f"`fpl-verify recheck proofs/duffing_pd.cert.json` on a cold cache "
                      f"(the one-off build included): {a['cold_recheck_seconds']:.1f}s."]
    lines += ["", "## The shipped Lyapunov proof re-checked (proofs/duffing_pd.cert.json)", "",
              "| backend | answered by | verdict | whole command (new process, warm cache, "
              "confirmation included) | proof time it reports (--confirm -1) | "
              "check_certificate repeated in-process | solving alone (sum of answers) |",
              "|---|---|---|---|---|---|---|"]
    for r in results["recheck"]:
        lines.append(f"| {r['backend']} | {', '.join(r['answered_by'])} | {r['verdict']} | "
                     f"{r['process_seconds']:.2f}s | {r['reported_proof_seconds']:.2f}s | "
                     f"{r['in_process_seconds']:.3f}s | {r['solving_seconds']:.4f}s |")
    rc = {r["backend"]: r for r in results["recheck"]}
    for b in ("ivk", "auto"):
        if "codac" in rc and b in rc:
            c, k = rc["codac"], rc[b]
            lines += ["", f"codac / {b}: whole command "
                      f"{c['process_seconds'] / k['process_seconds']:.2f}x, reported proof time "
                      f"{c['reported_proof_seconds'] / k['reported_proof_seconds']:.2f}x, "
                      f"in-process {c['in_process_seconds'] / k['in_process_seconds']:.1f}x, "
                      f"solving alone {c['solving_seconds'] / k['solving_seconds']:.0f}x."]
    if "car" in results:
        c = results["car"]
        lines += ["", "## The learned car on the shrunk I: its certificate's obligations with "
                  "T raised to 1000 s, ivk", "",
                  f"{c['verdict']} in {c['seconds']} s ({c['unsat']} of {c['obligations']} "
                  f"obligations unsat; decrease pieces {c['decrease_boxes']:,} boxes; the "
                  f"hardest, {c['hardest']}, {c['hardest_seconds']} s over "
                  f"{c['hardest_boxes']:,} boxes). codac did not finish it in 47 minutes "
                  "(benchmarks/results/shell.md)."]
    if "car_verdict" in results:
        c = results["car_verdict"]
        lines += ["", f"## `fpl-verify check {CAR_POLICY}` (the car's own T = 10 s)", "",
                  f"{c['verdict']} (exit {c['exit']}) in {c['seconds']} s: {c['reason']}"]
    (ROOT / "benchmarks" / "results" / "interval_kernel.md").write_text("\n".join(lines) + "\n")
    (ROOT / "benchmarks" / "results" / "interval_kernel.json").write_text(
        json.dumps(results, indent=1) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=float, default=60.0, help="seconds per query and run")
    ap.add_argument("--no-car-check", action="store_true")
    ap.add_argument("--no-start", action="store_true", help="skip the cold-cache builds")
    ap.add_argument("--only-recheck", action="store_true",
                    help="only the shipped proof's recheck (and the start cost)")
    ap.add_argument("--car-verdict", action="store_true",
                    help="with --only-recheck: the car's fpl-verify check too")
    args = ap.parse_args()
    import sympy as sp
    from fpl_verify.solvers import Constraint, Query, get_backend

    from fpl_verify.certificate import load_certificate
    from fpl_verify.files import load_policy
    from fpl_verify.interval_kernel import runtime

    runtime()  # compiled once (or loaded from the cache) before anything is timed
    z = sp.Symbol("z")
    get_backend("ivk").solve(Query((z,), (0.0,), (1.0,), (Constraint(z - 2, ">="),)))
    results: dict = {"uptime": _uptime(), "rates": [], "budget": args.budget, "kept": {}}
    previous = ROOT / "benchmarks" / "results" / "interval_kernel.json"
    if args.only_recheck and previous.is_file():  # the other sections kept from the last run
        old = json.loads(previous.read_text())
        when = old.get("measured", {})
        results["kept"] = {}
        for key in ("rates", "car", "car_verdict", "start"):
            if key in old and (key != "start" or args.no_start) and \
                    (key != "car_verdict" or not args.car_verdict):
                results[key] = old[key]
                results["kept"][key] = when.get(key, old.get("uptime", "?"))
        results["budget"] = old.get("budget", args.budget)
    results["measured"] = {k: results["kept"].get(k, results["uptime"])
                           for k in ("rates", "car", "car_verdict", "start", "recheck")}
    duffing = (load_certificate(ROOT / "proofs" / "duffing_pd.cert.json"),
               load_policy(ROOT / "proofs" / "duffing_pd.policy.json"))
    car = car_shrunk()
    fan = fan_local()
    cases = [("duffing", duffing, None),
             ("car (learned, shrunk I)", car,
              ("decrease[u1=lo,u2=free]", "decrease[u1=free,u2=free]")),
             ("ducted fan (learned, small levels)", fan,
              ("decrease[u_c=lo,u_s=lo]", "decrease[u_c=free,u_s=free]"))]
    if not args.only_recheck:
        for case, (cert, pol), names in cases:
            for name, q in decrease_queries(cert, pol, names):
                results["rates"].append(rate_row(case, name, q, args.budget))
    results["recheck"] = recheck_rows()
    if not args.no_start:
        results["start"] = start_cost()
    if not args.no_car_check and not args.only_recheck:
        results["car"] = car_check()
    if not args.no_car_check and (not args.only_recheck or args.car_verdict):
        results["car_verdict"] = car_verdict()
    results["uptime_end"] = _uptime()
    write(results, args)


if __name__ == "__main__":
    main()
