"""Seconds of the learner's MVE: the native interior-point solver against cvxpy + SCS.

Run:  .venv/bin/python benchmarks/mve.py [--full] [--threads] [--many] [--loop]
                                          [--eps 1e-9] [--sizes 10 36 78 136]

Random polytopes as in the learning loop's size range: the box [-1, 1]^K and 7K
random cuts at distance 0.05-0.6 from the origin (8K rows in all), for
K = 10, 36, 78, 136 (the car with 1-4 cars has K = 10, 36, 78, 136 affine
parameters). For each K one line: the Chebyshev LP (scipy HiGHS) seconds, the
native seconds (median of 3) and iterations, cvxpy/SCS seconds (eps 1e-9), both
log dets, their difference, the distance of the centres in units of the native
ellipsoid, and the ratio cvxpy / native. (SCS's eps decides its time: at 1e-9 it
needs about 1000 iterations at K = 78.) cvxpy is skipped at K = 136 unless
--full (it takes minutes there).

--threads  also times the native solver with the BLAS threads left alone (2 here)
           against its default of one thread, as a ratio.
--many     polytopes with 3000 rows (K = 10, 36, 136): the exact working set
           against the full m x m system (K <= 36: the full one takes seconds).
--loop     a cutting-plane run of fpl_verify.learner.Learner (a cut through each
           candidate plus two looser rows per iteration, Delta 100, delta 1e-4)
           and its seconds per candidate.
--replay CHECKPOINT --cars L --basis linear|affine [--last N]
           the learner's MVEs of a real learning run (the car, a checkpoint written
           by learn(checkpoint=...)): Theta from the samples (relaxation level 0) is
           grown one sample at a time over the last N samples; each step times the
           Learner's candidate (warm: its working set starts from the rows near the
           last MVE, its start point and radius come from the last MVE when they
           can) against a cold Chebyshev LP + mve_native on the same rows (the
           working set from the rows nearest the start point), and prints both,
           their ratio, the rows of both final working sets, and the distance of
           the centres in units of the cold ellipsoid.
           --against FILE: the cold solver is the mve.py in FILE (e.g. main's, from
           `git show main:fpl_verify/mve.py > /tmp/mve_main.py`) with the learner's
           fallbacks of that version (all rows when the working set fails).
           --saturation-rows: instead, the learner with the rows its MVE needs
           (loop.ThetaRows, lazy, learn's default) against the learner with all 2^p
           rows of every saturated decrease row, both grown one sample at a time and
           warm, as the loop grows them; rows held, seconds, their ratio, the
           distance of the centres and the log det difference.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fpl_verify.learner import Learner, NoCandidate  # noqa: E402
from fpl_verify.mve import chebyshev, mve_cvxpy, mve_native  # noqa: E402


def polytope(K: int, rows: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The box [-1, 1]^K and rows - 2K random cuts: A (rows, K), b (rows,)."""
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(rows - 2 * K, K))
    G /= np.linalg.norm(G, axis=1)[:, None]
    A = np.vstack([np.eye(K), -np.eye(K), G])
    b = np.concatenate([np.ones(2 * K), rng.uniform(0.05, 0.6, size=rows - 2 * K)])
    return A, b


