"""The batch simulator compiled ahead of time: a process loads it without numba.

:mod:`fpl_verify.simulate` generates one numba kernel per (problem, basis) and loads it
through numba's ``cache=True``. That costs every new process numba's import and its first
dispatch (about 0.25 s + 0.45 s here: numba initialises its whole CPU target, scipy's
BLAS included), more than the fixed-cost budget of a ``falsify`` process. This module
compiles the same generated module with numba's pycc (the same LLVM, the JIT's flags:
``error_model="numpy"``, the GIL released) into an extension module in the kernel cache
directory, which a later process imports in about a millisecond.

Soundness of the cache (an entry can only skip work, never change an answer):

* **The key** is a digest of everything the generated code depends on: the problem's
  state and input names and dynamics and the basis monomials (``sympy.srepr``, exact
  rationals), which form of the kernel (scalar or loop), the generator's own source (the
  text of ``simulate.py``, ``expr.py`` and this file), the versions of fpl-verify, sympy
  and numba, the interpreter, the machine and its CPU flags. Any change gives another
  name, so a stale entry is never found; theta, the sets and the weights are run-time
  arguments and are not part of it.
* **The entry** is the extension module and a manifest beside it holding the module's
  SHA-256. The module is imported only if its bytes hash to the manifest's digest; a
  module without a manifest, with another digest or that fails to import is deleted and
  not used (the caller compiles again). The manifest is written after the module, both
  atomically (``os.replace``).
* **The call**: an AOT entry point does not check its arguments' types (a float32 array
  would be read as float64), so :func:`checked_call` checks every dtype, layout and size
  before each call.

Building takes some seconds (pycc and the C compiler: 4-5 s CPU for the car, more for
bigger models), so nothing waits for it by default: on a miss ``fpl-verify falsify`` uses
numba's JIT as before and starts the build in a detached, niced background process, so
that later processes load the entry (a process whose fixed cost is the point); the
library loads an entry where there is one and never builds. ``FPL_VERIFY_SIM_AOT``
overrides: ``off`` (never), ``load`` (load, never build), ``build`` (build on a miss and
wait for it), ``background`` (build on a miss without waiting).
"""

from __future__ import annotations

import hashlib
import os
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .pycc_build import import_extension

_HERE = Path(__file__).resolve().parent
GENERATOR_FILES = (_HERE / "simulate.py", _HERE / "expr.py", _HERE / "pycc_build.py",
                   Path(__file__).resolve())
PREFIX = "fpl_verify_sim_"
MODES = ("off", "load", "build", "background")
BUILD_SECONDS = 6  # what one build takes here, about (4 s CPU)

_F2, _F1, _I2, _I1 = "f8[:,::1]", "f8[::1]", "i8[:,::1]", "i8[::1]"
# kernel(X0, lo, hi, status, stop, cost, theta, cols, ulo, uhi, xlo, xhi, glo, ghi, qu, qx,
#        hw, h, steps, scale): see simulate._KERNEL_TEMPLATE
SIGNATURE = (f"void({_F2},i8,i8,i1[::1],{_I1},{_F1},{_F2},{_I2},{_F1},{_F1},{_F1},{_F1},"
             f"{_F1},{_F1},{_F1},{_F1},{_F1},f8,i8,f8)")

_LOCK = threading.Lock()
_LOADED: dict[str, object] = {}  # the entry's path -> its kernel function, in this process
_MODE_OVERRIDE: str | None = None  # set by a CLI command (see default_mode)


def mode() -> str:
    """off | load | build: $FPL_VERIFY_SIM_AOT, else what the command set, else load."""
    env = os.environ.get("FPL_VERIFY_SIM_AOT", "").strip().lower()
    if env in MODES:
        return env
    return _MODE_OVERRIDE or "load"


@contextmanager
def default_mode(value: str):
    """Within the block, the mode is ``value`` unless $FPL_VERIFY_SIM_AOT says otherwise
    (``fpl-verify falsify`` runs in ``build``; the caller's mode is restored after)."""
    global _MODE_OVERRIDE
    if value not in MODES:
        raise ValueError(f"unknown mode {value!r}")
    before, _MODE_OVERRIDE = _MODE_OVERRIDE, value
    try:
        yield
    finally:
        _MODE_OVERRIDE = before


