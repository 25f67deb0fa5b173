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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from ..errors import BadInput
    from ..files import load_policy
    from ..simulate import simulate

    policy = load_policy(args.policy)
    problem = policy.problem
    names = [s.name for s in problem.states]
    dims = (0, 1)
    if args.dims:
        picked = [d.strip() for d in args.dims.split(",")]
        if len(picked) != 2 or any(d not in names for d in picked):
            raise BadInput(f"--dims needs two of the states {names}, got {args.dims!r}")
        dims = tuple(names.index(d) for d in picked)
    if not 1 <= args.traces <= 1000:
        raise BadInput("--traces must be between 1 and 1000")
    rng = np.random.default_rng(args.seed)
    corners = problem.initial_set.corners()
    X0 = np.vstack([corners[: args.traces // 2], problem.initial_set.sample(rng, args.traces)])
    X0 = X0[: args.traces]
    learning = policy.learning or {}
    iters = learning.get("iterations", [])
    panels = 3 if iters else 2
    fig, axes = plt.subplots(1, panels, figsize=(5 * panels, 4.2))
    ax_phase, ax_time = axes[0], axes[1]
    for box, color, label in ((problem.initial_set, "tab:blue", "I"), (problem.goal_set, "tab:green", "G")):
        i, j = dims
        ax_phase.add_patch(plt.Rectangle((box.lo[i], box.lo[j]), box.width[i], box.width[j],
                                         fill=False, ec=color, lw=2, label=label))
    failed = 0
    for x0 in X0:
        tr = simulate(policy, x0)
        color = "tab:gray" if tr.ok else "tab:red"
        failed += not tr.ok
        ax_phase.plot(tr.states[:, dims[0]], tr.states[:, dims[1]], color=color, lw=0.8)
        ax_phase.plot(*tr.states[0, list(dims)], "o", color=color, ms=3)
        # distance to G in the box norm, scaled by G's half widths
        half = problem.goal_set.width / 2
        dist = np.max(np.abs(tr.states - problem.goal_set.center) / half, axis=1)
        ax_time.semilogy(tr.times, np.maximum(dist, 1e-3), color=color, lw=0.8)
    ax_phase.set_xlabel(names[dims[0]])
    ax_phase.set_ylabel(names[dims[1]])
    ax_phase.legend(loc="best")
    ax_phase.set_title(f"{problem.name}: {len(X0)} traces, {failed} fail")
    ax_time.axhline(1.0, color="tab:green", ls="--", lw=1)
    ax_time.set_xlabel("t [s]")
    ax_time.set_ylabel("distance to G (1 = on its boundary)")
    if iters:
        ax = axes[2]
        iters = [s for s in iters if s.get("log_volume") is not None]
        idx = [s["index"] for s in iters]
        ax.plot(idx, [s["log_volume"] for s in iters], "o-", label="log vol MVE(Theta_i)")
        ax.set_xlabel("iteration")
        ax.set_ylabel("log volume")
        ax2 = ax.twinx()
        ax2.semilogy(idx, [max(s["radius"], 1e-12) for s in iters], "s--", color="tab:orange",
                     label="Chebyshev radius")
        ax2.set_ylabel("Chebyshev radius")
        ax.set_title(f"learning: {len(iters)} iterations")
    save_figure(fig, args.output)
    print(f"wrote {args.output}: {len(X0)} traces, {failed} do not reach G")
    return 0


def save_figure(fig, path) -> None:
    """Lay out, write (110 dpi) and close a matplotlib figure; an unwritable path is bad
    input (exit 3) with the reason."""
    import matplotlib.pyplot as plt

    from ..errors import BadInput

    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except (OSError, ValueError) as exc:
        raise BadInput(f"cannot write the plot {path!r}: {exc}") from None
    finally:
        plt.close(fig)
