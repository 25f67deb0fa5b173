"""fpl-verify falsify POLICY: random and adversarial simulation (the paper's falsifier)."""

from __future__ import annotations

import json

HELP = ("look for an initial state in I from which the policy fails to reach G: the corners "
        "and faces of I, N random states, then S adversarial searches (trust-region Newton on the "
        "closed-loop cost, eq. opt-falsifier). Exit 0 if no counterexample is found "
        "(likely correct, not a proof), 1 with a counterexample (its x0 is printed for "
        "`fpl-verify simulate --x0=...`), 3 on bad input, 4 on a solver error")


def _count(text: str) -> int:
    """Integers, also written 1e6 or 10**6 / 10^6."""
    import argparse

    t = text.strip().replace("^", "**")
    try:
        if "**" in t:
            base, _, exp = t.partition("**")
            value = int(base) ** int(exp)
        elif "e" in t.lower():
            f = float(t)
            if f != int(f):
                raise ValueError
            value = int(f)
        else:
            value = int(t)
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must not be negative: {text!r}")
    return value


def configure(p) -> None:
    p.add_argument("policy", help="a policy JSON file")
    p.add_argument("--samples", type=_count, default=10**6, metavar="N",
                   help="uniform random initial states of I (default 10^6)")
    p.add_argument("--searches", type=_count, default=8, metavar="S",
                   help="adversarial searches, started from the S worst random states (default 8)")
    p.add_argument("--iterations", type=_count, default=1000, metavar="I",
                   help="Newton iterations shared by all searches (default 1000)")
    p.add_argument("--seed", type=_count, default=0, help="random seed (default 0)")
    p.add_argument("--horizon", type=float, default=None, metavar="T",
                   help="seconds (default: the problem's horizon)")
    p.add_argument("--step", type=float, default=None, metavar="H",
                   help="integration step (default: the MPC step / 4)")
    p.add_argument("--chunk", type=_count, default=None, metavar="C",
                   help="states per batch (memory; default 65536; does not change the answer)")
    p.add_argument("--json", action="store_true", help="print a machine-readable result")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")


def replay_command(policy_path: str, x0, horizon=None, step=None) -> str:
    """A shell command that replays a counterexample (exact: shortest round-trip floats)."""
    import shlex

    cmd = f"fpl-verify simulate {shlex.quote(policy_path)} --x0=" + ",".join(
        repr(float(v)) for v in x0)
    if horizon is not None:
        cmd += f" --horizon {horizon!r}"
    if step is not None:
        cmd += f" --step {step!r}"
    return cmd


def run(args) -> int:
    from .. import api, sim_aot
    from ..errors import EXIT_COUNTEREXAMPLE, EXIT_OK, BadInput

    if args.chunk == 0:
        raise BadInput("--chunk must be positive")
    # a process whose fixed cost is the point: on a miss the simulation kernel is compiled
    # ahead of time in the background, so that later processes load it without numba
    # (fpl_verify.sim_aot); this one uses the JIT
    with sim_aot.default_mode("background"):
        r = api.falsify(args.policy, samples=args.samples, searches=args.searches,
                        iterations=args.iterations, seed=args.seed, step=args.step,
                        horizon=args.horizon, progress=not args.quiet, chunk=args.chunk)
    if args.json:
        out = {"policy": args.policy} | r.to_json()
        if r.found:
            out["replay"] = replay_command(args.policy, r.counterexample.x0, args.horizon,
                                           args.step or r.step)
        print(json.dumps(out))
    else:
        stats = (f"{r.simulations} simulations, {r.searches} searches "
                 f"({r.iterations} Newton iterations), {r.seconds:.2f} s with the {r.backend} "
                 f"simulator")
        if r.compile_seconds:
            stats += f" (compiled in {r.compile_seconds:.2f} s)"
        if r.found:
            cx = r.counterexample
            x0 = ",".join(repr(float(v)) for v in cx.x0)
            print(f"FALSIFIED: counterexample found in the {cx.source} phase: {cx.reason}")
            print(f"x0 = {x0}")
            print(f"replay: {replay_command(args.policy, cx.x0, args.horizon, args.step or r.step)}")
        else:
            print(f"{r.summary()}: likely correct (not a proof)")
        print(stats)
        if r.note:
            print(f"note: {r.note}")
    return EXIT_COUNTEREXAMPLE if r.found else EXIT_OK
