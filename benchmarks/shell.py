"""Decrease queries over the level shell against the plain form (codac), same run.

    .venv/bin/python benchmarks/shell.py [--car [--car-shell-only]]

For each certificate: the seconds and boxes of every decrease query, plain and over the
shell (fpl_verify.certificate.shell_decrease_query), and their ratio. Cases: the shipped
duffing proof (2 states), the soundness corpus's triple integrator (3 states), and with
``--car`` a one-car certificate on a shrunk initial set (4 states, sin; minutes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(name, cert, policy, workers=1, plain=True):
    from fpl_verify.verifier import check_certificate

    out = {False: (float("nan"), 0, "not run")}
    for shell in (False, True) if plain else (True,):
        t = time.perf_counter()
        c = check_certificate(cert, policy, backend="codac", timeout=3600, workers=workers,
                              shell=shell)
        dec = [r for r in c.results if r.kind == "decrease"]
        out[shell] = (time.perf_counter() - t, sum(int(r.stats.get("boxes", 0)) for r in dec),
                      c.verdict)
    (t0, b0, v0), (t1, b1, v1) = out[False], out[True]
    if not plain:
        line = f"| {name} | not run | - | - | {v1} | {t1:.2f} | {b1} | - | - |"
    else:
        line = (f"| {name} | {v0} | {t0:.2f} | {b0} | {v1} | {t1:.2f} | {b1} | "
                f"{t0 / t1:.1f}x | {b0 / max(b1, 1):.1f}x |")
    print(line, flush=True)
    return line


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--car", action="store_true")
    ap.add_argument("--car-shell-only", action="store_true",
                    help="the car over the shell only (its plain form runs for hours)")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT / "tests"))
    import test_soundness as T

    from fpl_verify.certificate import load_certificate
    from fpl_verify.files import load_policy

    lines = [run("duffing (tests/data/duffing_28s.cert.json)",
                 load_certificate(ROOT / "tests" / "data" / "duffing_28s.cert.json"),
                 load_policy(ROOT / "proofs" / "duffing.policy.json")),
             run("double integrator", *T._dint()),
             run("triple integrator", *T._tint())]
    if args.car:
        import dataclasses

        import numpy as np

        from fpl_verify.problem import Box
        from fpl_verify.verifier import synthesize_candidate

        pol = load_policy(ROOT / "examples" / "car.learned.policy.json")
        small = Box((-0.5, -0.5, -0.2, -0.2), (0.5, 0.5, 0.2, 0.2))
        pol = dataclasses.replace(pol, problem=dataclasses.replace(pol.problem, initial_set=small))
        cert = synthesize_candidate(pol, samples=20000, seed=0)
        if isinstance(cert, str):
            print("car (shrunk I): no candidate:", cert)
        else:
            np.set_printoptions(precision=3)
            lines.append(run("car, I = [-0.5,0.5]^2 x [-0.2,0.2]^2", cert, pol, workers=2,
                             plain=not args.car_shell_only))
    write(lines, args)


def write(lines: list[str], args) -> None:
    """benchmarks/results/shell.md: this run's table (the command that made it on top)."""
    import os

    cmd = ".venv/bin/python benchmarks/shell.py" + (" --car" if args.car else "") + \
        (" --car-shell-only" if args.car_shell_only else "")
    text = "\n".join([
        "# Decrease queries: plain against the level shell (codac, same run)", "",
        f"Command: `{cmd}`; {os.cpu_count()} cores; seconds of the whole check, boxes of "
        "the decrease queries.", "",
        "| certificate | plain verdict | plain s | plain boxes | shell verdict | shell s | "
        "shell boxes | speed-up | fewer boxes |",
        "|---|---|---|---|---|---|---|---|---|", *lines, ""])
    (ROOT / "benchmarks" / "results" / "shell.md").write_text(text)


if __name__ == "__main__":
    main()
