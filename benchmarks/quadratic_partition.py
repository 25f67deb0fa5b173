"""How much of the initial set I a quadratic Lyapunov certificate per sub-box could cover.

    .venv/bin/python benchmarks/quadratic_partition.py POLICY [--k 4] [--traces 100] [--seed 0]
        [--keep 4000] [--case NAME] [--out benchmarks/results/quadratic_partition]
        [--check-json FILE --check-command TEXT]

Splits every state's range of I into k equal parts (k^n sub-boxes). For each sub-box
it simulates ``--traces`` closed-loop traces from that sub-box (verifier.simulate_tube:
the sub-box's corners first, then uniform states) and solves the verifier's SDP for a
quadratic V = (x - x_c)' P (x - x_c) (verifier.sdp_quadratic) on the tube's points:
{V <= 1} must cover the sub-box's corners and lie inside DOMAIN_SHRINK * X, V must
decrease at every sampled point and the LMI must hold at the closed-loop equilibrium
x_c. The whole I (k = 1) is run once the same way as the baseline row.

A sub-box counts as feasible when the SDP finds a positive rate and no trace from it
left X. This is a necessary condition on samples for the verifier's quadratic route
(centre x_c, its constraints), never a proof: a feasible sub-box has no certificate
until a backend proves one, and an infeasible one excludes only quadratics of this
form (fixed centre, local LMI, {V <= 1} inside DOMAIN_SHRINK * X), not every quadratic.

Results go to OUT.json (keyed by case; a run replaces its own case and keeps the
others) and OUT.md (rendered from the whole JSON). ``--check-json`` stores the
stdout of ``fpl-verify check POLICY --json`` (run separately, ``--check-command``
says how) with the case and quotes its verdict and reason in the markdown.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import itertools
import json
import os
import platform
import re
import shlex
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))


# --- the runs ------------------------------------------------------------------------------


def sub_boxes(I, k: int) -> list[tuple[tuple[int, ...], object]]:
    """The k^n sub-boxes of I as (slice index per state, Box), in lexicographic order."""
    from fpl_verify.problem import Box

    edges = [np.linspace(a, b, k + 1) for a, b in zip(I.lo, I.hi)]
    out = []
    for idx in itertools.product(range(k), repeat=I.dim):
        lo = tuple(float(edges[i][j]) for i, j in enumerate(idx))
        hi = tuple(float(edges[i][j + 1]) for i, j in enumerate(idx))
        out.append((idx, Box(lo, hi)))
    return out


def on_box(policy, box):
    """The same policy, its problem's initial set replaced by ``box``."""
    problem = dataclasses.replace(policy.problem, initial_set=box)
    return dataclasses.replace(policy, problem=problem)


_RATE = re.compile(r"best rate (-?[0-9.eE+-]+)\)")


def run_box(policy, box, center: np.ndarray, A_cl: np.ndarray, rng: np.random.Generator,
            traces: int, keep: int) -> dict:
    """Simulate the tube from ``box`` and solve the SDP on its points (one result row)."""
    from fpl_verify.verifier import sdp_quadratic, simulate_tube

    sub = on_box(policy, box)
    t0 = time.perf_counter()
    tube = simulate_tube(sub, rng, traces, keep)
    t1 = time.perf_counter()
    sol = sdp_quadratic(sub, center, A_cl, tube.points)
    t2 = time.perf_counter()
    row = {"lo": list(box.lo), "hi": list(box.hi), "traces": tube.traces,
           "points": int(len(tube.points)), "unreached": tube.unreached,
           "visited_lo": tube.lo.tolist(), "visited_hi": tube.hi.tolist(),
           "left_x": None, "sdp_feasible": False, "rate": None, "reason": "", "P": None,
           "seconds_tube": t1 - t0, "seconds_sdp": t2 - t1}
    if tube.left is not None:
        x0, t, x = tube.left
        row["left_x"] = {"x0": np.asarray(x0, float).tolist(), "t": float(t),
                         "x": np.asarray(x, float).tolist()}
    if isinstance(sol, str):
        row["reason"] = sol
        m = _RATE.search(sol)
        row["rate"] = float(m.group(1)) if m else None
    else:
        P, rate = sol
        row["sdp_feasible"] = True
        row["rate"] = rate
        row["P"] = P.tolist()
    row["feasible"] = row["sdp_feasible"] and row["left_x"] is None
    return row


