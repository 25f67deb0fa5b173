"""fpl-verify plot POLICY -o traces.png: closed-loop traces with I and G, and learning progress."""

from __future__ import annotations

HELP = "plot closed-loop traces from sample initial states (with I and G) and the learning progress"


def configure(p) -> None:
    p.add_argument("policy", help="policy JSON file")
    p.add_argument("-o", "--output", required=True, help="PNG file to write")
    p.add_argument("--traces", type=int, default=12, help="number of initial states (corners first)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dims", default=None,
                   help="two state names for the phase plot, e.g. y,a (default: the first two)")


def run(args) -> int:
    from .. import api
    from ..errors import BadInput
    from ..files import load_policy

    policy = load_policy(args.policy)
    if not 1 <= args.traces <= 1000:
        raise BadInput("--traces must be between 1 and 1000")
    runs = api.sample_traces(policy, args.traces, seed=args.seed)
    fig = api.plot_traces(policy, runs, dims=args.dims)
    save_figure(fig, args.output)
    failed = sum(not t.ok for t in runs)
    print(f"wrote {args.output}: {len(runs)} traces, {failed} do not reach G")
    return 0


def save_figure(fig, path) -> None:
    """Lay out, write (110 dpi) and close a matplotlib figure; an unwritable path is bad
    input (exit 3) with the reason (api.save of a figure)."""
    from .. import api

    api.save(fig, path)