def timed(fn, *args, repeat: int = 1, **kw):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def centre_distance(e1, e2) -> float:
    return float(np.linalg.norm(np.linalg.solve(e1.shape, e2.center - e1.center)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="run cvxpy at K = 136 too")
    ap.add_argument("--threads", action="store_true", help="compare BLAS threads")
    ap.add_argument("--many", action="store_true", help="3000-row polytopes")
    ap.add_argument("--loop", action="store_true", help="a Learner cutting-plane run")
    ap.add_argument("--eps", type=float, default=1e-9, help="SCS eps_abs = eps_rel")
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 36, 78, 136], help="K values")
    ap.add_argument("--replay", metavar="CHECKPOINT", help="a learning run's checkpoint")
    ap.add_argument("--cars", type=int, default=4)
    ap.add_argument("--basis", choices=("linear", "affine"), default="linear")
    ap.add_argument("--last", type=int, default=5, help="--replay: samples replayed")
    ap.add_argument("--against", metavar="FILE", help="--replay: an mve.py for the cold solver")
    ap.add_argument("--saturation-rows", action="store_true",
                    help="--replay: lazy saturation rows against all of them")
    args = ap.parse_args()
    if args.replay and args.saturation_rows:
        return replay_saturation_rows(args)
    if args.replay:
        return replay(args)

    print(f"SCS eps {args.eps:g}")
    print("K     rows  cheb_s  native_s  it   cvxpy_s   it_scs  logdet_native      "
          "logdet_cvxpy       diff      centre_dist  ratio")
    for K in args.sizes:
        A, b = polytope(K, 8 * K, seed=K)
        (_, _), t_lp = timed(chebyshev, A, b, repeat=3)
        nat, t_nat = timed(mve_native, A, b, repeat=3)
        line = f"{K:<4} {A.shape[0]:5d}  {t_lp:6.3f}  {t_nat:8.3f}  {nat.iterations:3d}"
        if K < 136 or args.full:
            ref, t_ref = timed(mve_cvxpy, A, b, eps=args.eps)
            line += (f"  {t_ref:8.2f}  {ref.iterations:6d}  {nat.log_det:16.9f}  "
                     f"{ref.log_det:16.9f}  {nat.log_det - ref.log_det:10.2e}  "
                     f"{centre_distance(nat, ref):10.2e}  {t_ref / t_nat:6.1f}x")
        else:
            line += f"  {'(skipped: --full)':>16}  {nat.log_det:16.9f}"
        print(line, flush=True)

    if args.threads:
        print("\nBLAS threads: native seconds with 1 thread (default) and with the "
              "library's own setting")
        for K in (36, 78, 136):
            A, b = polytope(K, 8 * K, seed=K)
            _, t1 = timed(mve_native, A, b, repeat=3)
            _, tn = timed(mve_native, A, b, repeat=3, threads=None)
            print(f"K={K:<4} 1 thread {t1:.3f} s   default {tn:.3f} s   ratio {tn / t1:.2f}x",
                  flush=True)

    if args.many:
        print("\n3000 rows: working set (default) against the full m x m system")
        for K in (10, 36, 136):
            A, b = polytope(K, 3000, seed=K + 1)
            ws, t_ws = timed(mve_native, A, b)
            line = (f"K={K:<4} working set {t_ws:7.3f} s ({ws.rows_used} rows, "
                    f"{ws.iterations} it)")
            if K <= 36:
                full, t_full = timed(mve_native, A, b, full_rows=10**6)
                line += (f"   full {t_full:7.2f} s   logdet diff "
                         f"{ws.log_det - full.log_det:.1e}   ratio {t_full / t_ws:.1f}x")
            print(line, flush=True)

    if args.loop:
        print("\nLearner cutting-plane run (seconds per candidate: LP + MVE)")
        for K, n in ((36, 100), (136, 40)):
            rng = np.random.default_rng(K)
            L = Learner(K, theta_bound=100.0, min_radius=1e-4)
            secs = []
            for _ in range(n):
                try:
                    c = L.candidate()
                except NoCandidate:
                    break
                secs.append(c.seconds)
                g = rng.normal(size=K)
                extra = rng.normal(size=(2, K))
                L.add(np.vstack([g, extra]),
                      np.concatenate([[g @ c.theta], extra @ c.theta + rng.uniform(0.1, 50, 2)]))
            print(f"K={K:<4} {len(secs)} candidates, {L.rows} rows at the end: "
                  f"median {statistics.median(secs):.3f} s, max {max(secs):.3f} s, "
                  f"total {sum(secs):.1f} s", flush=True)
    return 0


