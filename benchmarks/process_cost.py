"""What one ``fpl-verify`` process pays before and around its real work.

    nice .venv/bin/python benchmarks/process_cost.py [--repeats 5] [--samples 1000]
        [--no-main] [--no-cold] [--proofs proofs/duffing_pd.cert.json ...]

Every figure is a fresh process (what a CLI call pays), wall and CPU (user + system, the
child's rusage), the median over ``--repeats`` processes:

* ``falsify examples/car.learned.policy.json --samples N``, with this tree's code and with
  main's (``git archive main``, laid out as installed, run by the same interpreter: the
  baseline in the same run), on a warm kernel cache and on a cold one (a fresh cache
  directory per process). The **fixed cost** is the process minus its work, the work being
  the same ``api.falsify`` call made a second time inside one process (everything loaded);
  the goal (issue 13) is at most 1 s.
* ``recheck`` of each proof in ``proofs/`` with ``--backend codac`` and with the default
  (auto for these files), warm and cold, and the ratio codac / default end to end (the goal
  of issue 11: at least 10x).
* Where the time goes: the same steps timed one after the other inside one process
  (imports, loading, the kernel, the solving, the confirming simulation).

The children run with bytecode caching on (``PYTHONDONTWRITEBYTECODE`` removed, a warm-up
process writes the ``.pyc`` files), as an installed Python does; the session's sandbox sets
that variable, which makes every process compile the project's modules again (measured
below too). Writes ``benchmarks/results/process_cost.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "examples" / "car.learned.policy.json"
OUT = ROOT / "benchmarks" / "results" / "process_cost.md"
GOAL = 1.0  # s, the fixed cost of one falsify process (issue 13)


def run(cmd, *, env, cwd) -> tuple[float, float, int, str, str]:
    """(wall s, CPU s of the child, exit code, stdout, stderr) of one process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=1800)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, p.returncode, p.stdout, p.stderr


def wait_for_builds(cache: str, limit: float = 300) -> None:
    """Wait for background builds of the simulation kernel in ``cache`` to finish (the
    builder removes its source file last), so that they do not run during a measurement."""
    t0 = time.perf_counter()
    while list(Path(cache).glob(".fpl_verify_sim_*.src.py")) and \
            time.perf_counter() - t0 < limit:
        time.sleep(0.25)


def med(values) -> float:
    return float(statistics.median(values))


def load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


# --- the trees ------------------------------------------------------------------------------


def main_tree(dest: Path) -> Path:
    """main's code as installed (fpl_verify/ with solvers/ inside it) in ``dest``."""
    dest.mkdir(parents=True, exist_ok=True)
    subprocess.run(f"git -C {ROOT} archive main fpl_verify solvers | tar -x -C {dest}",
                   shell=True, check=True)
    shutil.move(str(dest / "solvers"), str(dest / "fpl_verify" / "solvers"))
    return dest


def this_tree(dest: Path) -> Path:
    """This working tree's code (as it is on disk, without __pycache__) laid out as installed."""
    ignore = shutil.ignore_patterns("__pycache__", "*.orig")
    shutil.copytree(ROOT / "fpl_verify", dest / "fpl_verify", ignore=ignore)
    shutil.copytree(ROOT / "solvers", dest / "fpl_verify" / "solvers", ignore=ignore)
    return dest


def tree_env(tree: Path | None, cache: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["FPL_VERIFY_CACHE"] = cache
    env.pop("FPL_VERIFY_SIM_AOT", None)
    if tree is not None:  # main's copy first on the path (the cwd is that copy)
        env["PYTHONPATH"] = str(tree)
    return env


def check_tree(tree: Path | None, env: dict, cwd: Path) -> str:
    code = "import fpl_verify, fpl_verify.solvers as s; print(fpl_verify.__file__, s.__file__)"
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True,
                         text=True, check=True).stdout.split()
    want = str(tree if tree is not None else ROOT)
    assert all(p.startswith(want) for p in out), (want, out)
    return " ".join(out)


# --- falsify --------------------------------------------------------------------------------

WORK = """
import json, sys, time
from fpl_verify import api
args = dict(samples={samples}, seed=0)
api.falsify({policy!r}, **args)
w, c = time.perf_counter(), time.process_time()
r = api.falsify({policy!r}, **args)
print(json.dumps([time.perf_counter() - w, time.process_time() - c, r.found]))
"""

