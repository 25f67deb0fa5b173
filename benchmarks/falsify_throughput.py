"""Throughput of the falsifier's simulator, against a hand-written numba loop and numpy.

Run: ``.venv/bin/python benchmarks/falsify_throughput.py [--states 100000] [--samples 1000000]``

Prints state-steps per second (RK4 steps of one initial state) for one car and four
cars (examples/car.py make_problem(4), block-diagonal copies of the one-car gain of
examples/car.policy.json), for

* ``kernel``: fpl_verify.simulate's generated numba kernel (what ``falsify`` runs),
* ``reference``: a hand-written numba ``prange`` loop of the car dynamics (same
  semantics: continuous saturated policy, RK4, stop in G or outside X),
* ``numpy``: the numpy reference path of fpl_verify.simulate,

all in the same run, as ratios to the kernel; once with the real goal G (traces stop
early, as in falsification) and once with G shrunk to a point (every trace runs the
full horizon T = 10 s at h = 0.05, 200 steps). Then the wall time of ``falsify`` with
10^6 one-car samples (corners, faces, 8 adversarial searches, 1000 iterations) of
examples/car.policy.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

from car import make_problem  # noqa: E402

from fpl_verify.basis import Basis, Policy  # noqa: E402
from fpl_verify.falsifier import falsify  # noqa: E402
from fpl_verify.files import load_policy  # noqa: E402
from fpl_verify.problem import Box  # noqa: E402
from fpl_verify.simulate import batch_simulate, kernel_for, resolve_grid  # noqa: E402


@numba.njit(parallel=True, error_model="numpy")
def reference(X0, K, ulo, uhi, xlo, xhi, glo, ghi, h, steps, cars):
    """Hand-written l-car RK4 loop, gain K (2, 4) per car: status (B,), stop step (B,)."""
    B = X0.shape[0]
    n = 4 * cars
    status = np.ones(B, np.int8)
    stop = np.full(B, steps, np.int64)
    nblk = min(B, 1024)
    size = (B + nblk - 1) // nblk
    for blk in numba.prange(nblk):
        x = np.empty(n)
        z = np.empty(n)
        acc = np.empty(n)
        d = np.empty(n)
        for b in range(blk * size, min(B, (blk + 1) * size)):
            for i in range(n):
                x[i] = X0[b, i]
            for s in range(steps + 1):
                in_g = True
                in_x = True
                for i in range(n):
                    if not (glo[i] <= x[i] <= ghi[i]):
                        in_g = False
                    if not (xlo[i] <= x[i] <= xhi[i]):
                        in_x = False
                if in_g or not in_x or s == steps:
                    stop[b] = s
                    status[b] = 0 if in_g else (2 if not in_x else 1)
                    break
                for i in range(n):
                    z[i] = x[i]
                    acc[i] = 0.0
                for stage in range(4):
                    for c in range(cars):
                        o = 4 * c
                        y, v, a, bb = z[o], z[o + 1], z[o + 2], z[o + 3]
                        u1 = K[0, 0] * y + K[0, 1] * v + K[0, 2] * a + K[0, 3] * bb
                        u2 = K[1, 0] * y + K[1, 1] * v + K[1, 2] * a + K[1, 3] * bb
                        u1 = min(max(u1, ulo[2 * c]), uhi[2 * c])
                        u2 = min(max(u2, ulo[2 * c + 1]), uhi[2 * c + 1])
                        d[o] = (10.0 + v) * math.sin(a)
                        d[o + 1] = u1
                        d[o + 2] = (10.0 + v) * bb / 3.0
                        d[o + 3] = u2
                    w = 1.0 if stage == 0 or stage == 3 else 2.0
                    for i in range(n):
                        acc[i] += w * d[i]
                    if stage < 3:
                        f = 0.5 * h if stage < 2 else h
                        for i in range(n):
                            z[i] = x[i] + f * d[i]
                for i in range(n):
                    x[i] += (h / 6.0) * acc[i]
    return status, stop


def block_policy(one: Policy, cars: int) -> Policy:
    problem = make_problem(cars)
    basis = Basis.affine(problem)
    theta = np.zeros((2 * cars, 1 + 4 * cars))
    for c in range(cars):
        theta[2 * c : 2 * c + 2, 1 + 4 * c : 5 + 4 * c] = one.theta[:, 1:]
    return Policy(problem, basis, theta)


def timed(fn, repeat: int):
    best, out = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def compare(policy: Policy, X0: np.ndarray, label: str, repeat: int, numpy_states: int) -> None:
    p = policy.problem
    cars = p.n // 4
    h, steps = resolve_grid(p, None, None)
    K = policy.theta[:2, 1:5].copy()
    args = (K, p.input_box.lower, p.input_box.upper, p.domain.lower, p.domain.upper,
            p.goal_set.lower, p.goal_set.upper, h, steps, cars)
    t0 = time.perf_counter()
    reference(X0[:2], *args)
    ref_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    kernel_for(p, policy.basis)
    ker_compile = time.perf_counter() - t0
    tk, rk = timed(lambda: batch_simulate(policy, X0, backend="numba"), repeat)
    tr, (status, stop) = timed(lambda: reference(X0, *args), repeat)
    Xn = X0[:numpy_states]
    tn, rn = timed(lambda: batch_simulate(policy, Xn, backend="numpy"), 1)
    agree = np.mean((status == rk.status) & (stop == rk.steps))
    sk = rk.state_steps / tk
    sr = int(stop.sum()) / tr
    sn = rn.state_steps / tn
    print(f"{label:28s} {len(X0):>7d} states, {rk.state_steps / len(X0):6.1f} steps/trace | "
          f"kernel {sk / 1e6:6.1f} M/s | reference {sr / 1e6:6.1f} M/s "
          f"(kernel/reference {sk / sr:4.2f}) | numpy {sn / 1e6:5.1f} M/s "
          f"(kernel/numpy {sk / sn:4.1f}) | agree {agree:.4f} | "
          f"compile kernel {ker_compile:.1f} s, reference {ref_compile:.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=100_000)
    ap.add_argument("--numpy-states", type=int, default=20_000)
    ap.add_argument("--samples", type=int, default=10**6)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"numba {numba.__version__}, {numba.config.NUMBA_NUM_THREADS} threads; "
          f"best of {args.repeat} runs; state-steps per second; "
          f"load average {os.getloadavg()[0]:.1f}")
    one = load_policy(ROOT / "examples" / "car.policy.json")
    rng = np.random.default_rng(0)
    for cars in (1, 4):
        pol = one if cars == 1 else block_policy(one, cars)
        p = pol.problem
        X0 = p.initial_set.sample(rng, args.states // cars)
        compare(pol, X0, f"{cars} car(s), stop in G", args.repeat, args.numpy_states // cars)
        point = Box((-1e-12,) * p.n, (1e-12,) * p.n)  # unreachable: full horizon
        full = Policy(dataclasses.replace(p, goal_set=point), pol.basis, pol.theta)
        compare(full, X0[: args.states // (4 * cars)], f"{cars} car(s), full horizon",
                args.repeat, args.numpy_states // (4 * cars))
    t0, c0 = time.perf_counter(), time.process_time()
    r = falsify(one, samples=args.samples, seed=0)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    phases = ", ".join(f"{k} {v:.2f} s" for k, v in r.phase_seconds)
    print(f"falsify, 1 car, {args.samples} samples: {wall:.2f} s wall, {cpu:.2f} s CPU "
          f"({phases}); {r.simulations} simulations, {r.state_steps / 1e6:.1f} M state-steps, "
          f"{r.searches} searches, {r.iterations} iterations; {r.summary()}")
    print(f"load average {os.getloadavg()[0]:.1f} at the end (other processes share the cores: "
          "compare ratios, and CPU seconds / threads for an idle machine)")


if __name__ == "__main__":
    main()
