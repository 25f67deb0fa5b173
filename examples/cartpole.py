"""A cart-pole balanced around upright: a 4-state plant with a force limit.

State [x, v, theta, omega]: cart position (m), cart velocity (m/s), pole angle from
upright (rad, positive when the pole leans towards +x), its angular velocity (rad/s).
One input F, the horizontal force on the cart (N), |F| <= FMAX.

Frictionless rigid-body equations of a uniform pole (half-length l, mass mp, its
centre of mass at l) hinged on a cart (mass mc), as in Barto, Sutton and Anderson,
"Neuronlike adaptive elements that can solve difficult learning control problems",
IEEE SMC 13(5), 1983, with the sign corrections of R. V. Florian, "Correct equations
for the dynamics of the cart-pole system" (2007), eqs. (23)-(24) without friction:

    a      = (F + mp l omega^2 sin(theta)) / (mc + mp)
    theta'' = (g sin(theta) - cos(theta) a) / (l (4/3 - mp cos(theta)^2 / (mc + mp)))
    x''     = a - mp l theta'' cos(theta) / (mc + mp)

The constants are those of that paper (and of the usual CartPole benchmark):
mc = 1 kg, mp = 0.1 kg, l = 0.5 m, g = 9.8 m/s^2. Every constant enters as the exact
value of its double (the project's number rule), the same in this builder and in
the file it writes. Run ``python examples/cartpole.py -o examples/cartpole.json``.
"""

from __future__ import annotations

import argparse
import json

import sympy as sp

from fpl_verify.expr import exact_value
from fpl_verify.files import PROBLEM_FORMAT
from fpl_verify.problem import BasisSpec, Box, LearningSettings, MPCSettings, Problem

# X: the CartPole benchmark's track |x| <= 2.4 m and its failure angle (12 degrees, here
# 0.2 rad); I: its initial-state distribution, every state within +-0.05; G: within +-0.03.
# name -> decimal text, in the order the file declares them
CONSTANTS = {"mc": "1", "mp": "0.1", "l": "0.5", "g": "9.8"}
FMAX = 10.0  # force limit, N

STATES = ("x", "v", "theta", "omega")
DOMAIN = ([-2.4, -1.5, -0.2, -1.5], [2.4, 1.5, 0.2, 1.5])
INITIAL = ([-0.05] * 4, [0.05] * 4)
GOAL = ([-0.03] * 4, [0.03] * 4)
HORIZON = 10.0
# The demonstrator's cost, designed so that the learned loop regulates the cart, not only
# the pole. Q' over [F x v theta omega]: the cart's position and velocity weigh 100 (with
# weight 1 on x and v, the first version's learned loop kept a slow, lightly damped cart
# mode, eigenvalues -0.239 +- 0.95i, and no Lyapunov proof fitted in T). H': the diagonal
# of the discrete Riccati solution of the linearised plant at the MPC step (RK4, 0.1 s)
# under these stage weights, rounded (riccati_terminal() recomputes it; the file format
# takes a diagonal H'), so that the 2 s horizon's tail is priced as the infinite one.
STAGE = [1.0, 100.0, 100.0, 10.0, 1.0]
TERMINAL = [1690.0, 1182.0, 11702.0, 791.0]
MPC_STEP, MPC_STEPS = 0.1, 20
# Theta_0 = [-60, 60]^4: no gain beyond what the force limit can serve over X (60 N/rad
# saturates 10 N at 0.17 rad, inside X's 0.2 rad); with 200 the learner's centre drifted
# to angle gains of 110-140 N/rad and a stiff loop (poles near -20/s).
LEARNING = LearningSettings(lam=0.5, theta_bound=60.0, min_radius=1e-4)
DESCRIPTION = (
    "Cart-pole around upright (Barto et al. 1983, Florian 2007, frictionless; mc = 1 kg, "
    "mp = 0.1 kg, half-length l = 0.5 m, g = 9.8). State [x, v, theta, omega]: cart "
    "position, cart velocity, pole angle from upright (positive towards +x), angular "
    f"velocity. Input F: force on the cart, |F| <= {FMAX:g} N. The MPC cost weighs the "
    "cart's position and velocity (100) above the pole's angle (10) so that the learned "
    "loop damps the cart too; its terminal cost is the diagonal of the linearised plant's "
    "discrete Riccati solution."
)


