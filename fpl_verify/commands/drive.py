"""fpl-verify drive POLICY --road straight|curve: the car policy on a physics-engine car."""

from __future__ import annotations

import json
import math
import time

HELP = ("drive a learned car policy (the bicycle model's [y, v, a, b]) on a multibody car in "
        "PyBullet (the scaled racecar URDF, noisy GPS, heading, speed and steering sensors) "
        "along a straight or curved road, from random states of I; compare with the bicycle "
        "model's traces; exit 0 if every run enters the goal band and stays, 1 if one does "
        "not, 3 on bad input or without pybullet")


def _count(text: str) -> int:
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= v <= 10**6:
        raise argparse.ArgumentTypeError(f"{v} is out of range")
    return v


def configure(p) -> None:
    p.add_argument("policy", help="a car policy JSON file (states [y, v, a, b])")
    p.add_argument("--road", choices=("straight", "curve"), default="straight")
    p.add_argument("--radius", type=float, default=100.0, metavar="R",
                   help="the curve's radius in metres (default 100; it turns left)")
    p.add_argument("--runs", type=_count, default=10, help="number of runs (default 10)")
    p.add_argument("--seed", type=_count, default=0, help="random seed (default 0)")
    p.add_argument("--duration", type=float, default=15.0, metavar="SECONDS",
                   help="simulated seconds per run (default 15)")
    p.add_argument("--period", type=float, default=0.05, metavar="SECONDS",
                   help="control period (default 0.05 s; physics at 240 Hz)")
    p.add_argument("--gps-noise", type=float, default=0.05, metavar="METRES",
                   help="standard deviation of the GPS position per axis (default 0.05 m)")
    p.add_argument("--friction", type=float, default=1.0, metavar="MU",
                   help="tyre-road friction coefficient (default 1, dry asphalt)")
    p.add_argument("--plot", default=None, metavar="OUT.png",
                   help="draw the lateral deviation over time and the top view of the paths")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")


