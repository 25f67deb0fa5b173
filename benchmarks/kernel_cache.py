"""Per-process cost of the falsifier's numba kernel: compiled (cold cache) vs loaded
from the on-disk cache (warm), for 1 and 4 cars.

    .venv/bin/python benchmarks/kernel_cache.py

Each figure is a fresh Python process (what every CLI call pays): the time from
``kernel_for`` to a kernel that has run once. Printed, with the cold / warm ratio.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROBE = """
import sys, time
sys.path.insert(0, {examples!r})
from car import make_problem
from fpl_verify.basis import Basis
from fpl_verify.simulate import kernel_for
p = make_problem({cars})
t = time.perf_counter()
k = kernel_for(p, Basis.affine(p))
assert k.error is None, k.error
print(time.perf_counter() - t)
"""


def probe(cars: int, cache: str) -> float:
    env = dict(os.environ, FPL_VERIFY_CACHE=cache)
    out = subprocess.run([sys.executable, "-c", PROBE.format(examples=str(ROOT / "examples"),
                                                              cars=cars)],
                         env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    for cars in (1, 4):
        with tempfile.TemporaryDirectory() as d:
            cold = probe(cars, d)
            warm = min(probe(cars, d) for _ in range(3))
        nocache = probe(cars, "")
        print(f"{cars} car(s): compile {cold:.2f} s cold, {warm:.2f} s from the disk cache "
              f"({cold / warm:.1f}x); in memory without a cache {nocache:.2f} s")


if __name__ == "__main__":
    main()
