"""fpl-verify simulate POLICY --x0 a,b,...: one closed-loop trace of a policy."""

from __future__ import annotations

import json
import math

HELP = ("simulate the saturated closed loop of a policy from one initial state (RK4); "
        "exit 0 if the trace reaches G within the horizon, 1 if it fails "
        "(does not reach G, or leaves the domain X first), 3 on bad input")


def configure(p) -> None:
    p.add_argument("policy", help="a policy JSON file")
    p.add_argument("--x0", required=True, metavar="A,B,...",
                   help="initial state, comma separated, in working coordinates "
                   "(--x0 -1,2 and --x0=-1,2 both work)")
    p.add_argument("--horizon", type=float, default=None, metavar="T",
                   help="seconds to simulate (default: the problem's horizon)")
    p.add_argument("--step", type=float, default=None, metavar="H",
                   help="integration step (default: the MPC step / 4, halved while the "
                        "outcome changes at finer steps)")
    p.add_argument("--plot", default=None, metavar="OUT.png",
                   help="also draw the states and inputs over time to this image file")
    p.add_argument("--json", action="store_true", help="print a machine-readable result")


def parse_x0(text: str, problem) -> list[float]:
    """'a,b,c' (brackets and spaces allowed) -> n finite floats, else BadInput."""
    from ..errors import BadInput

    names = ", ".join(s.name for s in problem.states)
    parts = [t.strip() for t in text.strip().strip("[]()").split(",")]
    try:
        values = [float(t) for t in parts]
    except ValueError:
        raise BadInput(f"--x0 {text!r} is not a comma-separated list of numbers "
                       f"({names})") from None
    if len(values) != problem.n:
        raise BadInput(f"--x0 has {len(values)} entries, the problem has {problem.n} states "
                       f"({names})")
    if not all(math.isfinite(v) for v in values):
        raise BadInput("--x0 entries must be finite")
    return values


def format_state(x) -> str:
    return "[" + ", ".join(f"{float(v):.6g}" for v in x) + "]"


def run(args) -> int:
    from .. import api
    from ..files import load_policy

    policy = load_policy(args.policy)
    x0 = parse_x0(args.x0, policy.problem)
    run = api.simulate(policy, x0, horizon=args.horizon, step=args.step)
    trace = run.trace
    if args.plot:
        api.save(api.plot_trace(run), args.plot)
    if args.json:
        out = {"policy": args.policy} | run.to_json()
        if args.plot:
            out["plot"] = args.plot
        print(json.dumps(out))
    else:
        t_end = float(trace.times[-1])
        print(run.summary())
        print(f"final state at t = {t_end:.4g} s: {format_state(trace.states[-1])}")
        if run.note:
            print(f"note: {run.note}")
        if args.plot:
            print(f"plot written to {args.plot}")
    return run.exit_code


def _plot(trace, problem, path: str) -> None:
    """Draw one trace to an image file (api.plot_trace, then api.save)."""
    from .. import api

    api.save(api.plot_trace(trace, problem), path)