def run(args) -> int:
    import numpy as np

    from ..errors import EXIT_COUNTEREXAMPLE, EXIT_OK, BadInput
    from ..files import load_policy
    from ..vehicle import (
        DriveSettings,
        Road,
        Vehicle,
        bicycle_run,
        car_model,
        curve_equilibrium,
        goal_times,
        initial_states,
    )

    if args.runs < 1:
        raise BadInput("--runs must be at least 1")
    policy = load_policy(args.policy)
    model = car_model(policy)
    road = Road(args.road, args.radius if args.road == "curve" else math.inf)
    settings = DriveSettings(period=args.period, duration=args.duration,
                             gps_sigma=args.gps_noise, friction=args.friction)
    started = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    with Vehicle(model, settings) as car:
        X0, clipped = initial_states(model, args.runs, rng, car.b_limit)
        runs, bikes = [], []
        for x0 in X0:
            runs.append(car.run(policy, road, x0, rng))
            bikes.append(bicycle_run(policy, model, road, x0, settings.duration))
        geometry, r_eff, b_limit = car.geometry, car.r_eff, car.b_limit
    seconds = time.perf_counter() - started
    lo, hi = np.array(model.goal_lo), np.array(model.goal_hi)
    eq = curve_equilibrium(policy, model, road)
    rows = []
    for r, b in zip(runs, bikes):
        b_in, b_kept = goal_times(b.times, b.states, lo, hi)
        rows.append({
            "x0": [float(v) for v in r.x0],
            "ok": r.ok, "entered_at": r.entered_at, "kept_from": r.kept_from,
            "max_abs_y": r.max_deviation,
            "final_state": [float(v) for v in r.states[-1]],
            "last_3s": r.tail(3.0),
            "saturated_fraction": [float(v) for v in r.saturated.mean(axis=0)],
            "max_slip_deg": float(np.degrees(np.max(np.abs(r.slip)))),
            "max_lateral_accel": float(np.max(
                (model.v0 + r.states[:, 1]) ** 2 * np.abs(r.commands[:, 1]) / model.wheelbase)),
            "seconds_slip_over_2deg": float(np.sum(np.abs(r.slip) > math.radians(2))
                                            * settings.period),
            "bicycle": {"ok": b_kept is not None, "entered_at": b_in, "kept_from": b_kept,
                        "max_abs_y": float(np.max(np.abs(b.states[:, 0]))),
                        # what the model asks of the tyres: (v0 + v)^2 |b| / L, m/s^2
                        "max_lateral_accel": float(np.max(
                            (model.v0 + b.states[:, 1]) ** 2 * np.abs(b.states[:, 3])
                            / model.wheelbase)),
                        "final_state": [float(v) for v in b.states[-1]]},
            "largest_gap_y": float(np.max(np.abs(
                r.states[:, 0] - np.interp(r.times, b.times, b.states[:, 0])))),
        })
    n_ok = sum(row["ok"] for row in rows)
    n_bike = sum(row["bicycle"]["ok"] for row in rows)
    summary = {
        "policy": args.policy, "road": {"kind": road.kind, "radius": road.radius
                                        if math.isfinite(road.radius) else None},
        "runs": len(rows), "kept_goal": n_ok, "fraction": n_ok / len(rows),
        "bicycle_kept_goal": n_bike, "bicycle_fraction": n_bike / len(rows),
        "seed": args.seed, "seconds": seconds,
        "settings": {"period": settings.period, "physics_hz": settings.physics_hz,
                     "duration": settings.duration, "gps_sigma": settings.gps_sigma,
                     "heading_sigma": settings.heading_sigma,
                     "speed_sigma": settings.speed_sigma, "steer_sigma": settings.steer_sigma,
                     "friction": settings.friction, "mass": settings.mass},
        "vehicle": {"urdf": "pybullet_data racecar/racecar.urdf",
                    "urdf_wheelbase": geometry.wheelbase, "scale": geometry.scale,
                    "wheelbase": geometry.wheelbase * geometry.scale,
                    "track": geometry.track * geometry.scale,
                    "wheel_radius": geometry.wheel_radius * geometry.scale,
                    "rolling_radius": r_eff, "b_limit": b_limit},
        "initial_b_clipped": clipped,
        "bicycle_equilibrium": None if eq is None else [float(v) for v in eq],
        "goal": {"lo": list(model.goal_lo), "hi": list(model.goal_hi)},
        "per_run": rows,
    }
    if args.plot:
        _plot(runs, bikes, road, model, args.plot, summary)
        summary["plot"] = args.plot
    if args.json:
        print(json.dumps(summary))
    else:
        _print(summary)
    return EXIT_OK if n_ok == len(rows) else EXIT_COUNTEREXAMPLE


def _fmt(x) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in x) + "]"


def _t(v) -> str:
    return "-" if v is None else f"{v:.2f} s"


def _print(s: dict) -> None:
    road = s["road"]["kind"] + (f" (radius {s['road']['radius']:g} m)" if s["road"]["radius"]
                                else "")
    veh = s["vehicle"]
    print(f"{s['runs']} runs on the {road} road, {s['settings']['duration']:g} s each: "
          f"racecar URDF x {veh['scale']:.4g} (wheelbase {veh['wheelbase']:.3g} m, "
          f"{s['settings']['mass']:g} kg), control every {s['settings']['period']:g} s, "
          f"GPS noise {s['settings']['gps_sigma']:g} m; goal judged on the true state")
    print(f"{'run':>3}  {'x0 [y v a b]':<28} {'vehicle: G from':>15} {'max|y|':>7}   "
          f"{'bicycle: G from':>15} {'max|y|':>7} {'slip':>5}  final vehicle state")
    for k, r in enumerate(s["per_run"]):
        b = r["bicycle"]
        print(f"{k:>3}  {_fmt(r['x0']):<28} {_t(r['kept_from']):>15} {r['max_abs_y']:7.3f}   "
              f"{_t(b['kept_from']):>15} {b['max_abs_y']:7.3f} {r['max_slip_deg']:4.0f}d  "
              f"{_fmt(r['final_state'])}")
    print(f"vehicle: {s['kept_goal']}/{s['runs']} runs enter G and stay "
          f"({100 * s['fraction']:.0f}%); bicycle model: {s['bicycle_kept_goal']}/{s['runs']}")
    if s["bicycle_equilibrium"] is not None and s["road"]["radius"]:
        print(f"on this road the bicycle model settles at {_fmt(s['bicycle_equilibrium'])} "
              "(the affine policy has no curvature feed-forward)")
    print("slip: the car's largest side-slip angle at the rear axle (the bicycle model "
          "assumes 0)")
    if s["initial_b_clipped"]:
        print(f"note: {s['initial_b_clipped']} initial steering value(s) clipped to "
              f"|b| <= {veh['b_limit']:.3g} (the hinge limit)")
    print(f"{s['seconds']:.1f} s wall clock")
    if "plot" in s:
        print(f"plot written to {s['plot']}")