STAGES_FALSIFY = """
import json, time
T = [("start", time.perf_counter(), time.process_time())]
def mark(n):
    T.append((n, time.perf_counter(), time.process_time()))
import numpy; mark("import numpy")
from fpl_verify import cli; cli.build_parser(); mark("cli: parser, command modules")
import sympy; mark("import sympy")
from fpl_verify import api
import fpl_verify.falsifier; mark("import api, falsifier")
pol, _ = api._as_policy({policy!r}); mark("load the policy and problem files")
from fpl_verify.simulate import backend_for
backend_for(pol); mark("the simulation kernel, ready")
import scipy.optimize; mark("import scipy.optimize (adversarial search)")
import casadi; mark("import casadi")
api.falsify(pol, samples={samples}, seed=0); mark("falsify, first call (work + first use)")
api.falsify(pol, samples={samples}, seed=0); mark("falsify, second call (the work)")
print(json.dumps([(b[0], b[1] - a[1], b[2] - a[2]) for a, b in zip(T, T[1:])]))
"""


def falsify_rows(trees, args) -> tuple[list, list]:
    rows, notes = [], []
    temps = ("warm",) if args.no_cold else ("warm", "cold", "cold, build waited")
    for label, tree, cwd in trees:
        for temp in temps:
            if temp == "cold, build waited" and tree is not None:
                continue  # (main has no ahead-of-time build)
            walls, cpus = [], []
            with tempfile.TemporaryDirectory(prefix="pc-cache-") as warm_cache:
                env = tree_env(tree, warm_cache)
                cmd = [sys.executable, "-m", "fpl_verify", "falsify", str(POLICY), "--samples",
                       str(args.samples), "--quiet"]
                if temp == "warm":
                    w = run(cmd, env=env, cwd=cwd)  # builds the cache and the bytecode
                    assert w[2] in (0, 1), w[4]
                    wait_for_builds(warm_cache)  # (this branch: the AOT build, in background)
                for _ in range(args.repeats):
                    if temp != "warm":
                        d = tempfile.mkdtemp(prefix="pc-cold-")
                        env = tree_env(tree, d)
                        if temp == "cold, build waited":
                            env["FPL_VERIFY_SIM_AOT"] = "build"
                    wall, cpu, rc, out, err = run(cmd, env=env, cwd=cwd)
                    assert rc in (0, 1), err
                    walls.append(wall)
                    cpus.append(cpu)
                    if temp != "warm":
                        wait_for_builds(d)
                        shutil.rmtree(d, ignore_errors=True)
                # the work: the same call a second time in one process (warm cache)
                env = tree_env(tree, warm_cache)
                if temp != "warm":
                    run(cmd, env=env, cwd=cwd)
                    wait_for_builds(warm_cache)
                work = [json.loads(run([sys.executable, "-c", WORK.format(
                    samples=args.samples, policy=str(POLICY))], env=env, cwd=cwd)[3]
                    .splitlines()[-1]) for _ in range(3)]
            ww, wc = med(w[0] for w in work), med(w[1] for w in work)
            rows.append((label, temp, med(walls), med(cpus), ww, wc, min(walls), min(cpus)))
            print(f"falsify {label} {temp}: wall {med(walls):.2f} cpu {med(cpus):.2f} "
                  f"(work {ww:.2f}/{wc:.2f}) load {load()}", flush=True)
    return rows, notes


def stages(code: str, env, cwd) -> list:
    out = run([sys.executable, "-c", code], env=env, cwd=cwd)
    assert out[2] == 0, out[4]
    return json.loads(out[3].splitlines()[-1])


# --- recheck --------------------------------------------------------------------------------

STAGES_RECHECK = """
import json, time
T = [("start", time.perf_counter(), time.process_time())]
def mark(n):
    T.append((n, time.perf_counter(), time.process_time()))
import numpy; mark("import numpy")
from fpl_verify import cli; cli.build_parser(); mark("cli: parser, command modules")
import sympy; mark("import sympy")
from fpl_verify import verifier as prover
from fpl_verify.proving.files import load_bound, policy_obligations, check_certificate
mark("import verifier, certificate, proving")
cert, pol = load_bound({path!r}); mark("load and check the files")
obls = policy_obligations(cert, pol); mark("build the obligations (sympy)")
ch = check_certificate(cert, pol, backend={backend!r}, delta=cert.delta, timeout=cert.timeout,
                       obligations=obls)
assert ch.verdict == "VERIFIED", ch.verdict
mark("solve them ({backend}: import, load, solve)")
import scipy.integrate; mark("import scipy.integrate (the confirming simulation)")
from fpl_verify.crosscheck import crosscheck
r = crosscheck(prover.certified_policy({path!r}), random_states=64)
assert r.ok
mark("the confirming simulation (68 traces, DOP853)")
print(json.dumps([(b[0], b[1] - a[1], b[2] - a[2]) for a, b in zip(T, T[1:])]))
"""


