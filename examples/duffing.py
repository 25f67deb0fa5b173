"""A small polynomial test system: x1' = x2, x2' = x1 - x1^3/10 + u, |u| <= 4."""

from __future__ import annotations

import sympy as sp

from fpl_verify.problem import Box, LearningSettings, MPCSettings, Problem


def make_problem() -> Problem:
    x1, x2, u = sp.symbols("x1 x2 u", real=True)
    return Problem(
        name="duffing",
        description="controlled softening Duffing oscillator (polynomial test system)",
        states=(x1, x2),
        inputs=(u,),
        dynamics=(x2, x1 - x1**3 / 10 + u),
        domain=Box.symmetric(3.0, 2),
        input_box=Box((-4.0,), (4.0,)),
        initial_set=Box.symmetric(1.0, 2),
        goal_set=Box.symmetric(0.2, 2),
        horizon=10.0,
        mpc=MPCSettings((0.5, 1, 1), (10, 10), 0.2, 10, "rk4"),
        learning=LearningSettings(lam=0.5, theta_bound=100.0, min_radius=1e-4),
    )