def _versions() -> str:
    import importlib.metadata
    import platform
    import sys

    from . import __version__

    out = [f"fpl-verify {__version__}", sys.version, platform.machine()]
    for dist in ("sympy", "numba", "llvmlite", "numpy"):
        try:
            out.append(f"{dist} {importlib.metadata.version(dist)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(f"{dist} absent")
    try:  # the CPU's features (a cache directory shared by other machines)
        flags = next((ln for ln in Path("/proc/cpuinfo").read_text().splitlines()
                      if ln.startswith(("flags", "Features"))), "")
    except OSError:
        flags = ""
    out.append(flags)
    return "\n".join(out)


_STATIC: list[str] = []  # the generator's source and the versions, read once per process


def digest(problem, basis, loop_form: bool) -> str:
    """The cache key of the kernel of (problem, basis) in the given form (see the module
    docstring): 32 hex digits."""
    import sympy as sp

    if not _STATIC:
        _STATIC.append("\n".join(p.read_text() for p in GENERATOR_FILES) + _versions())
    h = hashlib.sha256()
    for part in (_STATIC[0], SIGNATURE, "loop" if loop_form else "scalar",
                 repr(tuple(s.name for s in problem.states)),
                 repr(tuple(s.name for s in problem.inputs)),
                 *(sp.srepr(e) for e in problem.f), "|basis|",
                 *(sp.srepr(e) for e in basis.monomials)):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def _paths(base: Path, key: str) -> tuple[Path, Path]:
    import importlib.machinery

    name = PREFIX + key
    return base / (name + importlib.machinery.EXTENSION_SUFFIXES[0]), base / (name + ".sha256")


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _discard(*paths: Path) -> None:
    for p in paths:
        try:
            p.unlink()
        except OSError:
            pass


def load(base: Path, key: str):
    """The kernel function of entry ``key``, or None (no entry, or a bad one: deleted)."""
    with _LOCK:
        so, manifest = _paths(base, key)
        if str(so) in _LOADED:
            return _LOADED[str(so)]
        if not so.is_file():
            return None
        try:
            recorded = manifest.read_text().strip()
        except OSError:  # no manifest (yet: a build writes it last): not used
            return None
        try:
            ok = _file_digest(so) == recorded
        except OSError:
            return None
        if not ok:  # a tampered, torn or foreign file: never used, deleted
            _discard(so, manifest)
            return None
        try:
            fn = import_extension(so).kernel
        except Exception:  # noqa: BLE001 - unloadable (another ABI...): compile again
            _discard(so, manifest)
            return None
        _LOADED[str(so)] = fn
        return fn


def build(base: Path, key: str, source: str, *, quiet: bool = False) -> bool:
    """Compile the generated module ``source`` (its ``cache=False`` text) into entry
    ``key``: one process at a time per key (a lock file; a waiting process finds the
    entry built). Prints one line on stderr, before and after. False, without trying,
    where no C compiler is found or this build failed before (the reason is in the
    ``.failed`` file beside the entry; delete it to try again)."""
    import shutil

    failed = base / f"{PREFIX}{key}.failed"
    if failed.is_file() or not (shutil.which("cc") or shutil.which("gcc")):
        return False
    try:
        _build(base, key, source, quiet)
    except Exception as exc:  # noqa: BLE001 - not again in later processes
        try:
            failed.write_text(f"{type(exc).__name__}: {exc}\n")
        except OSError:
            pass
        return False
    return True


def _source_path(base: Path, key: str) -> Path:
    return base / f".{PREFIX}{key}.src.py"


def build_in_background(base: Path, key: str, source: str) -> bool:
    """Start :func:`build` of entry ``key`` in a detached, niced process and return at once
    (False, starting nothing, where :func:`build` would not try or another process holds
    the build's lock). The source is written beside the entry with its SHA-256 passed on
    the command line; the builder compiles only a file with that digest."""
    import shutil
    import subprocess
    import sys

    if (base / f"{PREFIX}{key}.failed").is_file() or \
            not (shutil.which("cc") or shutil.which("gcc")):
        return False
    try:
        import fcntl

        with open(base / f".{PREFIX}{key}.lock", "w") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return False  # a build is running
            src = _source_path(base, key)
            tmp = src.with_name(f"{src.name}.{os.getpid()}.tmp")
            tmp.write_text(source)
            os.replace(tmp, src)
        sha = hashlib.sha256(source.encode()).hexdigest()
        subprocess.Popen([sys.executable, "-m", "fpl_verify.sim_aot", str(base), key, sha],
                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, close_fds=True, start_new_session=True)
    except (ImportError, OSError):  # not POSIX, or the cache is not writable: no build
        return False
    return True


def _background_main(argv: list[str]) -> int:
    """``python -m fpl_verify.sim_aot BASE KEY SHA256``: the background build."""
    base, key, sha = Path(argv[0]), argv[1], argv[2]
    try:
        os.nice(10)
    except OSError:
        pass
    src = _source_path(base, key)
    try:
        source = src.read_text()
        if hashlib.sha256(source.encode()).hexdigest() != sha:
            return 3  # not the source the parent wrote
        return 0 if build(base, key, source, quiet=True) else 1
    finally:
        try:
            if hashlib.sha256(src.read_bytes()).hexdigest() == sha:
                src.unlink()
        except OSError:
            pass


def _build(base: Path, key: str, source: str, quiet: bool = False) -> None:
    import shutil
    import sys
    import tempfile
    import time

    so, manifest = _paths(base, key)
    with open(base / f".{PREFIX}{key}.lock", "w") as lock:
        try:
            import fcntl

            fcntl.flock(lock, fcntl.LOCK_EX)
        except ImportError:  # not POSIX: no lock (two builds at worst)
            pass
        if so.is_file() and manifest.is_file():
            return
        if not quiet:
            sys.stderr.write(f"note: compiling the simulation kernel of this problem once "
                             f"(about {BUILD_SECONDS} s; later processes load it from {base})\n")
            sys.stderr.flush()
        t0 = time.perf_counter()
        tmp = Path(tempfile.mkdtemp(prefix=".sim-build-", dir=base))
        try:
            _compile(tmp, PREFIX + key, source)
            built = next(tmp.glob(PREFIX + key + "*"))
            sha = _file_digest(built)
            os.replace(built, so)
            mtmp = tmp / "manifest"
            mtmp.write_text(sha + "\n")
            os.replace(mtmp, manifest)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        if not quiet:
            sys.stderr.write(f"note: simulation kernel compiled in "
                             f"{time.perf_counter() - t0:.0f} s\n")


def _compile(outdir: Path, name: str, source: str) -> None:
    """numba.pycc over the generated module, with the JIT's flags."""
    from .pycc_build import compile_extension

    namespace: dict = {"__name__": f"{name}_src"}
    exec(compile(source, f"<fpl-verify {name}>", "exec"), namespace)  # noqa: S102 (generated, token checked)
    compile_extension(outdir, name, {"kernel": (namespace["kernel"].py_func, SIGNATURE)})


def checked_call(fn, n: int, m: int, k: int, X0, lo: int, hi: int, status, stop, cost, theta,
                 cols, *rest) -> None:
    """Call an AOT kernel after checking every argument against SIGNATURE and the sizes
    the kernel was generated for (its entry point checks nothing: a wrong dtype or a
    short array would be read as something else). TypeError on any mismatch."""
    ulo, uhi, xlo, xhi, glo, ghi, qu, qx, hw, h, steps, scale = rest

    def arr(a, dtype, shape):
        if not (isinstance(a, np.ndarray) and a.dtype == dtype and a.shape == shape
                and a.flags.c_contiguous):
            raise TypeError(f"AOT kernel argument: expected {np.dtype(dtype)} {shape} C array")

    B = X0.shape[0] if isinstance(X0, np.ndarray) and X0.ndim == 2 else -1
    arr(X0, np.float64, (B, n))
    if not (0 <= lo <= hi <= B):
        raise TypeError("AOT kernel argument: range outside the batch")
    for a, dt in ((status, np.int8), (stop, np.int64), (cost, np.float64)):
        arr(a, dt, (B,))
        if not a.flags.writeable:
            raise TypeError("AOT kernel argument: an output array is read-only")
    arr(theta, np.float64, (m, k))
    arr(cols, np.int64, (m, k))
    for a, size in ((ulo, m), (uhi, m), (xlo, n), (xhi, n), (glo, n), (ghi, n), (qu, m),
                    (qx, n), (hw, n)):
        arr(a, np.float64, (size,))
    fn(X0, int(lo), int(hi), status, stop, cost, theta, cols, ulo, uhi, xlo, xhi, glo, ghi,
       qu, qx, hw, float(h), int(steps), float(scale))


if __name__ == "__main__":
    import sys

    sys.exit(_background_main(sys.argv[1:]))