def characterise(rows: list[dict], k: int, names: list[str]) -> dict:
    """Where the infeasible sub-boxes are: counts per state and slice, per number of
    states in an outer slice (k >= 3), and the pair of states whose slice pair best
    separates feasible from infeasible (fewest sub-boxes in mixed cells)."""
    n = len(names)
    fail = np.array([not r["feasible"] for r in rows])
    idx = np.array([r["index"] for r in rows])
    per_state = {}
    for i, s in enumerate(names):
        per_state[s] = [[int(fail[idx[:, i] == j].sum()), int((idx[:, i] == j).sum())]
                        for j in range(k)]
    shared = {s: sorted({int(j) for j in idx[fail, i]}) for i, s in enumerate(names)} if fail.any() \
        else {}
    outer = None
    if k >= 3:
        n_outer = ((idx == 0) | (idx == k - 1)).sum(1)
        outer = [[int(fail[n_outer == c].sum()), int((n_outer == c).sum())] for c in range(n + 1)]
    best = None
    for i, j in itertools.combinations(range(n), 2):
        table = [[[int(fail[(idx[:, i] == a) & (idx[:, j] == b)].sum()),
                   int(((idx[:, i] == a) & (idx[:, j] == b)).sum())] for b in range(k)]
                 for a in range(k)]
        mixed = sum(min(f, t - f) for line in table for f, t in line)
        if best is None or mixed < best["mixed"]:
            best = {"states": [names[i], names[j]], "mixed": mixed, "table": table}
    reasons: dict[str, int] = {}
    for r in rows:
        if r["feasible"]:
            continue
        key = "a trace left X" if r["left_x"] is not None else \
            re.sub(r"-?\d+(\.\d+)?(e[-+]?\d+)?", "#", r["reason"])
        reasons[key] = reasons.get(key, 0) + 1
    return {"per_state_slice": per_state, "failing_slices": shared, "by_outer_count": outer,
            "best_pair": best, "reasons": reasons}


def machine() -> str:
    model = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{platform.system()} {platform.release()}, {model}, {os.cpu_count()} cores "
            f"(shared), Python {platform.python_version()}")


def run_case(args) -> tuple[str, dict]:
    from fpl_verify.files import load_policy, sha256_file
    from fpl_verify.problem import Box
    from fpl_verify.verifier import DOMAIN_SHRINK, closed_loop_equilibrium, closed_loop_jacobian

    policy = load_policy(args.policy)
    problem = policy.problem
    names = [s.name for s in problem.states]
    case = args.case or problem.name
    # x_c and A_cl depend on the policy, G and the nominal equilibrium, not on I
    center = closed_loop_equilibrium(policy)
    A_cl = closed_loop_jacobian(policy, center)
    eig = np.linalg.eigvals(A_cl)
    I = problem.initial_set
    boxes = sub_boxes(I, args.k)
    seeds = np.random.SeedSequence(args.seed).spawn(1 + len(boxes))
    t0 = time.perf_counter()
    print(f"{case}: {len(boxes)} sub-boxes of I = {list(I.lo)} .. {list(I.hi)} (k = {args.k}), "
          f"{args.traces} traces each; x_c = {np.round(center, 6).tolist()}", flush=True)
    base = run_box(policy, Box(I.lo, I.hi), center, A_cl, np.random.default_rng(seeds[0]),
                   args.traces, args.keep)
    base["index"] = [0] * problem.n
    print(f"  baseline (whole I): {'feasible' if base['feasible'] else 'infeasible'}, rate "
          f"{base['rate']}, left X {base['left_x'] is not None}", flush=True)
    rows = []
    for b, ((idx, box), ss) in enumerate(zip(boxes, seeds[1:])):
        r = run_box(policy, box, center, A_cl, np.random.default_rng(ss), args.traces, args.keep)
        r["index"] = list(idx)
        rows.append(r)
        rate = "none" if r["rate"] is None else f"{r['rate']:.3g}"
        print(f"  [{b + 1:3d}/{len(boxes)}] {idx}: {'feasible  ' if r['feasible'] else 'infeasible'}"
              f" rate {rate:>9} left X {'yes' if r['left_x'] else 'no '} "
              f"{r['seconds_tube'] + r['seconds_sdp']:.2f} s", flush=True)
    total = time.perf_counter() - t0
    vol = float(np.prod(I.width))
    cover = sum(float(np.prod(np.subtract(r["hi"], r["lo"]))) for r in rows if r["feasible"])
    ch = characterise(rows, args.k, names)
    summary = {"sub_boxes": len(rows), "feasible": sum(r["feasible"] for r in rows),
               "sdp_feasible": sum(r["sdp_feasible"] for r in rows),
               "left_x": sum(r["left_x"] is not None for r in rows),
               "volume_fraction": cover / vol if vol > 0 else None, "seconds": total}
    print(f"{case}: {summary['feasible']}/{summary['sub_boxes']} sub-boxes feasible, covering "
          f"{summary['volume_fraction']:.4f} of I's volume; {summary['left_x']} with a trace "
          f"leaving X; {total:.1f} s", flush=True)
    if ch["failing_slices"]:
        print("  infeasible sub-boxes per state and slice (failing/total): " + "; ".join(
            f"{s} " + " ".join(f"{f}/{t}" for f, t in v) for s, v in ch["per_state_slice"].items()))
        print(f"  failure reasons: {ch['reasons']}")
        bp = ch["best_pair"]
        print(f"  best separating pair: {bp['states']} ({bp['mixed']} sub-boxes in mixed cells)")
    pol_json = json.loads(Path(args.policy).read_text())
    data = {
        "command": shlex.join([".venv/bin/python", *sys.argv]),
        "date": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "machine": machine(),
        "policy": {"path": str(args.policy), "sha256": sha256_file(args.policy),
                   "provenance": pol_json.get("provenance"),
                   "learning_reason": (pol_json.get("learning") or {}).get("reason")},
        "problem": problem.name, "states": names, "initial_set": [list(I.lo), list(I.hi)],
        "domain": [list(problem.domain.lo), list(problem.domain.hi)],
        "goal_set": [list(problem.goal_set.lo), list(problem.goal_set.hi)],
        "horizon": float(problem.horizon), "domain_shrink": DOMAIN_SHRINK,
        "k": args.k, "traces": args.traces, "keep": args.keep, "seed": args.seed,
        "center": center.tolist(), "eigenvalues": [[float(e.real), float(e.imag)] for e in eig],
        "baseline": base, "summary": summary, "failures": ch, "sub_boxes": rows,
    }
    return case, data


