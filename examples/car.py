"""The paper's case study I: l cars (bicycle model) following a road at v0 = 10 m/s.

State per car [y, v, a, b]: lateral deviation, speed relative to v0, heading,
b = tan(steering angle). Inputs u1 (acceleration) and u2 (steering rate).
The heading equation uses the absolute speed v0 + v. Run this file to write
the JSON form: ``python examples/car.py --cars 1 -o examples/car.json``.
"""

from __future__ import annotations

import argparse
import json

import sympy as sp

from fpl_verify.problem import Box, LearningSettings, MPCSettings, Problem

V0 = 10.0  # reference speed, m/s
AXLE = 3.0  # the paper's b: distance between the axles, m

# Per car: domain X (the speed v0 + v stays positive), input box, I and G.
DOMAIN = ([-30.0, -8.0, -3.0, -6.0], [30.0, 8.0, 3.0, 6.0])
INPUTS = ([-1.0, -3.0], [1.0, 3.0])
INITIAL = ([-2.0, -2.0, -1.0, -1.0], [2.0, 2.0, 1.0, 1.0])
GOAL = ([-0.1] * 4, [0.1] * 4)
STAGE = [1.0, 1.0, 9.0, 9.0, 1.0, 1.0]  # Q' over [u1 u2 y v a b]
TERMINAL = [90.0, 90.0, 10.0, 10.0]  # H'


def make_problem(cars: int = 1) -> Problem:
    if not 1 <= cars <= 8:
        raise ValueError("cars must be between 1 and 8")
    suffix = (lambda i: "") if cars == 1 else (lambda i: str(i + 1))
    states, inputs, dynamics = [], [], []
    for i in range(cars):
        y, v, a, b = sp.symbols(f"y{suffix(i)} v{suffix(i)} a{suffix(i)} b{suffix(i)}", real=True)
        u1, u2 = sp.symbols(f"u1{'_' + suffix(i) if suffix(i) else ''} "
                            f"u2{'_' + suffix(i) if suffix(i) else ''}", real=True)
        states += [y, v, a, b]
        inputs += [u1, u2]
        v0 = sp.Integer(int(V0))
        dynamics += [(v0 + v) * sp.sin(a), u1, (v0 + v) * b / sp.Integer(int(AXLE)), u2]
    # Q' orders inputs first: [u (all cars); x (all cars)].
    stage = [STAGE[0], STAGE[1]] * cars + STAGE[2:] * cars
    return Problem(
        name="car" if cars == 1 else f"car{cars}",
        description=f"{cars} car(s), bicycle model at v0 = {V0} m/s (Ravanbakhsh et al., case study I)",
        states=tuple(states),
        inputs=tuple(inputs),
        dynamics=tuple(dynamics),
        domain=Box(tuple(DOMAIN[0] * cars), tuple(DOMAIN[1] * cars)),
        input_box=Box(tuple(INPUTS[0] * cars), tuple(INPUTS[1] * cars)),
        initial_set=Box(tuple(INITIAL[0] * cars), tuple(INITIAL[1] * cars)),
        goal_set=Box(tuple(GOAL[0] * cars), tuple(GOAL[1] * cars)),
        horizon=10.0,
        mpc=MPCSettings(tuple(stage), tuple(TERMINAL * cars), 0.2, 10, "rk4"),
        learning=LearningSettings(lam=0.3, theta_bound=100.0, min_radius=1e-4),
    )


if __name__ == "__main__":
    from fpl_verify.files import problem_to_dict

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cars", type=int, default=1)
    ap.add_argument("-o", "--output", default="-")
    args = ap.parse_args()
    text = json.dumps(problem_to_dict(make_problem(args.cars)), indent=1)
    if args.output == "-":
        print(text)
    else:
        open(args.output, "w").write(text + "\n")