def _plot(runs, bikes, road, model, path: str, summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np


    fig, (ax_y, ax_top) = plt.subplots(1, 2, figsize=(13, 5),
                                       gridspec_kw={"width_ratios": [1, 1.2]})
    colors = plt.cm.tab20(np.linspace(0, 1, max(len(runs), 2)))
    ax_y.axhspan(model.goal_lo[0], model.goal_hi[0], color="tab:green", alpha=0.25,
                 label="G (y band)")
    for r, b, c in zip(runs, bikes, colors):
        ax_y.plot(r.times, r.states[:, 0], color=c, lw=1.2)
        ax_y.plot(b.times, b.states[:, 0], color=c, lw=0.8, ls="--")
    ax_y.plot([], [], color="k", lw=1.2, label="PyBullet car")
    ax_y.plot([], [], color="k", lw=0.8, ls="--", label="bicycle model")
    ax_y.set_xlabel("t [s]")
    ax_y.set_ylabel("lateral deviation y [m]")
    ax_y.legend(loc="upper right", fontsize=8)
    ax_y.set_title(f"{summary['kept_goal']}/{summary['runs']} runs enter G and stay "
                   f"(bicycle model: {summary['bicycle_kept_goal']}/{summary['runs']})",
                   fontsize=10)
    ax_y.grid(alpha=0.3)
    # an inset: the last 40 % of the runs, at the scale of G
    t_half = round(0.6 * float(runs[0].times[-1]), 1)
    ins = ax_y.inset_axes([0.42, 0.06, 0.55, 0.36])
    ins.axhspan(model.goal_lo[0], model.goal_hi[0], color="tab:green", alpha=0.25)
    for r, b, c in zip(runs, bikes, colors):
        k, kb = r.times >= t_half, b.times >= t_half
        ins.plot(r.times[k], r.states[k, 0], color=c, lw=0.9)
        ins.plot(b.times[kb], b.states[kb, 0], color=c, lw=0.7, ls="--")
    span = min(1.0, max(0.3, 1.3 * max(float(np.max(np.abs(r.states[r.times >= t_half, 0])))
                                       for r in runs)))
    ins.set_ylim(-span, span)
    ins.tick_params(labelsize=7)
    ins.set_title(f"t >= {t_half:g} s", fontsize=7)
    ins.grid(alpha=0.3)
    ax_y.set_ylim(top=max(ax_y.get_ylim()[1], 1.0))
    # the centre line as far as the cars went (the arc length of the furthest path)
    travelled = max(float(np.sum(np.hypot(*np.diff(r.path, axis=0).T))) for r in runs) + 5
    length = travelled if road.kind == "straight" else min(travelled,
                                                           1.9 * math.pi * road.radius)
    for off, style in ((0.0, dict(color="k", lw=1.5)), (3.5, dict(color="0.5", lw=0.8)),
                       (-3.5, dict(color="0.5", lw=0.8))):
        line = road.offset(off, length)
        ax_top.plot(line[:, 0], line[:, 1], **style)
    for r, b, c in zip(runs, bikes, colors):
        ax_top.plot(r.path[:, 0], r.path[:, 1], color=c, lw=1.2)
        ax_top.plot(b.path[:, 0], b.path[:, 1], color=c, lw=0.8, ls="--")
        ax_top.plot(r.path[0, 0], r.path[0, 1], "o", color=c, ms=3)
    title = "straight road" if road.kind == "straight" else f"curved road, radius {road.radius:g} m"
    ax_top.set_title(f"top view: {title} (centre line black, lanes +-3.5 m)", fontsize=10)
    ax_top.set_xlabel("x [m]")
    ax_top.set_ylabel("y [m]")
    if road.kind == "curve":
        ax_top.set_aspect("equal")
    ax_top.grid(alpha=0.3)
    from .plot import save_figure

    save_figure(fig, path)
