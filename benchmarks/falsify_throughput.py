"""Throughput of the falsifier's simulator, against a hand-written numba loop and numpy.

Run: ``.venv/bin/python benchmarks/falsify_throughput.py [--states 100000] [--samples 1000000]``

Prints state-steps per second (RK4 steps of one initial state) for one car
(examples/car.learned.policy.json, affine with a non-zero constant column) and four cars
(examples/car.py make_problem(4): block-diagonal copies of that policy, constant
included, and the same made dense by 1e-3 cross terms, as learned policies are), for

* ``kernel``: fpl_verify.simulate's generated numba kernel (what ``falsify`` runs),
* ``reference``: the best plain hand-written numba ``prange`` loops we could write
  for the car: every quantity a scalar local for one car, literal-size arrays allocated
  once per chunk for four; same job (status, stop step and failure score), same closed
  loop (the affine policy with its constant column, saturated at every RK4 stage),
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
from fpl_verify.simulate import (  # noqa: E402
    _weights,
    batch_simulate,
    kernel_for,
    resolve_grid,
)

# --- the references: the best plain numba loops we could write for the car ---------------
# Same job as the kernel (status, stop step and the failure score of each trace), same
# closed loop (the affine policy with its constant column, saturated, evaluated at every
# RK4 stage), prange over the states, no arrays inside the step loop for one car.


@numba.njit(parallel=True, error_model="numpy")
def reference1(X0, th, ulo, uhi, xlo, xhi, glo, ghi, qu, qx, hw, h, steps, scale):
    """One car, every quantity a scalar local; th (2, 5) = [constant, y, v, a, b]."""
    B = X0.shape[0]
    status = np.empty(B, np.int8)
    stop = np.empty(B, np.int64)
    cost = np.empty(B)
    c10, c11, c12, c13, c14 = th[0, 0], th[0, 1], th[0, 2], th[0, 3], th[0, 4]
    c20, c21, c22, c23, c24 = th[1, 0], th[1, 1], th[1, 2], th[1, 3], th[1, 4]
    lo1, hi1, lo2, hi2 = ulo[0], uhi[0], ulo[1], uhi[1]
    hh, h6 = 0.5 * h, h / 6.0
    for b in numba.prange(B):
        y, v, a, w = X0[b, 0], X0[b, 1], X0[b, 2], X0[b, 3]
        c = 0.0
        st = 1
        for s in range(steps + 1):
            in_g = (glo[0] <= y <= ghi[0] and glo[1] <= v <= ghi[1] and glo[2] <= a <= ghi[2]
                    and glo[3] <= w <= ghi[3])
            in_x = in_g or (xlo[0] <= y <= xhi[0] and xlo[1] <= v <= xhi[1]
                            and xlo[2] <= a <= xhi[2] and xlo[3] <= w <= xhi[3])
            if in_g or not in_x or s == steps:
                c += hw[0] * y * y + hw[1] * v * v + hw[2] * a * a + hw[3] * w * w
                stop[b] = s
                st = 0 if in_g else (2 if not in_x else 1)
                break
            u1 = min(max(c10 + c11 * y + c12 * v + c13 * a + c14 * w, lo1), hi1)
            u2 = min(max(c20 + c21 * y + c22 * v + c23 * a + c24 * w, lo2), hi2)
            c += scale * (qu[0] * u1 * u1 + qu[1] * u2 * u2 + qx[0] * y * y + qx[1] * v * v
                          + qx[2] * a * a + qx[3] * w * w)
            sp = 10.0 + v
            ky, kv, ka, kw = sp * math.sin(a), u1, sp * w / 3.0, u2
            zy, zv, za, zw = y + hh * ky, v + hh * kv, a + hh * ka, w + hh * kw
            u1 = min(max(c10 + c11 * zy + c12 * zv + c13 * za + c14 * zw, lo1), hi1)
            u2 = min(max(c20 + c21 * zy + c22 * zv + c23 * za + c24 * zw, lo2), hi2)
            sp = 10.0 + zv
            dy, dv, da, dw = sp * math.sin(za), u1, sp * zw / 3.0, u2
            ky, kv, ka, kw = ky + 2.0 * dy, kv + 2.0 * dv, ka + 2.0 * da, kw + 2.0 * dw
            zy, zv, za, zw = y + hh * dy, v + hh * dv, a + hh * da, w + hh * dw
            u1 = min(max(c10 + c11 * zy + c12 * zv + c13 * za + c14 * zw, lo1), hi1)
            u2 = min(max(c20 + c21 * zy + c22 * zv + c23 * za + c24 * zw, lo2), hi2)
            sp = 10.0 + zv
            dy, dv, da, dw = sp * math.sin(za), u1, sp * zw / 3.0, u2
            ky, kv, ka, kw = ky + 2.0 * dy, kv + 2.0 * dv, ka + 2.0 * da, kw + 2.0 * dw
            zy, zv, za, zw = y + h * dy, v + h * dv, a + h * da, w + h * dw
            u1 = min(max(c10 + c11 * zy + c12 * zv + c13 * za + c14 * zw, lo1), hi1)
            u2 = min(max(c20 + c21 * zy + c22 * zv + c23 * za + c24 * zw, lo2), hi2)
            sp = 10.0 + zv
            dy, dv, da, dw = sp * math.sin(za), u1, sp * zw / 3.0, u2
            y, v, a, w = y + h6 * (ky + dy), v + h6 * (kv + dv), a + h6 * (ka + da), \
                w + h6 * (kw + dw)
        status[b] = st
        cost[b] = c if st == 0 else np.inf
    return status, stop, cost


NC = 4  # cars of the 4-car reference (literal loop bounds: LLVM unrolls them)
NS, NI = 4 * NC, 2 * NC


@numba.njit(inline="always")
def _policy4(z, th, ulo, uhi, u):
    for i in range(NI):
        acc = th[i, 0]
        for j in range(NS):
            acc += th[i, j + 1] * z[j]
        u[i] = min(max(acc, ulo[i]), uhi[i])


@numba.njit(inline="always")
def _rhs4(z, u, d):
    for k in range(NC):
        sp = 10.0 + z[4 * k + 1]
        d[4 * k] = sp * math.sin(z[4 * k + 2])
        d[4 * k + 1] = u[2 * k]
        d[4 * k + 2] = sp * z[4 * k + 3] / 3.0
        d[4 * k + 3] = u[2 * k + 1]


@numba.njit(parallel=True, error_model="numpy")
def reference4(X0, th, ulo, uhi, xlo, xhi, glo, ghi, qu, qx, hw, h, steps, scale):
    """Four cars, a dense affine policy th (8, 17); small arrays of literal size allocated
    once per chunk of states (numba keeps no 16 named scalars by hand), prange over chunks."""
    B = X0.shape[0]
    status = np.empty(B, np.int8)
    stop = np.empty(B, np.int64)
    cost = np.empty(B)
    hh, h6 = 0.5 * h, h / 6.0
    chunks = min(B, 256)
    size = (B + chunks - 1) // chunks
    for ch in numba.prange(chunks):
        x = np.empty(NS)
        z = np.empty(NS)
        k = np.empty(NS)
        d = np.empty(NS)
        u = np.empty(NI)
        for b in range(ch * size, min(B, (ch + 1) * size)):
            for i in range(NS):
                x[i] = X0[b, i]
            c = 0.0
            st = 1
            for s in range(steps + 1):
                in_g = True
                for i in range(NS):
                    if not (glo[i] <= x[i] <= ghi[i]):
                        in_g = False
                        break
                in_x = True
                if not in_g:
                    for i in range(NS):
                        if not (xlo[i] <= x[i] <= xhi[i]):
                            in_x = False
                            break
                if in_g or not in_x or s == steps:
                    for i in range(NS):
                        c += hw[i] * x[i] * x[i]
                    stop[b] = s
                    st = 0 if in_g else (2 if not in_x else 1)
                    break
                _policy4(x, th, ulo, uhi, u)
                q = 0.0
                for i in range(NI):
                    q += qu[i] * u[i] * u[i]
                for i in range(NS):
                    q += qx[i] * x[i] * x[i]
                c += scale * q
                _rhs4(x, u, d)
                for i in range(NS):
                    k[i] = d[i]
                    z[i] = x[i] + hh * d[i]
                _policy4(z, th, ulo, uhi, u)
                _rhs4(z, u, d)
                for i in range(NS):
                    k[i] += 2.0 * d[i]
                    z[i] = x[i] + hh * d[i]
                _policy4(z, th, ulo, uhi, u)
                _rhs4(z, u, d)
                for i in range(NS):
                    k[i] += 2.0 * d[i]
                    z[i] = x[i] + h * d[i]
                _policy4(z, th, ulo, uhi, u)
                _rhs4(z, u, d)
                for i in range(NS):
                    x[i] = x[i] + h6 * (k[i] + d[i])
            status[b] = st
            cost[b] = c if st == 0 else np.inf
    return status, stop, cost


def block_policy(one: Policy, cars: int, dense: float = 0.0, seed: int = 0) -> Policy:
    """l block-diagonal copies of the one-car affine policy, constant column included; with
    ``dense`` > 0 every zero coefficient becomes a random one of that size (a dense policy,
    as the learner's centres are)."""
    problem = make_problem(cars)
    basis = Basis.affine(problem)
    theta = np.zeros((2 * cars, 1 + 4 * cars))
    for c in range(cars):
        theta[2 * c : 2 * c + 2, 0] = one.theta[:, 0]
        theta[2 * c : 2 * c + 2, 1 + 4 * c : 5 + 4 * c] = one.theta[:, 1:]
    if dense:
        noise = np.random.default_rng(seed).uniform(-dense, dense, theta.shape)
        theta = np.where(theta == 0, noise, theta)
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
    if cars not in (1, NC):
        raise SystemExit(f"no reference loop for {cars} cars")
    ref = reference1 if cars == 1 else reference4
    h, steps = resolve_grid(p, None, None)
    qu, qx, hw, scale = _weights(p, h)
    args = (np.ascontiguousarray(policy.theta), p.input_box.lower, p.input_box.upper,
            p.domain.lower, p.domain.upper, p.goal_set.lower, p.goal_set.upper, qu, qx, hw,
            h, steps, scale)
    t0 = time.perf_counter()
    ref(X0[:2], *args)
    ref_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    kernel_for(p, policy.basis)
    ker_compile = time.perf_counter() - t0
    # interleaved, best of ``repeat`` each: the load of the shared machine hits both alike
    tk = tr = math.inf
    for _ in range(repeat):
        t, rk = timed(lambda: batch_simulate(policy, X0, backend="numba"), 1)
        tk = min(tk, t)
        t, (status, stop, _cost) = timed(lambda: ref(X0, *args), 1)
        tr = min(tr, t)
    Xn = X0[:numpy_states]
    tn, rn = timed(lambda: batch_simulate(policy, Xn, backend="numpy"), 1)
    agree = np.mean((status == rk.status) & (stop == rk.steps))
    sk = rk.state_steps / tk
    sr = int(stop.sum()) / tr
    sn = rn.state_steps / tn
    print(f"{label:34s} {len(X0):>7d} states, {rk.state_steps / len(X0):6.1f} steps/trace | "
          f"kernel {sk / 1e6:6.1f} M/s | reference {sr / 1e6:6.1f} M/s "
          f"(kernel/reference {sk / sr:4.2f}) | numpy {sn / 1e6:5.1f} M/s "
          f"(kernel/numpy {sk / sn:4.1f}) | agree {agree:.4f} | "
          f"compile kernel {ker_compile:.1f} s, reference {ref_compile:.1f} s", flush=True)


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
    one = load_policy(ROOT / "examples" / "car.learned.policy.json")  # affine, constant != 0
    rng = np.random.default_rng(0)
    cases = [(1, one, "1 car"), (NC, block_policy(one, NC), f"{NC} cars block"),
             (NC, block_policy(one, NC, dense=1e-3), f"{NC} cars dense")]
    for cars, pol, name in cases:
        p = pol.problem
        X0 = p.initial_set.sample(rng, args.states // cars)
        compare(pol, X0, f"{name}, stop in G", args.repeat, args.numpy_states // cars)
        point = Box((-1e-12,) * p.n, (1e-12,) * p.n)  # unreachable: full horizon
        full = Policy(dataclasses.replace(p, goal_set=point), pol.basis, pol.theta)
        compare(full, X0[: args.states // (4 * cars)], f"{name}, full horizon",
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
