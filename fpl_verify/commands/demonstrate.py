"""fpl-verify demonstrate PROBLEM: query the MPC demonstrator, or check it.

``--x0 X1 X2 ...`` prints u*, V*, grad V* and U_lambda(x) = {u : A u <= b} at one state.
``--check`` is the paper's step 2 of the demonstrator design: the closed-loop MPC from
the corners of I and ``--samples`` random states of I must reach G within the horizon
with V* strictly decreasing along every run (sampled at the MPC step). Beside it: the LQR
with the same weights, saturated, from the same states, designed at the MPC's sampling
(ZOH), in continuous time, and the continuous gain held at the MPC step.
Exit 0 if the MPC passes, 2 if it does not, 4 if a solve fails outright.
"""

from __future__ import annotations

import json
import math

HELP = ("query the MPC demonstrator at a state (--x0) or check it in closed loop from I "
        "against an LQR with the same weights (--check)")


def configure(p) -> None:
    p.add_argument("problem", help="a problem JSON file")
    p.add_argument("--check", action="store_true", help="closed-loop health check from I")
    p.add_argument("--x0", nargs="+", metavar="X", help="one state (working coordinates): "
                   "n numbers, separated by spaces or commas")
    p.add_argument("--samples", type=int, default=100,
                   help="random states of I besides its corners (default 100)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--lqr-samples", type=int, default=10000,
                   help="further random states of I for the (cheap) LQR runs; the MPC is then "
                   "run from up to 50 states where an LQR fails (default 10000)")
    p.add_argument("--lam", type=float, default=None,
                   help="lambda of U_lambda (default: the problem's learning.lambda)")
    p.add_argument("--solver", default="auto", choices=["auto", "fatrop", "ipopt", "sqpmethod"],
                   help="NLP solver (default auto: fatrop, falling back to ipopt)")
    p.add_argument("--json", action="store_true", help="print a machine-readable result")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _floats(values, n: int):
    from ..errors import BadInput

    parts = [t for v in values for t in str(v).replace(",", " ").split()]
    try:
        x = [float(t) for t in parts]
    except ValueError:
        raise BadInput(f"--x0 expects numbers, got {' '.join(parts)!r}") from None
    if len(x) != n:
        raise BadInput(f"--x0 needs {n} numbers (one per state), got {len(x)}")
    if not all(math.isfinite(v) for v in x):
        raise BadInput("--x0 must be finite")
    return x


def run(args) -> int:
    from .. import api
    from ..errors import EXIT_INCONCLUSIVE, EXIT_OK, BadInput
    from ..files import load_problem

    problem = load_problem(args.problem)
    if args.check == (args.x0 is not None):
        raise BadInput("give exactly one of --check or --x0")
    if not (0 <= args.samples <= 100_000 and 0 <= args.lqr_samples <= 10_000_000):
        raise BadInput("--samples must lie in [0, 1e5] and --lqr-samples in [0, 1e7]")
    if args.x0 is not None:
        return _query(args, problem)
    report = api.check_demonstrator(problem, samples=args.samples, seed=args.seed,
                                    lam=args.lam, solver=args.solver,
                                    lqr_samples=args.lqr_samples,
                                    progress=not (args.quiet or args.json))
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(format_report(report))
    return EXIT_OK if report["passed"] else EXIT_INCONCLUSIVE


def _query(args, problem) -> int:
    from .. import api
    from ..demonstrator import NoDecrease
    from ..errors import EXIT_INCONCLUSIVE, EXIT_OK

    x = _floats(args.x0, problem.n)
    try:
        d = api.demonstrate(problem, x, lam=args.lam, solver=args.solver)
    except NoDecrease as exc:
        out = {"x": x, "u_star": exc.u_star.tolist(), "value": exc.value,
               "grad": exc.grad.tolist(), "vdot": exc.vdot, "d2": False, "message": str(exc)}
        print(json.dumps(out) if args.json else
              f"{exc}\nu* = {_v(exc.u_star)}\nV* = {exc.value:.10g}\ngrad V* = {_v(exc.grad)}\n"
              "no U_lambda: the MPC does not decrease V* here")
        return EXIT_INCONCLUSIVE
    if args.json:
        print(json.dumps({"x": x, "u_star": d.u_star.tolist(), "value": d.value,
                          "grad": d.grad.tolist(), "vdot": d.vdot, "d2": True,
                          "A": d.A.tolist(), "b": d.b.tolist(), "lambda": d.lam,
                          "solver": d.solver, "status": d.status}))
        return EXIT_OK
    names = [s.name for s in problem.inputs]
    print(f"x = {_v(x)}  (solver {d.solver}: {d.status})")
    print(f"u* = {_v(d.u_star)}")
    print(f"V* = {d.value:.10g}")
    print(f"grad V* = {_v(d.grad)}")
    print(f"gradV*.F(x, u*) = {d.vdot:.6g}")
    print(f"U_lambda (lambda = {d.lam}): A u <= b over u = [{', '.join(names)}]")
    for row, bi in zip(d.A, d.b):
        print(f"  {_v(row)} . u <= {bi:.10g}")
    return EXIT_OK


# the health check lives in fpl_verify.health (api.check_demonstrator); named here as before
from ..health import _v, format_report, health_check  # noqa: E402, F401
