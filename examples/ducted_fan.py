"""The paper's case study II: the Caltech ducted fan in forward flight.

Physical state [v, gamma, beta, beta_dot, h]; inputs u_c = u cos(delta_u) and
u_s = u sin(delta_u) (the dynamics are affine in them). The aerodynamic
constants are CALIBRATED, not the published ones: they make the paper's trim
(v = 6, gamma = 0, beta = 0.177, thrust 3.2 N at angle -0.138) an exact
equilibrium. Input box |u - u*| <= 1 N on (u_c, u_s) (thrust about 2.2 to 4.6 N),
our choice: the paper gives none. Working coordinates z = [0.4 1 1 1 1] o (x - x*).
"""

from __future__ import annotations

import sympy as sp

from fpl_verify.problem import (
    BasisSpec,
    Box,
    CoordinateChange,
    LearningSettings,
    MPCSettings,
    Problem,
)

R = sp.Rational
M, W, J, LT = R("2.2"), R("4.0"), R("0.05"), R("0.2")
K_LA, K_D2, K_MA = R("0.1"), R("0.05"), R("-0.02")
BETA0, V0, THRUST, ANGLE = R("0.177"), 6, R("3.2"), R("-0.138")
ALPHA0 = BETA0 + ANGLE  # 0.039: the thrust direction relative to the flow at the trim
# Intercepts solved from the trim (DESIGN: residual about 1e-16).
K_D0 = THRUST * sp.cos(ALPHA0) / 36 - K_D2 * BETA0**2
K_L0 = (W - THRUST * sp.sin(ALPHA0)) / 36 - K_LA * BETA0
K_M0 = THRUST * LT * sp.sin(ANGLE) / 36 - K_MA * BETA0


def make_problem(terms: str = "trig") -> Problem:
    """``terms='trig'``: {v, gamma, beta, beta_dot, h, sin beta, cos beta};
    ``'states'``: {v, gamma, beta, beta_dot, h} (the paper's FAIL case)."""
    v, gamma, beta, beta_dot, h = sp.symbols("v gamma beta beta_dot h", real=True)
    u_c, u_s = sp.symbols("u_c u_s", real=True)
    alpha = beta - gamma
    lift = v**2 * (K_L0 + K_LA * alpha)
    drag = v**2 * (K_D0 + K_D2 * alpha**2)
    moment = v**2 * (K_M0 + K_MA * alpha)
    dynamics = (
        (-drag - W * sp.sin(gamma) + u_c * sp.cos(alpha) - u_s * sp.sin(alpha)) / M,
        (lift - W * sp.cos(gamma) + u_c * sp.sin(alpha) + u_s * sp.cos(alpha)) / (M * v),
        beta_dot,
        (moment - LT * u_s) / J,
        v * sp.sin(gamma),
    )
    states = (v, gamma, beta, beta_dot, h)
    basis_terms = states + ((sp.sin(beta), sp.cos(beta)) if terms == "trig" else ())
    return Problem(
        name="ducted_fan",
        description="Caltech ducted fan, calibrated constants (not the published ones)",
        states=states,
        inputs=(u_c, u_s),
        dynamics=dynamics,
        domain=Box((-2, -1.5, -2, -6, -10), (2, 1.5, 2, 6, 10)),
        input_box=Box((-1, -1), (1, 1)),
        initial_set=Box.symmetric(0.5, 5),
        goal_set=Box.symmetric(0.2, 5),
        horizon=40.0,
        mpc=MPCSettings((0.02, 0.02, 1, 1, 1, 1, 1), (15,) * 5, 0.3, 15, "rk4"),
        coordinates=CoordinateChange(
            (V0, 0, float(BETA0), 0, 0),
            (0.4, 1, 1, 1, 1),
            (float(THRUST * sp.cos(ANGLE)), float(THRUST * sp.sin(ANGLE))),
        ),
        basis=BasisSpec(basis_terms, 2, True),
        learning=LearningSettings(lam=0.1, theta_bound=100.0, min_radius=1e-4),
    )