def recheck_rows(proofs, args, done=lambda rows: None) -> list:
    rows = []
    for proof in proofs:
        for backend in ("codac", None):
            warm_only = args.no_cold or proof.name in {Path(p).name for p in args.warm_only}
            for temp in (("warm",) if warm_only else ("warm", "cold")):
                cmd = [sys.executable, "-m", "fpl_verify", "recheck", str(proof)]
                if backend:
                    cmd += ["--backend", backend]
                walls, cpus = [], []
                with tempfile.TemporaryDirectory(prefix="pc-cache-") as cache:
                    env = tree_env(None, cache)
                    if temp == "warm":
                        w = run(cmd, env=env, cwd=ROOT)
                        assert w[2] == 0, w[3] + w[4]
                    for _ in range(args.repeats):
                        if temp == "cold":
                            d = tempfile.mkdtemp(prefix="pc-cold-")
                            env = tree_env(None, d)
                        wall, cpu, rc, out, err = run(cmd, env=env, cwd=ROOT)
                        assert rc == 0, out + err
                        walls.append(wall)
                        cpus.append(cpu)
                        if temp == "cold":
                            shutil.rmtree(d, ignore_errors=True)
                rows.append((proof.name, backend or "default", temp, med(walls), med(cpus),
                             min(walls), min(cpus)))
                print(f"recheck {proof.name} {backend or 'default'} {temp}: wall {med(walls):.2f} "
                      f"cpu {med(cpus):.2f} load {load()}", flush=True)
                done(rows)
    return rows


# --- the report -----------------------------------------------------------------------------


def stage_table(title: str, data: list) -> list[str]:
    lines = [f"**{title}**", "", "| step | wall ms | CPU ms |", "|---|---:|---:|"]
    for name, wall, cpu in data:
        lines.append(f"| {name} | {wall * 1e3:.0f} | {cpu * 1e3:.0f} |")
    lines.append(f"| total | {sum(d[1] for d in data) * 1e3:.0f} | "
                 f"{sum(d[2] for d in data) * 1e3:.0f} |")
    return lines + [""]