def replay(args) -> int:
    import json

    sys.path.insert(0, str(ROOT / "examples"))
    import car

    from fpl_verify.basis import Basis
    from fpl_verify.learner import sample_constraints
    from fpl_verify.loop import compatibility_rows

    cold_mve = mve_native
    if args.against:
        import importlib.util

        spec = importlib.util.spec_from_file_location("fpl_verify._mve_against", args.against)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # its dataclasses look their module up
        spec.loader.exec_module(module)

        def cold_mve(G, h, *, x0, keep):  # the learner's first two attempts of that version
            try:
                return module.mve_native(G, h, x0=x0, keep=keep)
            except module.SolverFailure:
                return module.mve_native(G, h, x0=x0, full_rows=G.shape[0])

    problem = car.make_problem(args.cars)
    basis = Basis.affine(problem) if args.basis == "affine" else Basis.linear(problem)
    m = problem.m
    samples = json.loads(Path(args.replay).read_text())["samples"]
    learner = Learner(m * basis.size, theta_bound=problem.learning.theta_bound,
                      min_radius=problem.learning.min_radius)

    def add(s) -> None:
        A, b = compatibility_rows(np.array(s["A"]), np.array(s["b"]), m,
                                  u_star=np.array(s["u_star"]))
        learner.add(*sample_constraints(A, b, basis.block_features(np.array(s["x"]), m)))

    first = max(1, len(samples) - args.last)
    for s in samples[:first]:
        add(s)
    learner.candidate()
    print(f"{len(samples)} samples, K = {learner.K}; replaying samples {first + 1}..{len(samples)}")
    print("samples  rows   warm_s  warm_rows  cold_s  cold_rows  cold/warm  centre_dist  "
          "logdet_diff")
    warm_total = cold_total = 0.0
    for j in range(first, len(samples)):
        add(samples[j])
        try:
            t0 = time.perf_counter()
            c = learner.candidate()
            t_warm = time.perf_counter() - t0
        except NoCandidate as exc:
            print(f"{j + 1:7d}  no candidate ({exc})")
            break
        G, h = learner.constraints()
        t0 = time.perf_counter()
        centre, _ = chebyshev(G, h)  # the cold learner's LP, then its MVE
        cold = cold_mve(G, h, x0=centre, keep=np.arange(2 * learner.K))
        t_cold = time.perf_counter() - t0
        warm_total += t_warm
        cold_total += t_cold
        print(f"{j + 1:7d}  {G.shape[0]:5d}  {t_warm:7.2f}  {c.ellipsoid.rows_used:9d}  "
              f"{t_cold:6.2f}  {cold.rows_used:9d}  {t_cold / t_warm:8.1f}x  "
              f"{centre_distance(cold, c.ellipsoid):11.2e}  "
              f"{c.ellipsoid.log_det - cold.log_det:11.2e}", flush=True)
    print(f"total: warm {warm_total:.1f} s, cold {cold_total:.1f} s, "
          f"ratio {cold_total / max(warm_total, 1e-9):.1f}x")
    return 0


def replay_saturation_rows(args) -> int:
    import json

    sys.path.insert(0, str(ROOT / "examples"))
    import car

    from fpl_verify.basis import Basis
    from fpl_verify.loop import ThetaRows, saturation_set

    problem = car.make_problem(args.cars)
    basis = Basis.affine(problem) if args.basis == "affine" else Basis.linear(problem)
    m = problem.m
    samples = json.loads(Path(args.replay).read_text())["samples"]
    modes = {name: ThetaRows(Learner(m * basis.size, theta_bound=problem.learning.theta_bound,
                                     min_radius=problem.learning.min_radius), lazy=lazy)
             for name, lazy in (("lazy", True), ("all", False))}

    def add(s) -> None:
        rows = saturation_set(np.array(s["A"]), np.array(s["b"]), m, u_star=np.array(s["u_star"]))
        Phi = basis.block_features(np.array(s["x"]), m)
        for t in modes.values():
            t.add(rows, Phi)

    first = max(1, len(samples) - args.last)
    for s in samples[:first]:
        add(s)
    for t in modes.values():
        t.candidate()
    print(f"{len(samples)} samples, K = {m * basis.size}; replaying samples "
          f"{first + 1}..{len(samples)}")
    print("samples  lazy_rows  lazy_s  all_rows   all_s  all/lazy  centre_dist  logdet_diff")
    total = {"lazy": 0.0, "all": 0.0}
    for j in range(first, len(samples)):
        add(samples[j])
        c, sec = {}, {}
        try:
            for name, t in modes.items():
                t0 = time.perf_counter()
                c[name] = t.candidate()
                sec[name] = time.perf_counter() - t0
                total[name] += sec[name]
        except NoCandidate as exc:
            print(f"{j + 1:7d}  no candidate ({exc})")
            break
        print(f"{j + 1:7d}  {modes['lazy'].rows:9d}  {sec['lazy']:6.2f}  {modes['all'].rows:8d}  "
              f"{sec['all']:6.2f}  {sec['all'] / sec['lazy']:7.1f}x  "
              f"{centre_distance(c['all'].ellipsoid, c['lazy'].ellipsoid):11.2e}  "
              f"{c['lazy'].log_volume - c['all'].log_volume:11.2e}", flush=True)
    print(f"total: lazy {total['lazy']:.1f} s, all {total['all']:.1f} s, "
          f"ratio {total['all'] / max(total['lazy'], 1e-9):.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
