"""One policy evaluation against one MPC solve of the demonstrator, at the same states.

    .venv/bin/python benchmarks/policy_speed.py [--states 40] [-o benchmarks/results/policy_speed.md]

The paper's point: the learned policy replaces the MPC on the vehicle. For the car and
the ducted fan, on the same random states of I:

* MPC: the demonstrator's solve (u*, V*, grad V*) from a cold start, ipopt in this
  process, and the default ("auto": fatrop in a worker process, ipopt fallback);
* the policy sat_U(Theta phi(x)) for one state: numpy (the Policy object), numba
  (njit over the generated term function), C (export-c, gcc -O2) called through
  ctypes, and C in a C loop (no Python in between: the cost on a controller).

The ratio column is the MPC's (ipopt) time over the policy's.
"""

from __future__ import annotations

import argparse
import ctypes
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fpl_verify.demonstrator import Demonstrator  # noqa: E402
from fpl_verify.export_c import c_source  # noqa: E402
from fpl_verify.files import load_policy  # noqa: E402
from fpl_verify.simulate import generated_function  # noqa: E402

LOOP_DRIVER = r"""#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
void policy(const double *x, double *u);
int main(int argc, char **argv) {
    static double X[%(B)d][%(n)d] = {%(states)s};
    double u[%(m)d], acc = 0.0;
    long reps = %(reps)d, r; int i;
    struct timespec a, b;
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (r = 0; r < reps; ++r)
        for (i = 0; i < %(B)d; ++i) { X[i][0] += 1e-300 * acc; policy(X[i], u); acc += u[0]; }
    clock_gettime(CLOCK_MONOTONIC, &b);
    printf("%%.6g %%g\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec))
           / (double)(reps * %(B)d), acc);
    return 0;
}
"""


def per_call(fn, X, repeat: int) -> float:
    """Seconds per call of fn(x) over the rows of X, best of 3."""
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(repeat):
            for x in X:
                fn(x)
        best = min(best, (time.perf_counter() - t) / (repeat * len(X)))
    return best


def numba_policy(policy):
    import numba

    p, basis = policy.problem, policy.basis
    terms = numba.njit(generated_function("terms", [("x", p.states)], basis.terms))
    E = np.array(basis.exponents, dtype=np.int64)
    theta, lo, hi = policy.theta.copy(), p.input_box.lower.copy(), p.input_box.upper.copy()
    nt, K, m = len(basis.terms), basis.size, p.m

    @numba.njit(cache=False)
    def evaluate(x, out):
        t = np.empty(nt)
        terms(x, t)
        for i in range(m):
            s = 0.0
            for k in range(K):
                phi = 1.0
                for j in range(nt):
                    for _ in range(E[k, j]):
                        phi *= t[j]
                s += theta[i, k] * phi
            out[i] = min(max(s, lo[i]), hi[i])

    return evaluate


def c_policy(policy, tmp: Path, cc: str):
    src = tmp / "policy.c"
    src.write_text(c_source(policy))
    so = tmp / "libpolicy.so"
    subprocess.run([cc, "-O2", "-std=c99", "-shared", "-fPIC", "-o", str(so), str(src), "-lm"],
                   check=True)
    lib = ctypes.CDLL(str(so))
    lib.policy.restype = None
    lib.policy.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    return lib.policy


def c_loop_ns(policy, X, tmp: Path, cc: str) -> float:
    p = policy.problem
    states = ", ".join("{" + ", ".join(repr(float(v)) for v in x) + "}" for x in X)
    drv = tmp / "loop.c"
    drv.write_text(LOOP_DRIVER % {"B": len(X), "n": p.n, "m": p.m, "states": states,
                                  "reps": max(1, 2_000_000 // len(X))})
    exe = tmp / "loop"
    subprocess.run([cc, "-O2", "-std=c99", "-o", str(exe), str(drv), str(tmp / "policy.c"), "-lm"],
                   check=True)
    return min(float(subprocess.run([str(exe)], capture_output=True, text=True,
                                    check=True).stdout.split()[0]) for _ in range(3))


def mpc_ms(problem, X, solver: str) -> tuple[float, int]:
    with Demonstrator(problem, solver=solver) as dem:
        dem.solve(X[0])  # build and warm up
        t = time.perf_counter()
        fails = 0
        for x in X:
            try:
                dem.solve(x)
            except Exception:  # noqa: BLE001 - a failure is timed too
                fails += 1
        return (time.perf_counter() - t) / len(X) * 1e3, fails


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--states", type=int, default=40)
    ap.add_argument("-o", "--output", default=str(ROOT / "benchmarks/results/policy_speed.md"))
    args = ap.parse_args()
    cc = shutil.which("gcc") or shutil.which("cc")
    rows = []
    for name in ("car", "ducted_fan"):
        policy = load_policy(ROOT / f"examples/{name}.learned.policy.json")
        p = policy.problem
        X = p.initial_set.sample(np.random.default_rng(0), args.states)
        mpc_ipopt, f1 = mpc_ms(p, X, "ipopt")
        mpc_auto, f2 = mpc_ms(p, X, "auto")
        t_numpy = per_call(lambda x, f=policy: f(x[None, :]), X, 20)
        nb = numba_policy(policy)
        out = np.empty(p.m)
        nb(X[0], out)
        t_numba = per_call(lambda x, f=nb, o=out: f(x, o), X, 200)
        t_c = t_loop = float("nan")
        if cc:
            with tempfile.TemporaryDirectory() as d:
                fn = c_policy(policy, Path(d), cc)
                u = (ctypes.c_double * p.m)()
                XC = [x.ctypes.data_as(ctypes.POINTER(ctypes.c_double)) for x in X]
                t_c = per_call(lambda xp, f=fn, o=u: f(xp, o), XC, 200)
                t_loop = c_loop_ns(policy, X, Path(d), cc) * 1e-9
        rows.append((name, policy.basis.size, mpc_ipopt, mpc_auto, f1 + f2, t_numpy, t_numba,
                     t_c, t_loop))
        print(rows[-1], flush=True)
    lines = [
        "# One policy evaluation against one MPC solve (benchmarks/policy_speed.py)",
        "",
        f"{args.states} random states of I per system; MPC: a cold demonstrator solve "
        "(u*, V*, grad V*); policy: sat_U(Theta phi(x)) at one state. Shared 2-core machine "
        "(other jobs running), so the absolute numbers are noisy; the ratios are the point.",
        "",
        "| system | K per input | MPC ipopt (ms) | MPC auto (ms) | policy numpy (us) | "
        "policy numba (us) | policy C via ctypes (us) | policy C loop (ns) | "
        "ipopt / C loop | auto / C loop | ipopt / numpy |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, K, mi, ma, _fails, tn, tb, tc, tl in rows:
        lines.append(f"| {name} | {K} | {mi:.2f} | {ma:.2f} | {tn * 1e6:.1f} | {tb * 1e6:.2f} | "
                     f"{tc * 1e6:.2f} | {tl * 1e9:.0f} | {mi * 1e-3 / tl:.3g} | "
                     f"{ma * 1e-3 / tl:.3g} | {mi * 1e-3 / tn:.3g} |")
    lines += ["", "MPC solve failures (timed, fall back inside): "
              + ", ".join(f"{r[0]} {r[4]}" for r in rows), ""]
    Path(args.output).write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
