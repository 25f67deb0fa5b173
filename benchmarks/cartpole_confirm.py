"""The cart-pole proof confirmed the boring way: scipy's DOP853 (rtol 1e-10) on the
closed loop written out again here in numpy (Florian's equations, the force clipped to
the limit), from I's 16 corners and N random states of I: every trace enters G by the
certificate's bound and stays inside X up to T.

    .venv/bin/python benchmarks/cartpole_confirm.py [--random 1000] [--seed 0]

Reads examples/cartpole.json (I, G, X, T, the limit), the shipped policy
proofs/cartpole.policy.json (its gains) and proofs/cartpole.cert.json (the bound).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

ROOT = Path(__file__).resolve().parents[1]
MC, MP, L, G = 1.0, 0.1, 0.5, 9.8  # examples/cartpole.py's constants


def rhs(K, fmax):
    def f(t, s):
        x, v, th, om = s
        F = min(max(float(K @ s), -fmax), fmax)
        a = (F + MP * L * om * om * math.sin(th)) / (MC + MP)
        alpha = (G * math.sin(th) - math.cos(th) * a) / (
            L * (4.0 / 3.0 - MP * math.cos(th) ** 2 / (MC + MP)))
        return [v, a - MP * L * alpha * math.cos(th) / (MC + MP), om, alpha]
    return f


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--random", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    prob = json.loads((ROOT / "examples" / "cartpole.json").read_text())
    pol = json.loads((ROOT / "proofs" / "cartpole.policy.json").read_text())
    cert = json.loads((ROOT / "proofs" / "cartpole.cert.json").read_text())
    K = np.array(pol["theta"][0], float)
    fmax = float(prob["input_box"]["hi"][0])
    Ilo, Ihi = (np.array(prob["initial_set"][k], float) for k in ("lo", "hi"))
    Glo, Ghi = (np.array(prob["goal_set"][k], float) for k in ("lo", "hi"))
    Xlo, Xhi = (np.array(prob["domain"][k], float) for k in ("lo", "hi"))
    T, bound = float(prob["horizon"]), float(cert["reach_time"])
    rng = np.random.default_rng(args.seed)
    starts = [np.array(c) for c in itertools.product(*zip(Ilo, Ihi))]
    starts += list(Ilo + (Ihi - Ilo) * rng.random((args.random, 4)))
    f = rhs(K, fmax)
    ts = np.linspace(0.0, T, int(T / 1e-3) + 1)
    worst_t, worst_x0, peak, bad = 0.0, None, np.zeros(4), []
    t0 = time.perf_counter()
    for x0 in starts:
        sol = solve_ivp(f, (0.0, T), x0, method="DOP853", rtol=1e-10, atol=1e-12, t_eval=ts)
        S = sol.y.T
        inside_G = np.all((S >= Glo) & (S <= Ghi), axis=1)
        hit = float(ts[np.argmax(inside_G)]) if inside_G.any() else math.inf
        in_X = bool(np.all((S >= Xlo) & (S <= Xhi)))
        peak = np.maximum(peak, np.abs(S).max(0))
        if hit > worst_t:
            worst_t, worst_x0 = hit, x0
        if not (sol.success and in_X and hit <= bound):
            bad.append((x0, hit, in_X, sol.status))
    print(f"{len(starts)} traces (16 corners, {args.random} random), DOP853 rtol 1e-10, "
          f"{time.perf_counter() - t0:.1f} s")
    print(f"gains K = {K.tolist()}, |F| <= {fmax:g} N; certificate bound {bound:.4g} s, T = {T:g} s")
    print(f"worst first entry into G: {worst_t:.3f} s from x0 = {np.round(worst_x0, 4).tolist()}")
    print(f"largest |state| on any trace: {np.round(peak, 4).tolist()}")
    print(f"traces outside X, or not in G by the bound: {len(bad)}")
    for x0, hit, in_X, st in bad[:10]:
        print("  ", np.round(x0, 4).tolist(), hit, in_X, st)


if __name__ == "__main__":
    main()