def falsify_section(frows, fstages, nopyc, args) -> list[str]:
    L: list[str] = []
    L += ["## falsify", "",
          f"`fpl-verify falsify examples/car.learned.policy.json --samples {args.samples} "
          "--quiet`. Work: the same `api.falsify` call made a second time in one process. "
          f"Fixed cost = process - work (goal: at most {GOAL:g} s). This branch, cold: the "
          "kernel is JIT-compiled and its ahead-of-time build started in the background (not "
          "counted: a detached process; waited for before the next measurement); `cold, build "
          "waited`: `FPL_VERIFY_SIM_AOT=build`, the build inside the process.", "",
          "| code | cache | process wall s | process CPU s | work wall s | work CPU s | "
          "fixed wall s | fixed CPU s | fixed CPU s, fastest process |",
          "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for label, temp, wall, cpu, ww, wc, _, cmin in frows:
        L.append(f"| {label} | {temp} | {wall:.2f} | {cpu:.2f} | {ww:.2f} | {wc:.2f} | "
                 f"{wall - ww:.2f} | {cpu - wc:.2f} | {cmin - wc:.2f} |")
    L.append("")
    by = {(r[0], r[1]): r for r in frows}
    if ("main", "warm") in by:
        a, b = by[("this branch", "warm")], by[("main", "warm")]
        L += [f"Warm fixed cost, this branch against main: {a[2] - a[4]:.2f} s against "
              f"{b[2] - b[4]:.2f} s wall, {a[3] - a[5]:.2f} s against {b[3] - b[5]:.2f} s CPU.", ""]
    npw, npc = med(r[0] for r in nopyc), med(r[1] for r in nopyc)
    a = by[("this branch", "warm")]
    L += [f"With `PYTHONDONTWRITEBYTECODE=1` (this sandbox's setting: the project's own modules "
          f"compiled from source in every process) the same warm process takes {npw:.2f} s wall, "
          f"{npc:.2f} s CPU ({npc - a[3]:+.2f} s CPU against bytecode caching on).", ""]
    for label, data in fstages:
        L += stage_table(f"Where a warm falsify process's time goes ({label})", data)

    return L


def write(args, started, load0, frows, fstages, nopyc, rrows, rstages) -> None:
    L = ["# The fixed cost of a process (falsify, recheck)", "",
         f"`nice .venv/bin/python benchmarks/process_cost.py` ({started}; 2 cores shared with "
         f"other sessions, load average {load0} at the start, {load()} at the end). Each figure "
         f"is the median over {args.repeats} fresh processes; CPU is user + system of the child. "
         "Warm: the kernel cache holds this command's kernels (one warm-up process first); cold: "
         "a fresh cache directory for every process. Bytecode caching on (as installed).", ""]
    if frows:
        L += falsify_section(frows, fstages, nopyc, args)
    if rrows:
        L += ["## recheck", "", "`fpl-verify recheck PROOF [--backend codac]` (the default "
              "confirms a VERIFIED by simulating 64 random states and I's corners with scipy).", "",
              "| proof | backend | cache | wall s | CPU s | fastest: wall s | CPU s | "
              "codac / default, wall | CPU |",
              "|---|---|---|---:|---:|---:|---:|---:|---:|"]
        idx = {(r[0], r[1], r[2]): r for r in rrows}
        for name, backend, temp, wall, cpu, wmin, cmin in rrows:
            ratio = ""
            if backend == "default" and (name, "codac", temp) in idx:
                c = idx[(name, "codac", temp)]
                ratio = f"{c[3] / wall:.2f}x | {c[4] / cpu:.2f}x"
            else:
                ratio = " | "
            L.append(f"| {name} | {backend} | {temp} | {wall:.2f} | {cpu:.2f} | {wmin:.2f} | "
                     f"{cmin:.2f} | {ratio} |")
        L.append("")
        for backend, data in rstages:
            L += stage_table(f"Where a warm recheck of duffing_pd.cert.json goes "
                             f"(--backend {backend})", data)
    Path(args.out).write_text("\n".join(L) + "\n")
    print(f"wrote {args.out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--no-main", action="store_true", help="skip main's code (the baseline)")
    ap.add_argument("--no-cold", action="store_true", help="warm cache only")
    ap.add_argument("--no-recheck", action="store_true")
    ap.add_argument("--no-falsify", action="store_true")
    ap.add_argument("--warm-only", nargs="*", default=[], metavar="PROOF",
                    help="proofs rechecked on a warm cache only (their cold runs are long)")
    ap.add_argument("--proofs", nargs="*", default=None)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    proofs = [Path(p).resolve() for p in args.proofs] if args.proofs is not None else sorted(
        (p for p in (ROOT / "proofs").glob("*.json") if "policy" not in p.name),
        key=lambda p: (p.name != "duffing_pd.cert.json", p.name))
    started, load0 = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), load()
    tmp = Path(tempfile.mkdtemp(prefix="pc-main-"))
    try:
        trees = [("this branch", None, ROOT)]
        if not args.no_main:
            trees.append(("main", main_tree(tmp / "main"), tmp / "main"))
        for _, tree, cwd in trees:
            check_tree(tree, tree_env(tree, ""), cwd)
        frows, fstages, nopyc = [], [], []
        for label, tree, cwd in ([] if args.no_falsify else trees):
            with tempfile.TemporaryDirectory(prefix="pc-cache-") as cache:
                env = tree_env(tree, cache)
                run([sys.executable, "-m", "fpl_verify", "falsify", str(POLICY), "--samples", "10",
                     "--searches", "0", "--quiet"], env=env, cwd=cwd)  # warm the cache
                wait_for_builds(cache)
                fstages.append((label, stages(STAGES_FALSIFY.format(
                    policy=str(POLICY), samples=args.samples), env, cwd)))
        if not args.no_falsify:
            frows, _ = falsify_rows(trees, args)
            # the sandbox's PYTHONDONTWRITEBYTECODE=1: this branch's modules (a copy without
            # __pycache__) compiled in every process; the installed libraries have their .pyc
            copy = this_tree(tmp / "this")
            with tempfile.TemporaryDirectory(prefix="pc-cache-") as cache:
                env = tree_env(copy, cache) | {"PYTHONDONTWRITEBYTECODE": "1"}
                check_tree(copy, env, copy)
                cmd = [sys.executable, "-m", "fpl_verify", "falsify", str(POLICY), "--samples",
                       str(args.samples), "--quiet"]
                run(cmd, env=env, cwd=copy)
                wait_for_builds(cache)
                nopyc = [run(cmd, env=env, cwd=copy) for _ in range(args.repeats)]
        rrows, rstages = [], []
        if not args.no_recheck:
            pd = next((p for p in proofs if p.name == "duffing_pd.cert.json"), None)
            if pd is not None:
                with tempfile.TemporaryDirectory(prefix="pc-cache-") as cache:
                    env = tree_env(None, cache)
                    run([sys.executable, "-m", "fpl_verify", "recheck", str(pd)], env=env, cwd=ROOT)
                    for backend in ("codac", "auto"):
                        rstages.append((backend, stages(STAGES_RECHECK.format(
                            path=str(pd), backend=backend), env, ROOT)))
            write(args, started, load0, frows, fstages, nopyc, [], rstages)
            rrows = recheck_rows(proofs, args, lambda rows: write(
                args, started, load0, frows, fstages, nopyc, rows, rstages))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    write(args, started, load0, frows, fstages, nopyc, rrows, rstages)


if __name__ == "__main__":
    main()
