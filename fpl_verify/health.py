"""The MPC demonstrator's closed-loop health check (the paper's step 2 of the demonstrator
design), beside an LQR with the same weights: ``fpl-verify demonstrate --check`` and
:func:`fpl_verify.api.check_demonstrator`."""

from __future__ import annotations


def _v(x) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in x) + "]"


def health_check(problem, *, samples: int = 100, seed: int = 0, lam=None, solver: str = "auto",
                 lqr_samples: int = 0, progress: bool = False) -> dict:
    """The closed-loop check; a JSON-ready dict (see format_report)."""
    import time

    import numpy as np

    from .demonstrator import Demonstrator, check_points
    from .errors import FplError
    from .lqr import lqr_design, lqr_policy, simulate_policy
    from .progress import Progress

    dem = Demonstrator(problem, lam=lam, solver=solver)
    X, labels = check_points(problem, samples, seed)
    G, dom, h = problem.goal_set, problem.domain, problem.mpc.step
    t0 = time.perf_counter()
    traces = []
    chunk = 32
    with Progress(len(X), "MPC runs", enabled=progress) as bar:
        for i in range(0, len(X), chunk):
            traces += dem.trajectories(X[i:i + chunk])
            bar.update(len(X[i:i + chunk]))
    seconds = time.perf_counter() - t0
    runs, d2_states, states_out_of_g = [], 0, 0
    for label, x0, tr in zip(labels, X, traces):
        r = {"label": label, "x0": x0.tolist()}
        if isinstance(tr, Exception):
            r.update(error=str(tr), reached=False, decreasing=False)
            runs.append(r)
            continue
        outside = ~G.contains(tr.states)
        viol = np.flatnonzero(outside & (tr.vdots >= 0))
        d2_states += int(viol.size)
        states_out_of_g += int(outside.sum())
        ratios = tr.values[1:] / np.maximum(tr.values[:-1], 1e-300)
        k = tr.first_increase
        r.update(
            reached=tr.reached_goal,
            time=len(tr.inputs) * h if tr.reached_goal else None,
            decreasing=tr.decreasing,
            max_value_ratio=float(ratios.max()) if ratios.size else None,
            first_increase=None if k is None else {
                "step": k, "state": tr.states[k].tolist(),
                "values": [float(tr.values[k]), float(tr.values[k + 1])]},
            d2_violations=int(viol.size),
            first_d2_violation=None if not viol.size else {
                "step": int(viol[0]), "state": tr.states[viol[0]].tolist(),
                "vdot": float(tr.vdots[viol[0]])},
            left_domain=tr.left_domain,
            max_abs_state=np.abs(tr.states).max(axis=0).tolist(),
            final=tr.states[-1].tolist(),
            stop=tr.stop,
        )
        runs.append(r)
    ok = [r for r in runs if "error" not in r]
    reached = sum(r["reached"] for r in runs)
    decreasing = sum(r["decreasing"] for r in runs)
    excursion = np.max([r["max_abs_state"] for r in ok], axis=0) if ok else np.zeros(problem.n)
    # The LQR from the same states, then from lqr_samples more (cheap, vectorised); the
    # MPC is run again from (up to 50 of) the extra states where an LQR fails.
    Xl = problem.initial_set.sample(np.random.default_rng([seed, 1]), lqr_samples)
    lqr, lqr_fail = [], []
    for name, step, hold in (("LQR, discrete at the MPC step (ZOH)", h, h),
                             ("LQR, continuous", None, None),
                             ("LQR, continuous gain held for the MPC step", None, h)):
        try:
            design = lqr_design(problem, discrete_step=step)
        except FplError as exc:  # e.g. no stabilising Riccati solution
            lqr.append({"name": name, "error": str(exc)})
            continue
        pol = lqr_policy(problem, K=design.K)
        pr = simulate_policy(pol, X, sample=h, hold=hold, horizon=problem.horizon)
        fails = [labels[i] for i in np.flatnonzero(~pr.reached)]
        entry = {"name": name, "reached": int(pr.reached.sum()), "runs": len(X),
                 "left_domain": int(pr.left_domain.sum()), "failures": fails[:10],
                 "failed_states": [X[i].tolist() for i in np.flatnonzero(~pr.reached)[:5]],
                 "gain": design.K.tolist(), "are_residual": design.residual,
                 "stable_linearisation": design.stable}
        if lqr_samples:
            pe = simulate_policy(pol, Xl, sample=h, hold=hold, horizon=problem.horizon)
            entry["extra_runs"] = lqr_samples
            entry["extra_reached"] = int(pe.reached.sum())
            if hold is None or step is not None:  # the two consistent designs
                lqr_fail += [i for i in np.flatnonzero(~pe.reached) if i not in lqr_fail]
        lqr.append(entry)
    mpc_on_lqr = None
    if lqr_fail:
        pick = np.array(lqr_fail[:50])
        tr2 = []
        for i in range(0, len(pick), chunk):
            tr2 += dem.trajectories(Xl[pick[i:i + chunk]])
        good = [t for t in tr2 if not isinstance(t, Exception)]
        mpc_on_lqr = {"states": len(pick), "reached": sum(t.reached_goal for t in good),
                      "decreasing": sum(t.decreasing for t in good),
                      "errors": len(tr2) - len(good),
                      "failed_states": [Xl[j].tolist() for j, t in zip(pick, tr2)
                                        if isinstance(t, Exception) or not t.reached_goal][:5]}
    worst_time = sorted((r for r in ok if r["reached"]), key=lambda r: -r["time"])[:3]
    worst_ratio = sorted((r for r in ok if r["max_value_ratio"] is not None),
                         key=lambda r: -r["max_value_ratio"])[:3]
    return {
        "problem": problem.name,
        "runs": len(runs),
        "corners": sum(lab.startswith("corner") for lab in labels),
        "samples": samples,
        "seed": seed,
        "solver": dem.solver,
        "horizon": problem.horizon,
        "step": h,
        "mpc_reached": reached,
        "mpc_decreasing": decreasing,
        "mpc_errors": [r for r in runs if "error" in r],
        "mpc_failures": [r for r in runs if not (r["reached"] and r["decreasing"])],
        "mpc_left_domain": [r["label"] for r in ok if r["left_domain"]],
        "max_abs_state": excursion.tolist(),
        "domain_hi": list(dom.hi),
        "domain_lo": list(dom.lo),
        "d2_violations": d2_states,
        "states_outside_goal": states_out_of_g,
        "runs_with_d2_violations": sum(1 for r in ok if r["d2_violations"]),
        "worst_time": worst_time,
        "worst_value_ratio": worst_ratio,
        "lqr": lqr,
        "lqr_samples": lqr_samples,
        "mpc_from_lqr_failures": mpc_on_lqr,
        "seconds": seconds,
        "passed": reached == len(runs) and decreasing == len(runs),
        "run_details": runs,
    }


