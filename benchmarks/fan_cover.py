"""Why the ducted fan's policy is not proven: the closed loop at its equilibrium, the region
of attraction search, and flowpipes from a cover of I straight into G, cell by cell.

    nice .venv/bin/python benchmarks/fan_cover.py [--policy examples/ducted_fan.learned.policy.json]
        [--seconds 600] [--parts 32] [--nodes 2000000] [--no-omega] [--abstract]

Prints: the equilibrium, the raw inputs' gradients there and the distance at which each
input reaches its bound; find_roa's outcome; then, for each of the ``parts`` cells of I,
the fraction of its volume whose flowpipes entered G within T (compiled taylor3 engine),
and why the rest did not. ``--abstract``: what the learning loop would do with the
unproven cells (the verifier's abstract counterexamples, ``learn --verifier composite``): the
MPC demonstrator at each cell's centre, and whether the policy lies in U_lambda there (no
witness: nothing for the learner) or not (a witness: a new constraint).
Figures: benchmarks/results/ducted_fan_cover.md.
"""

from __future__ import annotations

import argparse
import collections
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def saturation_report(policy) -> list[str]:
    """The raw inputs at the closed loop's equilibrium, their gradients (central
    differences), and how far from it (Euclidean, worst direction) each one saturates."""
    from fpl_verify.proving.analysis import closed_loop_equilibrium, closed_loop_jacobian

    pr = policy.problem
    c = closed_loop_equilibrium(policy)
    eig = np.linalg.eigvals(closed_loop_jacobian(policy, c))
    h = 1e-6
    raw0 = policy.raw(c[None])[0]
    J = np.array([(policy.raw((c + h * e)[None])[0] - policy.raw((c - h * e)[None])[0]) / (2 * h)
                  for e in np.eye(pr.n)]).T
    lo, hi = np.asarray(pr.input_box.lo), np.asarray(pr.input_box.hi)
    room = np.minimum(hi - raw0, raw0 - lo)
    lines = [f"equilibrium {np.array2string(c, precision=4)}",
             f"closed-loop eigenvalues {np.array2string(np.sort_complex(eig), precision=3)}"]
    for i, name in enumerate(pr.inputs):
        g = np.linalg.norm(J[i])
        lines.append(f"{name}: raw {raw0[i]:.4g} at the equilibrium, |grad| {g:.4g} "
                     f"(largest entry {np.abs(J[i]).max():.4g}), saturates {room[i] / g:.3g} "
                     f"from it (G's half-width: {np.min(pr.goal_set.width) / 2:.3g})")
    return lines


def main() -> None:
    from fpl_verify import reach
    from fpl_verify.files import load_policy
    from fpl_verify.proving import flowpipe as fp
    from fpl_verify.proving import roa

    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default=str(ROOT / "examples" / "ducted_fan.learned.policy.json"))
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--parts", type=int, default=32)
    ap.add_argument("--nodes", type=int, default=2_000_000)
    ap.add_argument("--no-omega", action="store_true", help="skip the Omega search")
    ap.add_argument("--abstract", action="store_true",
                    help="ask the demonstrator at the unproven cells' centres")
    args = ap.parse_args()
    policy = load_policy(args.policy)
    pr = policy.problem
    for line in saturation_report(policy):
        print(line)
    if not args.no_omega:
        t = time.monotonic()
        om = roa.find_roa(policy)
        print(f"Omega: {om.summary()} ({time.monotonic() - t:.0f} s)")
    st = fp.TaylorSettings(order=3, min_step=1e-4)
    loop = fp.loop_of(policy, st.order)
    _, cells = reach.presplit(pr.initial_set, args.parts)
    t0 = time.monotonic()
    res = fp.search(loop, cells, st, fp.Target.box(pr.goal_set), pr.domain, float(pr.horizon),
                    deadline=t0 + args.seconds, threads=2, max_nodes=args.nodes,
                    progress=lambda s: print(f"{s} ({time.monotonic() - t0:.0f} s)", flush=True))
    vol = np.array([np.prod(np.subtract(c.hi, c.lo)) for c in res])
    frac = float(np.dot(vol, [c.fraction for c in res]) / vol.sum())
    print(f"{time.monotonic() - t0:.0f} s: {frac:.3%} of I's volume proven into G, "
          f"{sum(c.reached for c in res)} of {len(res)} cells")
    print("| cell (lo .. hi) | proven | why not |\n|---|---|---|")
    for c in res:
        box = (", ".join(f"{v:.3g}" for v in c.lo) + " .. " + ", ".join(f"{v:.3g}" for v in c.hi))
        print(f"| {box} | {c.fraction:.2%} | {c.why or '-'} |")
    print(collections.Counter(c.why.split(" at t")[0] for c in res if not c.reached))
    print("steps (smooth, first-order, chord-Taylor):",
          np.sum([c.kinds for c in res], axis=0).tolist())
    if args.abstract:
        abstract_counterexamples(policy, [c for c in res if not c.reached])


def abstract_counterexamples(policy, cells) -> None:
    """The loop's witness search (fpl_verify.loop.find_witness) at each cell's centre."""
    from fpl_verify.demonstrator import Demonstrator
    from fpl_verify.loop import find_witness

    found = 0
    with Demonstrator(policy.problem, lam=policy.problem.learning.lam) as dem:
        for c in cells:
            x = 0.5 * (np.asarray(c.lo) + np.asarray(c.hi))
            d, note = find_witness(policy, dem, x[None, :])
            found += d is not None
            print(f"centre {np.array2string(x, precision=3)}: {note}")
    print(f"{found} of {len(cells)} unproven cells' centres are witnesses (pi(x) not in "
          "U_lambda(x)); the others give the learner nothing new")


if __name__ == "__main__":
    main()