def riccati_terminal() -> list[float]:
    """diag of the discrete Riccati solution for the RK4 step of the plant linearised at
    upright (step MPC_STEP, stage weights STAGE): what TERMINAL rounds."""
    import numpy as np
    import scipy.linalg as sl

    A, B = make_problem().linearization()
    A, B = np.array(A, float), np.array(B, float)
    M = A * MPC_STEP
    eye = np.eye(len(A))
    Ad = eye + M + M @ M / 2 + M @ M @ M / 6 + M @ M @ M @ M / 24
    Bd = (eye + M / 2 + M @ M / 6 + M @ M @ M / 24) @ B * MPC_STEP
    P = sl.solve_discrete_are(Ad, Bd, np.diag(STAGE[1:]), np.diag(STAGE[:1]))
    return [float(v) for v in np.diag(P)]


def _symbols():
    x, v, theta, omega, F = sp.symbols("x v theta omega F", real=True)
    consts = {name: sp.Symbol(name, real=True) for name in CONSTANTS}
    return (x, v, theta, omega), F, consts


def _equations(theta, omega, F, c):
    """(x', v', theta', omega') over the constant symbols c."""
    mc, mp, l, g = c["mc"], c["mp"], c["l"], c["g"]
    total = mc + mp
    a = (F + mp * l * omega**2 * sp.sin(theta)) / total
    alpha = (g * sp.sin(theta) - sp.cos(theta) * a) / (
        l * (sp.Rational(4, 3) - mp * sp.cos(theta) ** 2 / total))
    return a - mp * l * alpha * sp.cos(theta) / total, alpha


def make_problem() -> Problem:
    (x, v, theta, omega), F, c = _symbols()
    acc, alpha = _equations(theta, omega, F, c)
    values = {c[name]: exact_value(float(text)) for name, text in CONSTANTS.items()}
    dynamics = tuple(e.xreplace(values) for e in (v, acc, omega, alpha))
    return Problem(
        name="cartpole",
        description=DESCRIPTION,
        states=(x, v, theta, omega),
        inputs=(F,),
        dynamics=dynamics,
        domain=Box(*DOMAIN),
        input_box=Box((-FMAX,), (FMAX,)),
        initial_set=Box(*INITIAL),
        goal_set=Box(*GOAL),
        horizon=HORIZON,
        mpc=MPCSettings(tuple(STAGE), tuple(TERMINAL), MPC_STEP, MPC_STEPS, "rk4"),
        learning=LEARNING,
        basis=BasisSpec((x, v, theta, omega), 1, False),
        constants=tuple((name, values[c[name]]) for name in CONSTANTS),
    )


# The equations as the file spells them (the grammar of README "The expression grammar");
# they must agree with _equations (tests/test_cartpole.py checks it symbolically).
_A = "(F + mp*l*omega^2*sin(theta))/(mc + mp)"
_ALPHA = f"(g*sin(theta) - cos(theta)*{_A})/(l*(4/3 - mp*cos(theta)^2/(mc + mp)))"
FILE_DYNAMICS = {
    "x": "v",
    "v": f"{_A} - mp*l*cos(theta)*{_ALPHA}/(mc + mp)",
    "theta": "omega",
    "omega": _ALPHA,
}


def problem_dict() -> dict:
    """The file form, the constants kept by name."""
    box = lambda b: {"lo": list(b[0]), "hi": list(b[1])}  # noqa: E731
    return {
        "format": PROBLEM_FORMAT,
        "name": "cartpole",
        "description": DESCRIPTION,
        "states": list(STATES),
        "inputs": ["F"],
        "constants": dict(CONSTANTS),
        "dynamics": dict(FILE_DYNAMICS),
        "domain": box(DOMAIN),
        "input_box": {"lo": [-FMAX], "hi": [FMAX]},
        "initial_set": box(INITIAL),
        "goal_set": box(GOAL),
        "horizon": HORIZON,
        "mpc": {"stage_weights": STAGE, "terminal_weights": TERMINAL, "step": MPC_STEP,
                "horizon": MPC_STEPS, "integrator": "rk4"},
        "basis": "linear",
        "learning": {"lambda": LEARNING.lam, "theta_bound": LEARNING.theta_bound,
                     "min_radius": LEARNING.min_radius},
    }


def file_text() -> str:
    """The JSON text of the file: one line per field, the dynamics one line per state."""
    d = problem_dict()
    lines = []
    for key, value in d.items():
        if key == "dynamics":
            inner = ",\n".join(f"  {json.dumps(k)}: {json.dumps(t)}" for k, t in value.items())
            lines.append(f' "dynamics": {{\n{inner}\n }}')
        else:
            lines.append(f" {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("-o", "--output", default="-")
    args = ap.parse_args()
    if args.output == "-":
        print(file_text(), end="")
    else:
        with open(args.output, "w") as fh:
            fh.write(file_text())