# --- the files ----------------------------------------------------------------------------


def _g(x, d: int = 3) -> str:
    return "–" if x is None else f"{x:.{d}g}"


def _rng(a, b) -> str:
    return f"[{a:.3g}, {b:.3g}]"


def render_case(case: str, d: dict) -> list[str]:
    names, s, k = d["states"], d["summary"], d["k"]
    b = d["baseline"]
    prov = d["policy"].get("provenance") or {}
    L = [f"## {case}", "",
         f"Command: `{d['command']}`  ", f"Date: {d['date']}; machine: {d['machine']}  ",
         f"Policy: `{d['policy']['path']}` (sha256 {d['policy']['sha256'][:16]}…, "
         f"{prov.get('method', '?')} seed {prov.get('seed', '?')}, {prov.get('date', '?')}; "
         f"learned with the falsifier: {d['policy'].get('learning_reason')})  ",
         f"I = {_box(d['initial_set'])}, X = {_box(d['domain'])}, G = {_box(d['goal_set'])}, "
         f"T = {d['horizon']:g} s; k = {k} ({k ** len(names)} sub-boxes), {d['traces']} traces "
         f"per sub-box (its {2 ** len(names)} corners first), at most {d['keep']} tube points "
         f"per SDP, seed {d['seed']}.  ",
         f"Closed-loop equilibrium x_c = {_vec(d['center'])}; eigenvalues of A_cl: "
         + ", ".join(_cplx(e) for e in d["eigenvalues"]) + ".", ""]
    if max(e[0] for e in d["eigenvalues"]) >= 0:
        L += ["**A_cl is not Hurwitz**: A_cl' P + P A_cl <= -t W with P > 0 and t > 0 would make it "
              "Hurwitz (Lyapunov's theorem), so the SDP's local LMI alone forces t <= 0 and every "
              "sub-box is infeasible whatever the traces do; the rows below say nothing about the "
              "sampled decrease.", ""]
    L += [
         "| run | sub-boxes | SDP feasible | no trace left X | feasible | volume fraction of I "
         "| rate t | seconds |",
         "|---|---|---|---|---|---|---|---|",
         f"| whole I (k = 1) | 1 | {int(b['sdp_feasible'])} | {int(b['left_x'] is None)} | "
         f"{int(b['feasible'])} | {1.0 if b['feasible'] else 0.0:.4f} | {_g(b['rate'])} | "
         f"{b['seconds_tube'] + b['seconds_sdp']:.1f} |",
         f"| k = {k} | {s['sub_boxes']} | {s['sdp_feasible']} | {s['sub_boxes'] - s['left_x']} | "
         f"{s['feasible']} | {s['volume_fraction']:.4f} | – | {s['seconds']:.1f} |", ""]
    if not b["feasible"]:
        L += [f"Baseline: {b['reason'] or 'a trace left X'}"
              + (f"; a trace left X: x0 = {_vec(b['left_x']['x0'])}, t = {b['left_x']['t']:.3g} s, "
                 f"x = {_vec(b['left_x']['x'])}" if b["left_x"] else "") + ".", ""]
    L += ["States visited from the whole I: "
          + ", ".join(f"{n} {_rng(a, c)}" for n, a, c in zip(names, b["visited_lo"], b["visited_hi"]))
          + f" ({b['points']} tube points, {b['unreached']} traces not in G at T).", ""]
    ch = d["failures"]
    if s["feasible"] == 0:
        L += [f"Every one of the {s['sub_boxes']} sub-boxes is infeasible; reasons (numbers replaced "
              "by #): " + "; ".join(f"{n}× {r}" for r, n in ch["reasons"].items()) + ". Rates t "
              f"from {_g(min(r['rate'] for r in d['sub_boxes']))} to "
              f"{_g(max(r['rate'] for r in d['sub_boxes']))}.", ""]
    elif ch["failing_slices"]:
        edges = [np.linspace(lo, hi, k + 1) for lo, hi in zip(*d["initial_set"])]
        L += ["Where the infeasible sub-boxes are (infeasible / sub-boxes with that state's "
              "range in that slice):", "",
              "| state | " + " | ".join(f"slice {j}" for j in range(k)) + " |",
              "|---|" + "---|" * k]
        for i, n in enumerate(names):
            L.append(f"| {n} | " + " | ".join(
                f"{_rng(edges[i][j], edges[i][j + 1])}: {f}/{t}"
                for j, (f, t) in enumerate(ch["per_state_slice"][n])) + " |")
        L.append("")
        if ch["by_outer_count"]:
            L += ["By the number of states whose slice touches I's boundary (infeasible / "
                  "sub-boxes): " + ", ".join(f"{c}: {f}/{t}" for c, (f, t)
                                               in enumerate(ch["by_outer_count"]) if t) + ".", ""]
        bp = ch["best_pair"]
        i0, j0 = (names.index(x) for x in bp["states"])
        L += [f"The pair of states whose slices best separate infeasible from feasible sub-boxes: "
              f"{bp['states'][0]} (rows) and {bp['states'][1]} (columns); {bp['mixed']} "
              "sub-boxes lie in cells that are not all one way (infeasible / sub-boxes):", "",
              f"| {bp['states'][0]} \\ {bp['states'][1]} | "
              + " | ".join(_rng(edges[j0][c], edges[j0][c + 1]) for c in range(k)) + " |",
              "|---|" + "---|" * k]
        for a, line in enumerate(bp["table"]):
            L.append(f"| {_rng(edges[i0][a], edges[i0][a + 1])} | "
                     + " | ".join(f"{f}/{t}" for f, t in line) + " |")
        cells = [(f, t) for line in bp["table"] for f, t in line if f]
        L += ["", f"All {s['sub_boxes'] - s['feasible']} infeasible sub-boxes lie in {len(cells)} of "
              f"these {k * k} cells, which hold {sum(t for _, t in cells)} sub-boxes."]
        L += ["", "Reasons (numbers replaced by #): "
              + "; ".join(f"{n}× {r}" for r, n in ch["reasons"].items()) + ".", ""]
    L += ["Per sub-box (slice indices per state; `rate` is the SDP's best decrease rate t, "
          "positive when feasible; visited = the range of each state along the traces):", "",
          "| # | slices (" + ", ".join(names) + ") | feasible | rate | left X | points | unreached | "
          + " | ".join(f"visited {n}" for n in names) + " |",
          "|---|---|---|---|---|---|---|" + "---|" * len(names)]
    for m, r in enumerate(d["sub_boxes"]):
        L.append(f"| {m} | {tuple(r['index'])} | {'yes' if r['feasible'] else 'no'} | {_g(r['rate'])} "
                 f"| {'yes' if r['left_x'] else 'no'} | {r['points']} | {r['unreached']} | "
                 + " | ".join(_rng(a, c) for a, c in zip(r["visited_lo"], r["visited_hi"])) + " |")
    L.append("")
    if d.get("check"):
        L += render_check(case, d["check"])
    return L


