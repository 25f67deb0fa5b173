"""Milliseconds per demonstrator query: ipopt against the faster options, in one run.

    .venv/bin/python benchmarks/demonstrator.py [--states 30] [--cars 1 2 3 4] [--no-fan]

For 1 to 4 cars (examples/car.py make_problem(l)) and the ducted fan, on the same random
states of I: a cold query (u*, V*, grad V*, U_lambda; the equilibrium guess) and a warm
one (the next state of an MPC run, started from the shifted plan), per solver:

* ipopt           in this process (the reference; the ratio column is ipopt / this)
* sqpmethod       qrqp, eigen-clipped exact Hessian, in this process
* fatrop          in this process (no protection against its hangs)
* auto            the default: fatrop in a killable worker process (pipe round trip)
* auto batch      solve_batch over all states, shared by the worker processes

A failed solve falls back (to ipopt) inside the timing, as it would in use; the fallback
count is printed. V* of every option is compared with ipopt's (max relative difference).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "examples"))

from fpl_verify.demonstrator import Demonstrator, DemonstratorFailure, NoDecrease  # noqa: E402
from fpl_verify.files import load_problem  # noqa: E402


def _time_queries(dem: Demonstrator, X, warm=None):
    """(ms per query, values, fallbacks) for queries at the rows of X."""
    vals, falls = [], 0
    t = time.perf_counter()
    for i, x in enumerate(X):
        try:
            sol = dem.solve(x, warm=None if warm is None else warm[i])
        except DemonstratorFailure:
            vals.append(np.nan)
            falls += 1
            continue
        try:
            dem._demonstration(sol)  # U_lambda (D2 may fail: the work is the same)
        except NoDecrease:
            pass
        vals.append(sol.value)
        falls += sol.solver != dem.primary
    return (time.perf_counter() - t) / len(X) * 1e3, np.array(vals), falls


def bench(name, problem, states: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    X = problem.initial_set.sample(rng, states)
    rows = []
    with Demonstrator(problem, solver="ipopt", processes=0) as ref:
        # Warm-start pairs: (x_k's plan, x_{k+1}) along MPC runs from the first states.
        pairs = []
        for x0 in X[: max(1, states // 10)]:
            tr = ref.trajectory(x0)
            for k in range(len(tr.inputs)):
                pairs.append((tr.states[k], tr.states[k + 1]))
        pairs = pairs[: 3 * states]
        prev = [ref.solve(a) for a, _ in pairs]
        Xw = np.array([b for _, b in pairs])
        ref.solve(X[0])  # build outside the timing
        t_ref, v_ref, f_ref = _time_queries(ref, X)
        tw_ref, vw_ref, _ = _time_queries(ref, Xw, prev)
    options = [("ipopt", dict(solver="ipopt", processes=0)),
               ("sqpmethod", dict(solver="sqpmethod", processes=0)),
               ("fatrop", dict(solver="fatrop", processes=0)),
               ("auto", dict())]
    for label, kw in options:
        with Demonstrator(problem, **kw) as dem:
            dem.solve(X[0])  # build (and start the workers) outside the timing
            if label == "ipopt":
                tc, vc, fc, tw, vw = t_ref, v_ref, f_ref, tw_ref, vw_ref
            else:
                tc, vc, fc = _time_queries(dem, X)
                tw, vw, _ = _time_queries(dem, Xw, prev)
            rows.append(dict(problem=name, option=label, cold=tc, warm=tw, fallbacks=fc,
                             dv=float(np.nanmax(np.abs(vc - v_ref) / np.maximum(1, np.abs(v_ref)))),
                             ratio_cold=t_ref / tc, ratio_warm=tw_ref / tw))
            if label == "auto":
                dem.solve_batch(X[:4])  # start the second worker outside the timing
                t = time.perf_counter()
                sols = dem.solve_batch(X)
                tb = (time.perf_counter() - t) / len(X) * 1e3
                vb = np.array([getattr(s, "value", np.nan) for s in sols])
                rows.append(dict(problem=name, option="auto batch", cold=tb, warm=np.nan,
                                 fallbacks=sum(getattr(s, "solver", "") != "fatrop"
                                               for s in sols),
                                 dv=float(np.nanmax(np.abs(vb - v_ref)
                                                    / np.maximum(1, np.abs(v_ref)))),
                                 ratio_cold=t_ref / tb, ratio_warm=np.nan))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=30)
    ap.add_argument("--cars", type=int, nargs="*", default=[1, 2, 3, 4])
    ap.add_argument("--no-fan", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from car import make_problem

    problems = [(f"car x{c}", make_problem(c)) for c in args.cars]
    if not args.no_fan:
        problems.append(("ducted fan", load_problem(ROOT / "examples" / "ducted_fan.json")))
    print(f"# demonstrator query times, {args.states} random states of I each, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at the start")
    head = (f"{'problem':12s} {'option':11s} {'cold ms':>8s} {'ipopt/x':>8s} {'warm ms':>8s} "
            f"{'ipopt/x':>8s} {'fallbk':>6s} {'max rel dV':>10s}")
    print(head)
    print("-" * len(head))
    for name, problem in problems:
        for r in bench(name, problem, args.states, args.seed):
            warm = "" if np.isnan(r["warm"]) else f"{r['warm']:8.2f} {r['ratio_warm']:8.2f}"
            print(f"{r['problem']:12s} {r['option']:11s} {r['cold']:8.2f} {r['ratio_cold']:8.2f} "
                  f"{warm:17s} {r['fallbacks']:6d} {r['dv']:10.1e}", flush=True)
    print(f"# load average {os.getloadavg()[0]:.2f} at the end (other work on the machine "
          "slows every row alike; compare the ratios)")


if __name__ == "__main__":
    main()
