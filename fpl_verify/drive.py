"""The car policy on a multibody car in PyBullet, beside the bicycle model
(``fpl-verify drive``, :func:`fpl_verify.api.drive`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .basis import Policy


@dataclass(frozen=True, repr=False)
class DriveResult:
    """``summary``: the JSON-ready report (runs, how many enter the goal band and stay, for
    the car and the bicycle model, settings, vehicle, per-run rows); ``runs`` the car's
    runs, ``bikes`` the bicycle model's from the same states."""

    summary: dict
    runs: tuple
    bikes: tuple
    road: Any
    model: Any

    @property
    def ok(self) -> bool:
        return self.summary["kept_goal"] == self.summary["runs"]

    def to_json(self) -> dict:
        return dict(self.summary)

    def __repr__(self) -> str:
        s = self.summary
        return (f"DriveResult({s['kept_goal']}/{s['runs']} runs enter G and stay; bicycle "
                f"model {s['bicycle_kept_goal']}/{s['runs']})")


def drive(policy: Policy, *, road: str = "straight", radius: float = 100.0, runs: int = 10,
          seed: int = 0, duration: float = 15.0, period: float = 0.05, gps_noise: float = 0.05,
          friction: float = 1.0) -> DriveResult:
    """Drive ``policy`` on the PyBullet car from ``runs`` random states of I, beside the
    bicycle model from the same states (see :class:`DriveResult`)."""
    import numpy as np

    from .errors import BadInput
    from .vehicle import (
        DriveSettings,
        Road,
        Vehicle,
        bicycle_run,
        car_model,
        curve_equilibrium,
        goal_times,
        initial_states,
    )

    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise BadInput(f"runs must be at least 1, got {runs!r}")
    if road not in ("straight", "curve"):
        raise BadInput(f"road must be 'straight' or 'curve', got {road!r}")
    model = car_model(policy)
    the_road = Road(road, radius if road == "curve" else math.inf)
    settings = DriveSettings(period=period, duration=duration, gps_sigma=gps_noise,
                             friction=friction)
    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    with Vehicle(model, settings) as car:
        X0, clipped = initial_states(model, runs, rng, car.b_limit)
        car_runs, bikes = [], []
        for x0 in X0:
            car_runs.append(car.run(policy, the_road, x0, rng))
            bikes.append(bicycle_run(policy, model, the_road, x0, settings.duration))
        geometry, r_eff, b_limit = car.geometry, car.r_eff, car.b_limit
    seconds = time.perf_counter() - started
    lo, hi = np.array(model.goal_lo), np.array(model.goal_hi)
    eq = curve_equilibrium(policy, model, the_road)
    rows = []
    for r, b in zip(car_runs, bikes):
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
        "road": {"kind": the_road.kind, "radius": the_road.radius
                          if math.isfinite(the_road.radius) else None},
        "runs": len(rows), "kept_goal": n_ok, "fraction": n_ok / len(rows),
        "bicycle_kept_goal": n_bike, "bicycle_fraction": n_bike / len(rows),
        "seed": seed, "seconds": seconds,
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
    return DriveResult(summary, tuple(car_runs), tuple(bikes), the_road, model)


def _fmt(x) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in x) + "]"


def _t(v) -> str:
    return "-" if v is None else f"{v:.2f} s"


def format_summary(s: dict) -> str:
    """The text ``fpl-verify drive`` prints."""
    lines: list[str] = []
    road = s["road"]["kind"] + (f" (radius {s['road']['radius']:g} m)" if s["road"]["radius"]
                                else "")
    veh = s["vehicle"]
    lines.append(f"{s['runs']} runs on the {road} road, {s['settings']['duration']:g} s each: "
                 f"racecar URDF x {veh['scale']:.4g} (wheelbase {veh['wheelbase']:.3g} m, "
                 f"{s['settings']['mass']:g} kg), control every {s['settings']['period']:g} s, "
                 f"GPS noise {s['settings']['gps_sigma']:g} m; goal judged on the true state")
    lines.append(f"{'run':>3}  {'x0 [y v a b]':<28} {'vehicle: G from':>15} {'max|y|':>7}   "
                 f"{'bicycle: G from':>15} {'max|y|':>7} {'slip':>5}  final vehicle state")
    for k, r in enumerate(s["per_run"]):
        b = r["bicycle"]
        lines.append(f"{k:>3}  {_fmt(r['x0']):<28} {_t(r['kept_from']):>15} {r['max_abs_y']:7.3f}   "
                     f"{_t(b['kept_from']):>15} {b['max_abs_y']:7.3f} {r['max_slip_deg']:4.0f}d  "
                     f"{_fmt(r['final_state'])}")
    lines.append(f"vehicle: {s['kept_goal']}/{s['runs']} runs enter G and stay "
                 f"({100 * s['fraction']:.0f}%); bicycle model: {s['bicycle_kept_goal']}/{s['runs']}")
    if s["bicycle_equilibrium"] is not None and s["road"]["radius"]:
        lines.append(f"on this road the bicycle model settles at {_fmt(s['bicycle_equilibrium'])} "
                     "(the affine policy has no curvature feed-forward)")
    lines.append("slip: the car's largest side-slip angle at the rear axle (the bicycle model "
                 "assumes 0)")
    if s["initial_b_clipped"]:
        lines.append(f"note: {s['initial_b_clipped']} initial steering value(s) clipped to "
                     f"|b| <= {veh['b_limit']:.3g} (the hinge limit)")
    lines.append(f"{s['seconds']:.1f} s wall clock")
    if "plot" in s:
        lines.append(f"plot written to {s['plot']}")
    return "\n".join(lines)


def drive_figure(result: DriveResult):
    """The lateral deviation over time (PyBullet car and bicycle model) and the top view."""
    runs, bikes, road, model, summary = (result.runs, result.bikes, result.road, result.model,
                                         result.summary)

    import numpy as np

    from .api import _pyplot

    plt = _pyplot()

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
    return fig