def render_check(case: str, c: dict) -> list[str]:
    out = c["output"]
    formal = out.get("formal") or {}
    L = [f"### `fpl-verify check` on the {case} policy", "",
         f"Command: `{c['command']}` (exit code {c.get('exit_code')}, {c.get('seconds')} s wall); "
         f"stored {c['stored']}.", "",
         "Quoted verbatim from its JSON output:", ""]
    for key in ("verdict", "reason"):
        if key in out:
            L.append(f"- `{key}`: {json.dumps(out[key])}")
    fals = out.get("falsifier")
    if isinstance(fals, dict):
        for key in ("found", "summary", "verdict", "reason"):
            if key in fals:
                L.append(f"- `falsifier.{key}`: {json.dumps(fals[key])}")
    for key in ("verdict", "reason"):
        if key in formal:
            L.append(f"- `formal.{key}`: {json.dumps(formal[key])}")
    for key in ("seconds", "attempts"):
        if key in formal:
            L.append(f"- `formal.{key}`: {json.dumps(formal[key])}")
    L.append("")
    return L


def _vec(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"


def _box(b) -> str:
    return _vec(b[0]) + " .. " + _vec(b[1])


def _cplx(e) -> str:
    re_, im = e
    return f"{re_:.4g}" if abs(im) < 1e-12 else f"{re_:.4g}{'+' if im > 0 else '-'}{abs(im):.4g}i"


def render(all_cases: dict) -> str:
    from fpl_verify.verifier import DOMAIN_SHRINK

    L = ["# Quadratic certificates per sub-box of the initial set I", "",
         "What was run: benchmarks/quadratic_partition.py. Every state's range of I is split into "
         "k equal parts; for each of the k^n sub-boxes, closed-loop traces are simulated from it "
         "(verifier.simulate_tube: the sub-box's corners, then uniform states; RK4 over the horizon) "
         "and the verifier's SDP (verifier.sdp_quadratic) looks for V = (x - x_c)' P (x - x_c) with "
         "{V <= 1} covering the sub-box's corners and inside "
         f"{DOMAIN_SHRINK} X, the LMI A_cl' P + P A_cl <= -t W at the closed-loop equilibrium x_c, "
         "and V' <= -t |x - x_c|_W^2 at every tube point (states before the trace enters G), "
         "maximising t. The whole I (k = 1) is run the same way as the baseline. A sub-box is "
         "*feasible* when t > 0 and no trace from it left X.", "",
         "**These are necessary conditions on samples only, never a proof.** A feasible sub-box "
         "has no certificate until a backend proves one (the SDP sees only the sampled points). "
         "An infeasible sub-box rules out only quadratics of this form (centre fixed at x_c, the "
         "local LMI, {V <= 1} inside the shrunk X, decrease at every sampled state outside G); it "
         "does not exclude other centres, other levels, or non-quadratic certificates. The "
         "volume fraction is the share of I covered by feasible sub-boxes (equal volumes).", ""]
    for case, d in all_cases.items():
        L += render_case(case, d)
    return "\n".join(L).rstrip() + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("policy", help="policy JSON file")
    ap.add_argument("--k", type=int, default=4, help="parts per state's range of I (default 4)")
    ap.add_argument("--traces", type=int, default=100, help="traces per sub-box (default 100)")
    ap.add_argument("--keep", type=int, default=4000, help="tube points per SDP, at most")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--case", help="the case's key in the results (default: the problem's name)")
    ap.add_argument("--out", default=str(HERE / "results" / "quadratic_partition"),
                    help="results stem: writes STEM.json and STEM.md")
    ap.add_argument("--check-json", help="instead of running: store this `fpl-verify check --json` "
                    "output with the case (the case must exist in STEM.json)")
    ap.add_argument("--check-command", default="", help="how --check-json was produced")
    ap.add_argument("--check-exit", type=int, help="its exit code")
    ap.add_argument("--check-seconds", type=float, help="its wall time")
    args = ap.parse_args()
    if args.k < 1 or args.traces < 1 or args.keep < 1:
        ap.error("--k, --traces and --keep must be positive")
    out_json, out_md = Path(args.out + ".json"), Path(args.out + ".md")
    all_cases = json.loads(out_json.read_text()) if out_json.exists() else {}
    from fpl_verify.files import load_policy, sha256_file, write_json_atomic

    if args.check_json:
        case = args.case or load_policy(args.policy).problem.name
        if case not in all_cases:
            ap.error(f"no case {case!r} in {out_json}: run the partition first")
        all_cases[case]["check"] = {
            "command": args.check_command, "exit_code": args.check_exit,
            "seconds": args.check_seconds, "output": json.loads(Path(args.check_json).read_text()),
            "policy_sha256": sha256_file(args.policy),
            "stored": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()}
    else:
        case, data = run_case(args)
        old = all_cases.get(case, {}).get("check")
        if old and old.get("policy_sha256") == data["policy"]["sha256"]:
            data["check"] = old  # kept: a check of the same policy file
        all_cases[case] = data
    out_json.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out_json, all_cases)
    out_md.write_text(render(all_cases))
    print(f"wrote {out_md} and {out_json}")


if __name__ == "__main__":
    main()