def format_report(rep: dict) -> str:
    lines = []
    N = rep["runs"]
    lines.append(f"{rep['problem']}: closed-loop MPC from {rep['corners']} corners of I and "
                 f"{rep['samples']} random states (seed {rep['seed']}), horizon "
                 f"{rep['horizon']} s, MPC step {rep['step']} s, solver {rep['solver']}, "
                 f"{rep['seconds']:.1f} s")
    lines.append(f"  MPC reaches G:            {rep['mpc_reached']}/{N}")
    lines.append(f"  V* strictly decreasing:   {rep['mpc_decreasing']}/{N}")
    for r in rep["mpc_failures"][:10]:
        if "error" in r:
            lines.append(f"    {r['label']} {_v(r['x0'])}: solve failed: {r['error']}")
            continue
        why = []
        if not r["reached"]:
            why.append(f"does not reach G (stops: {r['stop']}, final {_v(r['final'])})")
        if r["first_increase"]:
            fi = r["first_increase"]
            why.append(f"V* rises at step {fi['step']} ({fi['values'][0]:.6g} -> "
                       f"{fi['values'][1]:.6g}) at {_v(fi['state'])}")
        lines.append(f"    {r['label']} {_v(r['x0'])}: " + "; ".join(why))
    if len(rep["mpc_failures"]) > 10:
        lines.append(f"    ... and {len(rep['mpc_failures']) - 10} more")
    for r in rep["worst_value_ratio"]:
        lines.append(f"  worst V* ratio V(k+1)/V(k) = {r['max_value_ratio']:.4f} from "
                     f"{r['label']} {_v(r['x0'])}")
    for r in rep["worst_time"]:
        lines.append(f"  slowest: {r['time']:.1f} s to G from {r['label']} {_v(r['x0'])}")
    lines.append(f"  D2 (gradV*.F(x, u*) < 0) fails at {rep['d2_violations']} of "
                 f"{rep['states_outside_goal']} states outside G on "
                 f"{rep['runs_with_d2_violations']} runs (no U_lambda there)")
    first = [r for r in rep["run_details"] if r.get("first_d2_violation")][:3]
    for r in first:
        v = r["first_d2_violation"]
        lines.append(f"    e.g. {_v(v['state'])}: gradV*.F = {v['vdot']:.4g} ({r['label']})")
    if rep["mpc_left_domain"]:
        over = [f"{i}: {m:.3g}" for i, (m, lo, hi) in enumerate(
            zip(rep["max_abs_state"], rep["domain_lo"], rep["domain_hi"]))
            if m > min(-lo, hi)]
        lines.append(f"  WARNING: {len(rep['mpc_left_domain'])} MPC runs leave the domain X "
                     f"(largest |x_i| beyond X: {', '.join(over)}; X is "
                     f"{_v(rep['domain_lo'])} .. {_v(rep['domain_hi'])})")
    for L in rep["lqr"]:
        if "error" in L:
            lines.append(f"  {L['name']}: no LQR ({L['error']})")
            continue
        more = f", fails from {', '.join(L['failures'][:5])}" if L["failures"] else ""
        if len(L["failures"]) > 5:
            more += ", ..."
        extra = ""
        if "extra_runs" in L:
            extra = f"; from {L['extra_runs']} further states: {L['extra_reached']}"
        lines.append(f"  {L['name']}: reaches G {L['reached']}/{L['runs']}{more}{extra}")
    m2 = rep.get("mpc_from_lqr_failures")
    if m2:
        lines.append(f"  MPC from {m2['states']} of the further states where the discrete or "
                     f"continuous LQR fails: reaches G {m2['reached']}/{m2['states']}, V* "
                     f"decreasing {m2['decreasing']}/{m2['states']}")
    lines.append("PASSED: the MPC reaches G from every state with V* decreasing" if rep["passed"]
                 else "NOT PASSED: adjust the MPC weights (the paper's design step 2) and rerun")
    return "\n".join(lines)
