"""fpl-verify drive POLICY --road straight|curve: the car policy on a physics-engine car."""

from __future__ import annotations

import json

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
    from .. import api
    from ..errors import EXIT_COUNTEREXAMPLE, EXIT_OK, BadInput
    from ..files import load_policy

    if args.runs < 1:
        raise BadInput("--runs must be at least 1")
    policy = load_policy(args.policy)
    result = api.drive(policy, road=args.road, radius=args.radius, runs=args.runs,
                       seed=args.seed, duration=args.duration, period=args.period,
                       gps_noise=args.gps_noise, friction=args.friction)
    summary = {"policy": args.policy} | result.to_json()
    if args.plot:
        api.save(api.plot_drive(result), args.plot)
        summary["plot"] = args.plot
    if args.json:
        print(json.dumps(summary))
    else:
        from ..drive import format_summary

        print(format_summary(summary))
    return EXIT_OK if result.ok else EXIT_COUNTEREXAMPLE
