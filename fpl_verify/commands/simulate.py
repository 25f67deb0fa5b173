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
    from ..errors import EXIT_COUNTEREXAMPLE, EXIT_OK
    from ..files import load_policy
    from ..simulate import resolve_grid, simulate

    policy = load_policy(args.policy)
    problem = policy.problem
    x0 = parse_x0(args.x0, problem)
    h, _ = resolve_grid(problem, args.step, args.horizon)
    note = ""
    if args.step is None:
        # as the falsifier does: halve the step while this trace's outcome changes at
        # h/2 or h/4 (a coarse RK4 step can step over into G, or out of it)
        first = h
        for _ in range(6):
            outs = [simulate(policy, x0, step=h / 2**k, horizon=args.horizon).ok
                    for k in range(3)]
            if outs[0] == outs[1] == outs[2]:
                break
            h /= 2
        if h != first:
            note = (f"integration step {h:.4g} s: the outcome changed when {first:.4g} s "
                    "(delta/4) was refined")
    trace = simulate(policy, x0, step=h, horizon=args.horizon)
    if args.plot:
        _plot(trace, problem, args.plot)
    if args.json:
        out = {"policy": args.policy, "x0": x0, "step": h, "note": note} | trace.to_json()
        if args.plot:
            out["plot"] = args.plot
        print(json.dumps(out))
    else:
        t_end = float(trace.times[-1])
        if trace.ok:
            print(f"reached G at t = {trace.reached_goal_at:.4g} s")
        else:
            print(f"FAILS: {trace.reason}")
        print(f"final state at t = {t_end:.4g} s: {format_state(trace.states[-1])}")
        if note:
            print(f"note: {note}")
        if args.plot:
            print(f"plot written to {args.plot}")
    return EXIT_OK if trace.ok else EXIT_COUNTEREXAMPLE


def _plot(trace, problem, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    fig, (ax_x, ax_u) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    # legends with explicit labels: matplotlib leaves out a label starting with _ (a state
    # may be named _lambda0)
    handles = [ax_x.plot(trace.times, trace.states[:, i])[0] for i in range(problem.n)]
    labels = [s.name for s in problem.states]
    G = problem.goal_set
    if all(lo == G.lo[0] for lo in G.lo) and all(hi == G.hi[0] for hi in G.hi):
        handles.append(ax_x.axhspan(G.lo[0], G.hi[0], color="tab:green", alpha=0.2))
        labels.append("G")
    if trace.reached_goal_at is not None:
        ax_x.axvline(trace.reached_goal_at, color="tab:green", ls="--", lw=1)
    ax_x.set_ylabel("state")
    ax_x.legend(handles, labels, loc="best", fontsize=8)
    verdict = "reaches G" if trace.ok else f"fails: {trace.reason}"
    ax_x.set_title(f"{problem.name}: {verdict}", fontsize=10)
    handles = [ax_u.plot(trace.times, trace.inputs[:, i])[0] for i in range(problem.m)]
    ax_u.set_ylabel("saturated input")
    ax_u.set_xlabel("t [s]")
    ax_u.legend(handles, [s.name for s in problem.inputs], loc="best", fontsize=8)
    from .plot import save_figure

    save_figure(fig, path)
