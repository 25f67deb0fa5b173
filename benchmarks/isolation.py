"""What running codac in an isolated child process costs: recheck of a shipped proof.

    .venv/bin/python benchmarks/isolation.py [--repeats 7] [--cert proofs/duffing_pd.cert.json]

The codac backend answers every query in a persistent child process
(solvers/workers.py call_isolated: a crash of codac's native code is a solver failure,
not the end of the toolkit). This times ``verifier.recheck`` of one certificate, in
one process, alternately with the isolation (the default) and without it (the search
in this process, as before), and prints the minimum and median of each, and the first
isolated recheck alone (it starts the child). A separate ``fpl-verify recheck`` run
pays the first-call cost once.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--cert", default=str(ROOT / "proofs" / "duffing_pd.cert.json"))
    args = ap.parse_args()

    from fpl_verify.solvers import codac_backend, workers

    from fpl_verify.verifier import recheck

    isolated_solve = codac_backend.CodacBackend._solve

    def in_process(self, query, delta, timeout):
        return self._search(query, delta, timeout)

    def run(isolated: bool) -> float:
        codac_backend.CodacBackend._solve = isolated_solve if isolated else in_process
        t = time.perf_counter()
        r = recheck(args.cert)
        seconds = time.perf_counter() - t
        assert r.verdict == "VERIFIED", r.line()
        return seconds

    workers.shutdown_isolated()
    run(False)  # warm the imports and codac
    first = run(True)
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(args.repeats):
        for iso in (False, True):
            times[iso].append(run(iso))
    print(f"recheck {Path(args.cert).name}, {args.repeats} runs each")
    for iso in (False, True):
        t = times[iso]
        print(f"  {'isolated  ' if iso else 'in-process'}  min {min(t):.3f} s  "
              f"median {statistics.median(t):.3f} s")
    print(f"  first isolated recheck (starts the child): {first:.3f} s")
    d = statistics.median(times[True]) - statistics.median(times[False])
    print(f"  isolation overhead (median difference): {d * 1000:+.0f} ms per recheck")


if __name__ == "__main__":
    main()
