"""Seconds and boxes per backend on decrease-style Lyapunov queries of toy systems, 2-D to 5-D.

Each toy system is a chain of damped, coupled oscillators with quadratic and cubic
terms (polynomial, so every backend takes it):

    x_i' = -x_i/2 + x_{i+1} - x_{i-1} + q x_{i+1}^2 / 2 - c x_i^3 / 4

Two families: "cubic" (q = 0, c = 2: z3 and cvc5 manage it) and "mixed" (q = c = 2:
harder for the SMT solvers, and it makes codac branch).

V = x'Px solves the Lyapunov equation of the linear part (P rounded to exact
rationals), B = [-1, 1]^n, c_out the largest level set of V inside B,
c_in = c_out / 10, and the decrease query (DESIGN.md section 3) asks for x in B with
c_in <= V(x) <= c_out and grad V(x) . f(x) >= -eps (eps = 1e-3). It is unsat (the
property holds); a "false" variant uses eps = 1 so that a counterexample exists.

Run:  .venv/bin/python benchmarks/solvers.py [--max-dim 5] [--timeout 30]
Prints one line per (family, dimension, backend), the codac 1- and 2-process times on
the same query in the same run and their ratio, and writes benchmarks/results/solvers.json.
The machine's load average is printed: other jobs on the 2 cores distort the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg as sl
import sympy as sp
from fpl_verify.solvers import Constraint, Query, available_backends, get_backend

RESULTS = Path(__file__).parent / "results" / "solvers.json"


def toy_decrease(n: int, quadratic: float = 2.0, cubic: float = 2.0, eps: float = 1e-3,
                 ) -> Query:
    """The decrease query of the n-D toy chain (see the module docstring)."""
    xs = sp.symbols(f"x1:{n + 1}")
    A = np.zeros((n, n))
    for i in range(n):
        A[i, i] = -0.5
        if i + 1 < n:
            A[i, i + 1], A[i + 1, i] = 1.0, -1.0
    qa, ca = sp.nsimplify(quadratic), sp.nsimplify(cubic)
    f = []
    for i in range(n):
        lin = sum(sp.nsimplify(A[i, j]) * xs[j] for j in range(n))
        f.append(lin + qa * xs[(i + 1) % n] ** 2 / 2 - ca * xs[i] ** 3 / 4)
    P = sl.solve_continuous_lyapunov(A.T, -np.eye(n))
    Pr = sp.Matrix(n, n, lambda i, j: sp.Rational(P[i, j]).limit_denominator(1000))
    x = sp.Matrix(xs)
    V = sp.expand((x.T * Pr * x)[0])
    dV = sp.expand(sum(sp.diff(V, xs[i]) * f[i] for i in range(n)))
    Pinv = np.linalg.inv(np.array(Pr, dtype=float))
    c_out = sp.Rational(1 / float(np.max(np.diag(Pinv)))).limit_denominator(1000)
    c_in = c_out / 10
    cons = (Constraint(V - c_in, ">="), Constraint(V - c_out, "<="),
            Constraint(dV + sp.nsimplify(eps), ">="))
    kind = "mixed" if quadratic else "cubic"
    return Query(tuple(xs), (-1,) * n, (1,) * n, cons, name=f"toy{n}-{kind}")


def run(backend: str, query: Query, timeout: float, **options) -> dict:
    be = get_backend(backend, **options)
    t = time.perf_counter()
    ans = be.solve(query, delta=1e-3, timeout=timeout)
    return {"backend": backend, "query": query.name, "status": ans.status,
            "seconds": round(time.perf_counter() - t, 4),
            "boxes": ans.stats.get("boxes"), "contractions": ans.stats.get("contractions"),
            "reason": ans.reason[:80], **{f"opt_{k}": v for k, v in options.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-dim", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds per query")
    ap.add_argument("--repeat", type=int, default=3, help="alternating 1/2-process runs")
    ap.add_argument("--only-parallel", action="store_true", help="just the 1 vs 2 ratio")
    args = ap.parse_args(argv)
    avail = available_backends()
    for name, (ok, why) in avail.items():
        print(f"# {name}: {'ok' if ok else 'unavailable'} ({why})")
    print(f"# load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    rows = []
    families = () if args.only_parallel else (("cubic", 0.0), ("mixed", 2.0))
    for family, quadratic in families:
        for n in range(2, args.max_dim + 1):
            q = toy_decrease(n, quadratic=quadratic)
            for name in ("codac", "z3", "cvc5", "dreal"):
                if not avail[name][0]:
                    continue
                opts = {"processes": 1} if name == "codac" else {}
                rows.append(run(name, q, args.timeout, **opts))
                r = rows[-1]
                print(f"{family} {n}-D {name:6s} {r['status']:9s} {r['seconds']:9.3f} s  "
                      f"boxes {r['boxes']}  contractions {r['contractions']}", flush=True)
    # codac with 2 processes against 1, same query, same run (the pool starts after 0.5 s)
    for n in sorted({4, args.max_dim}):
        q = toy_decrease(n)
        ratios = []
        for _ in range(args.repeat):
            pair = [run("codac", q, 10 * args.timeout, processes=p) for p in (1, 2)]
            rows += pair
            ratios.append(pair[0]["seconds"] / pair[1]["seconds"])
            print(f"mixed {n}-D codac 1 process {pair[0]['seconds']:.3f} s, 2 processes "
                  f"{pair[1]['seconds']:.3f} s ({pair[1]['status']}, boxes "
                  f"{pair[1]['boxes']}): ratio {ratios[-1]:.2f}", flush=True)
        print(f"mixed {n}-D codac speed-up 2 vs 1 process: median {np.median(ratios):.2f}x "
              f"(load average {os.getloadavg()[0]:.2f})", flush=True)
    # a false property (eps = 1): each backend should find a counterexample
    q = toy_decrease(3, eps=1.0)
    for name in () if args.only_parallel else ("codac", "z3", "cvc5"):
        if avail[name][0]:
            r = run(name, q, args.timeout, **({"processes": 1} if name == "codac" else {}))
            rows.append(r)
            print(f"false 3-D {name:6s} {r['status']:9s} {r['seconds']:.3f} s")
    print(f"# load average after: {os.getloadavg()[0]:.2f}")
    out = RESULTS.with_name("solvers_parallel.json") if args.only_parallel else RESULTS
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1) + "\n")
    print(f"# wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
