"""A validated interval engine: sympy expressions as tapes for one compiled kernel.

An expression (a query's constraint, a closed loop's right-hand side, V, V') becomes a
*tape*: a straight-line program, one instruction per distinct sub-expression (shared
sub-trees once), over the placeholders x[0..n-1] and constants. Nothing of the user's
text or names reaches code: the tape is an int array (opcode, argument, argument) and
the constants are pairs of doubles enclosing their exact values
(:func:`fpl_verify.solvers.base.enclose`). The compiled kernel
(:mod:`fpl_verify.interval_runtime`, loaded through the on-disk kernel cache of
:mod:`fpl_verify.simulate`, numba ``cache=True``) evaluates a tape over a batch of boxes
in outward-rounded interval arithmetic and runs the branch-and-bound; one kernel serves
every query, so a new query costs no compilation.

The tape of a query holds the constraints' values first (registers ``vout``), then, for
the mean-value form, their partial derivatives (``gout[j, i]`` = d g_j / d x_i, by
differentiating the tape itself instruction by instruction, :func:`_differentiate`).
The derivative of Min/Max/Abs is Heaviside/sign of the argument, enclosed as [0, 1] /
[-1, 1] where the argument holds 0 (a superset of the Clarke gradient: the mean-value
theorem holds for these Lipschitz functions with it).

Undefined points (sqrt or log of a negative number) are not solutions, as in the codac
backend: sqrt over [-1, 4] is sqrt over [0, 4], and a box on which a constraint's
sub-expression is undefined everywhere holds no solution. Such a box (and one with a
division by an interval holding 0, which gives the whole line) is never narrowed by the
mean-value form, whose theorem needs the function defined and Lipschitz on the box.
"""

from __future__ import annotations

import math
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sympy as sp

from .expr import as_expr
from .pycc_build import import_extension

_RUNTIME = Path(__file__).with_name("interval_runtime.py")
(CONST, VAR, ADD, SUB, MUL, DIV, NEG, POWI, SQRT, EXP, LOG, SIN, COS, TAN, TANH, ABS,
 MIN, MAX, HEAV, SIGN) = range(20)
_UNARY = {sp.sin: SIN, sp.cos: COS, sp.tan: TAN, sp.exp: EXP, sp.log: LOG, sp.tanh: TANH,
          sp.Abs: ABS}
RELATION_CODES = {"<=": 0, "<": 1, ">=": 2, ">": 3, "==": 4}
MAX_ROOT_DEPTH = 8


class NotInGrammar(ValueError):
    """An expression the interval kernel cannot enclose (the backend refuses the query)."""


@dataclass(frozen=True)
class Tape:
    """A straight-line program: instruction k = (op, a, b) writes register k."""

    code: np.ndarray  # (L, 3) int64
    const_lo: np.ndarray  # (C,) float64
    const_hi: np.ndarray
    n: int  # variables x[0..n-1]
    outputs: tuple[int, ...]  # the register of each expression given to build()
    value_end: int  # instructions before this one compute the values (the rest: gradients)

    @property
    def size(self) -> int:
        return int(self.code.shape[0])


def _enclose(value) -> tuple[float, float]:
    from fpl_verify.solvers.base import enclose

    try:
        lo, hi = enclose(value)
    except (OverflowError, ValueError) as exc:
        raise NotInGrammar(f"the constant {value} cannot be enclosed in doubles: {exc}") \
            from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise NotInGrammar(f"the constant {value} lies beyond the double range")
    return lo, hi


class _Builder:
    """sympy trees -> instructions, one per distinct sub-tree."""

    def __init__(self, variables):
        self.index = {s: i for i, s in enumerate(variables)}
        self.code: list[tuple[int, int, int]] = []
        self.consts: list[tuple[float, float]] = []
        self.memo: dict = {}
        self.const_memo: dict = {}

    def emit(self, op: int, a: int = 0, b: int = 0) -> int:
        key = (op, a, b)
        hit = self.memo.get(key)
        if hit is not None:
            return hit
        self.code.append(key)
        self.memo[key] = len(self.code) - 1
        return len(self.code) - 1

    def const(self, lo: float, hi: float) -> int:
        k = self.const_memo.get((lo, hi))
        if k is None:
            self.consts.append((lo, hi))
            k = self.const_memo[(lo, hi)] = len(self.consts) - 1
        return self.emit(CONST, k)

    def number(self, value) -> int:
        return self.const(*_enclose(value))

    def build(self, e: sp.Expr) -> int:
        hit = self.memo.get(("tree", e))
        if hit is not None:
            return hit
        r = self._build(e)
        self.memo[("tree", e)] = r
        return r

    def _fold(self, op: int, args) -> int:
        regs = [self.build(a) for a in args]
        r = regs[0]
        for q in regs[1:]:
            r = self.emit(op, r, q)
        return r

    def _build(self, e: sp.Expr) -> int:
        if e.is_Symbol:
            if e not in self.index:
                raise NotInGrammar(f"undeclared symbol {e}")
            return self.emit(VAR, self.index[e])
        if e is sp.pi:
            return self.const(3.141592653589793, 3.1415926535897936)
        if e is sp.E:
            return self.emit(EXP, self.number(1))
        if e.is_Number:
            if not e.is_finite or not (e.is_Rational or e.is_Float):
                raise NotInGrammar(f"the number {e} is not finite and real")
            return self.number(e)
        if e.is_Add:
            # terms with a negative coefficient are subtracted: a - b, not a + (-1)*b
            pos = [a for a in e.args if not _negated(a)]
            neg = [-a for a in e.args if _negated(a)]
            r = self._fold(ADD, pos) if pos else None
            for t in neg:
                q = self.build(t)
                r = self.emit(NEG, q) if r is None else self.emit(SUB, r, q)
            return r
        if e.is_Mul:
            if _negated(e):
                return self.emit(NEG, self.build(-e))
            num = [a for a in e.args if not _reciprocal(a)]
            den = [1 / a for a in e.args if _reciprocal(a)]
            r = self._fold(MUL, num) if num else self.number(1)
            if den:
                r = self.emit(DIV, r, self._fold(MUL, den))
            return r
        if e.is_Pow:
            base, exponent = e.args
            if not exponent.is_Number:
                raise NotInGrammar(f"variable exponent in {e}")
            return self._power(base, exponent)
        if isinstance(e, (sp.Min, sp.Max)):
            return self._fold(MIN if isinstance(e, sp.Min) else MAX, e.args)
        for cls, op in _UNARY.items():
            if isinstance(e, cls) and len(e.args) == 1:
                return self.emit(op, self.build(e.args[0]))
        raise NotInGrammar(f"operation {type(e).__name__} is outside the kernel's grammar")

    def _power(self, base, exponent) -> int:
        from fpl_verify.solvers.base import exact_exponent

        r = exact_exponent(exponent)
        q, k = int(r.q), 0
        while q % 2 == 0 and k <= MAX_ROOT_DEPTH:
            q //= 2
            k += 1
        if q != 1:
            raise NotInGrammar(f"fractional power {base}**{exponent} (only p/2^k)")
        b = self.build(base)
        for _ in range(k):  # x^(p/2^k) = (sqrt^k x)^p, defined for x >= 0
            b = self.emit(SQRT, b)
        p = int(r * 2**k)
        if p == 0:
            return self.number(1)
        mag = b if abs(p) == 1 else self.emit(POWI, b, abs(p))
        return mag if p > 0 else self.emit(DIV, self.number(1), mag)


def _negated(e) -> bool:
    c = e.as_coeff_Mul()[0] if e.is_Mul else (e if e.is_Number else None)
    return c is not None and c.is_Number and c.is_negative is True and not e.is_Number


def _reciprocal(a) -> bool:
    return a.is_Pow and a.exp.is_Number and a.exp.is_negative is True


def _differentiate(b: _Builder, reg: int, n: int, memo: dict) -> list[int | None]:
    """Registers of d(reg)/dx_i, i < n (None: identically 0), by forward differentiation of
    the tape itself (the chain rule instruction by instruction; no sympy). Min/Max/Abs
    use Heaviside/sign of their arguments (enclosed [0, 1] / [-1, 1] where the argument
    holds 0: a superset of the Clarke gradient, so the mean-value form stays valid for
    these Lipschitz functions). A Heaviside or sign in a value has no derivative:
    NotInGrammar (the constraint then uses the natural form only)."""
    if reg in memo:
        return memo[reg]
    op, a, c = b.code[reg]
    zero: list[int | None] = [None] * n

    def lin(x, y, fx, fy):  # fx * dx + fy * dy (fx, fy: registers or None for 1)
        out = []
        for i in range(n):
            terms = []
            for d, f in ((x[i] if x else None, fx), (y[i] if y else None, fy)):
                if d is not None:
                    terms.append(d if f is None else b.emit(MUL, f, d))
            out.append(None if not terms else terms[0] if len(terms) == 1
                       else b.emit(ADD, terms[0], terms[1]))
        return out

    def scale(x, f):
        return [None if d is None else b.emit(MUL, f, d) for d in x]

    if op == CONST:
        out = zero
    elif op == VAR:
        out = [b.number(1) if i == a else None for i in range(n)]
    elif op in (ADD, SUB):
        da, dc = _differentiate(b, a, n, memo), _differentiate(b, c, n, memo)
        out = []
        for x, y in zip(da, dc):
            if y is None:
                out.append(x)
            elif x is None:
                out.append(y if op == ADD else b.emit(NEG, y))
            else:
                out.append(b.emit(op, x, y))
    elif op == MUL:
        out = lin(_differentiate(b, a, n, memo), _differentiate(b, c, n, memo), c, a)
    elif op == DIV:  # d(a/c) = (da - (a/c) dc) / c
        da, dc = _differentiate(b, a, n, memo), _differentiate(b, c, n, memo)
        out = []
        for x, y in zip(da, dc):
            if y is not None:
                t = b.emit(MUL, reg, y)
                x = b.emit(NEG, t) if x is None else b.emit(SUB, x, t)
            out.append(None if x is None else b.emit(DIV, x, c))
    elif op == NEG:
        out = [None if d is None else b.emit(NEG, d) for d in _differentiate(b, a, n, memo)]
    elif op == POWI:  # p a^(p-1) da
        lower = a if c == 2 else b.emit(POWI, a, c - 1)
        out = scale(_differentiate(b, a, n, memo), b.emit(MUL, b.number(c), lower))
    elif op == SQRT:  # da / (2 sqrt a)
        twice = b.emit(MUL, b.number(2), reg)
        out = [None if d is None else b.emit(DIV, d, twice)
               for d in _differentiate(b, a, n, memo)]
    elif op == EXP:
        out = scale(_differentiate(b, a, n, memo), reg)
    elif op == LOG:
        out = [None if d is None else b.emit(DIV, d, a) for d in _differentiate(b, a, n, memo)]
    elif op == SIN:
        out = scale(_differentiate(b, a, n, memo), b.emit(COS, a))
    elif op == COS:
        out = scale(_differentiate(b, a, n, memo), b.emit(NEG, b.emit(SIN, a)))
    elif op in (TAN, TANH):  # 1 + tan^2, 1 - tanh^2
        sq = b.emit(POWI, reg, 2)
        f = b.emit(ADD, b.number(1), sq) if op == TAN else b.emit(SUB, b.number(1), sq)
        out = scale(_differentiate(b, a, n, memo), f)
    elif op == ABS:
        out = scale(_differentiate(b, a, n, memo), b.emit(SIGN, a))
    elif op in (MIN, MAX):  # min: H(c - a) da + H(a - c) dc
        first, second = (c, a) if op == MIN else (a, c)
        ha = b.emit(HEAV, b.emit(SUB, first, second))
        hc = b.emit(HEAV, b.emit(SUB, second, first))
        out = lin(_differentiate(b, a, n, memo), _differentiate(b, c, n, memo), ha, hc)
    else:
        raise NotInGrammar("no derivative")
    memo[reg] = out
    return out


def build_tape(variables, exprs, *, gradients: bool = True) -> tuple[Tape, np.ndarray]:
    """The tape of ``exprs`` over ``variables``, and gout: (len(exprs), n) registers of
    the partial derivatives (-1 rows where a derivative is not defined or ``gradients``
    is False). Raises NotInGrammar for an expression the kernel refuses."""
    b = _Builder(tuple(variables))
    outputs = tuple(b.build(as_expr(e)) for e in exprs)
    value_end = len(b.code)
    n = len(variables)
    gout = np.full((len(outputs), max(n, 1)), -1, np.int64)
    if gradients and n:
        memo: dict = {}
        for j, r in enumerate(outputs):
            mark = (len(b.code), len(b.consts), dict(b.memo), dict(b.const_memo), dict(memo))
            try:
                row = _differentiate(b, r, n, memo)
            except NotInGrammar:  # this constraint uses the natural form only
                del b.code[mark[0]:], b.consts[mark[1]:]
                b.memo, b.const_memo, memo = mark[2], mark[3], mark[4]
                continue
            gout[j, :n] = [b.number(0) if d is None else d for d in row]
    code = np.array(b.code, np.int64).reshape(-1, 3)
    consts = np.array(b.consts, np.float64).reshape(-1, 2)
    tape = Tape(code, consts[:, 0].copy(), consts[:, 1].copy(), n, outputs, value_end)
    return tape, gout


# --- the compiled kernel ---------------------------------------------------------------
#
# The runtime is compiled ahead of time once per machine into an extension module in the
# kernel cache directory (numba's pycc: the same source, the same LLVM compiler and flags
# as the JIT -- error_model "numpy", the GIL released -- linked into a .so). A process
# then imports it in milliseconds, without importing numba (whose import and first
# dispatch cost about 1.5 s per process, more than a small proof). Where that cannot be
# done (no cache directory, no C compiler, a numba without pycc), the runtime is
# numba-jitted with ``cache=True`` as before. FPL_VERIFY_IVK=jit forces the JIT.

_LOCK = threading.Lock()
_MODULE = None
AOT_SECONDS = 60  # what the one-off compilation takes here, about (16 s CPU, 75 s loaded)

_A2, _I2, _F1, _I1 = "f8[:,::1]", "i8[:,::1]", "f8[::1]", "i8[::1]"
AOT_EXPORTS = {
    "probe": "f8(f8,f8)",
    "codes": "UniTuple(i8,4)()",
    "evaluate": f"void({_I2},{_F1},{_F1},i8,{_A2},{_A2},{_A2},{_A2},{_I1},b1,i8)",
    "search": (f"UniTuple(i8,5)({_I2},{_F1},{_F1},i8,{_I1},{_I2},{_I1},{_A2},{_A2},i8,i8,f8,"
               f"b1,i8,{_A2},{_A2},{_A2},{_A2},{_A2},{_A2},{_I1},{_I1},{_I1},f8[:,:,::1],"
               f"{_A2},{_A2},b1[::1])"),
}


class _Runtime:
    """The runtime's entry points and search codes, from either build."""

    def __init__(self, module, kind: str):
        self.probe, self.evaluate, self.search = module.probe, module.evaluate, module.search
        self.DONE, self.BUDGET, self.FOUND, self.FULL = (int(c) for c in module.codes())
        self.kind = kind  # "aot" or "jit"


def runtime() -> _Runtime:
    """The compiled runtime (:mod:`fpl_verify.interval_runtime`), loaded once per process:
    the ahead-of-time build in the kernel cache (built on first use), else numba's JIT
    (through the on-disk cache, or in memory without one)."""
    global _MODULE
    with _LOCK:
        if _MODULE is None:
            _MODULE = _aot_runtime() or _jit_runtime()
        return _MODULE


def _jit_runtime() -> _Runtime:
    from .simulate import _cached_module

    src = _RUNTIME.read_text()
    module = _cached_module(src)
    if module is None:
        namespace: dict = {"__name__": "fpl_verify_interval_runtime_mem"}
        text = src.replace("\nCACHE = True\n", "\nCACHE = False\n")
        exec(compile(text, str(_RUNTIME), "exec"), namespace)  # noqa: S102 (our file)
        module = type("Runtime", (), namespace)
    return _Runtime(module, "jit")


def aot_path() -> Path | None:
    """Where the ahead-of-time build lives (None without a cache directory): its name
    holds a digest of the runtime's source, numba's version, the interpreter and the
    machine, so a change to any of them builds anew."""
    import hashlib
    import importlib.machinery
    import importlib.metadata
    import platform
    import sys

    from .simulate import kernel_cache_dir

    base = kernel_cache_dir()
    if base is None:
        return None
    try:
        numba_version = importlib.metadata.version("numba")
    except importlib.metadata.PackageNotFoundError:
        return None
    try:  # the CPU's features (a cache directory shared by other machines)
        flags = next((ln for ln in Path("/proc/cpuinfo").read_text().splitlines()
                      if ln.startswith(("flags", "Features"))), "")
    except OSError:
        flags = ""
    key = "\n".join([_RUNTIME.read_text(), _RUNTIME.with_name("pycc_build.py").read_text(),
                     repr(AOT_EXPORTS), numba_version, sys.version,
                     platform.machine(), flags])
    digest = hashlib.sha256(key.encode()).hexdigest()[:24]
    return base / f"fpl_verify_ivk_{digest}{importlib.machinery.EXTENSION_SUFFIXES[0]}"


def _aot_runtime() -> _Runtime | None:
    """The ahead-of-time build, imported (built first if absent); None where it cannot be
    built or loaded (the caller uses the JIT)."""
    import os

    if os.environ.get("FPL_VERIFY_IVK", "").lower() == "jit":
        return None
    import shutil

    path = aot_path()
    if path is None:
        return None
    failed = path.with_name(path.name.split(".")[0] + ".failed")
    try:
        if not path.is_file():
            if failed.is_file() or not (shutil.which("cc") or shutil.which("gcc")):
                return None  # it failed here before (the reason is in that file)
            try:
                _build_aot(path)
            except Exception as exc:  # noqa: BLE001 - not again in later processes
                failed.write_text(f"{type(exc).__name__}: {exc}\n")
                raise
        return _Runtime(import_extension(path), "aot")
    except Exception:  # noqa: BLE001 - no compiler, no pycc, a broken file: the JIT
        return None


def _build_aot(path: Path) -> None:
    """Compile the runtime into ``path`` (one process at a time: a lock file; the others
    wait and then load it). Prints one line on stderr: it takes about a minute."""
    import os
    import shutil
    import sys
    import tempfile
    import time

    base = path.parent
    base.mkdir(parents=True, exist_ok=True)
    with open(base / ".fpl_verify_ivk.lock", "w") as lock:
        try:
            import fcntl

            fcntl.flock(lock, fcntl.LOCK_EX)
        except ImportError:  # not POSIX: no lock (two builds at worst)
            pass
        if path.is_file():  # another process built it meanwhile
            return
        sys.stderr.write(f"note: compiling the interval kernel once (about {AOT_SECONDS} s; "
                         f"later processes load it from {base})\n")
        sys.stderr.flush()
        t0 = time.perf_counter()
        tmp = Path(tempfile.mkdtemp(prefix=".ivk-build-", dir=base))
        try:
            _compile_aot(tmp, path.name.split(".")[0])
            built = next(tmp.glob(path.name.split(".")[0] + "*"))
            os.replace(built, path)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        sys.stderr.write(f"note: interval kernel compiled in {time.perf_counter() - t0:.0f} s\n")


def _compile_aot(outdir: Path, name: str) -> None:
    """numba.pycc over the runtime's source, with the JIT's flags."""
    from .pycc_build import compile_extension

    src = _RUNTIME.read_text().replace("\nCACHE = True\n", "\nCACHE = False\n")
    namespace: dict = {"__name__": "fpl_verify_interval_runtime_aot"}
    exec(compile(src, str(_RUNTIME), "exec"), namespace)  # noqa: S102 (our file)
    compile_extension(outdir, name, {fn: (namespace[fn].py_func, signature)
                                     for fn, signature in AOT_EXPORTS.items()})


@contextmanager
def to_nearest():
    """Run the kernel in round-to-nearest, which its outward rounding assumes (codac's
    import switches a process to round-upward; :mod:`fpl_verify.solvers.rounding`):
    the mode is set (FE_TONEAREST is 0 in glibc on every supported platform), checked
    by dividing in compiled code (1/3 and 1/10 must give the nearest doubles), and the
    caller's restored. RuntimeError if the FPU cannot be put in that mode."""
    from .solvers.rounding import get_mode, set_mode

    rt = runtime()
    before = get_mode()
    try:
        if before not in (None, 0):
            set_mode(0)
        if not (rt.probe(1.0, 3.0) == 0.3333333333333333 and rt.probe(1.0, 10.0) == 0.1):
            raise RuntimeError("the FPU does not round to nearest; the interval kernel's "
                               "outward rounding needs it")
        yield rt
    finally:
        if before not in (None, 0):
            set_mode(before)


def evaluate(tape: Tape, lo: np.ndarray, hi: np.ndarray, *, point: bool = False,
             chunk: int = 256, registers=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Enclosures of the tape's outputs over boxes ``lo``/``hi`` (B, n): (out_lo, out_hi)
    of shape (B, len(outputs)), and each box's flags (1: a value is undefined on the
    whole box, 2: on part of it or not smooth there). ``point``: at the midpoints.
    ``registers``: an int array of registers to return instead of the outputs (e.g. the
    gradient registers ``gout`` of :func:`build_tape`: shape (B, *gout.shape))."""
    rt = runtime()
    lo = np.ascontiguousarray(lo, np.float64).reshape(-1, max(tape.n, 1))
    hi = np.ascontiguousarray(hi, np.float64).reshape(lo.shape)
    B, L = lo.shape[0], tape.size
    rlo = np.empty((L, B))
    rhi = np.empty((L, B))
    flags = np.empty(B, np.int64)
    if B and L:
        with to_nearest():
            rt.evaluate(tape.code, tape.const_lo, tape.const_hi, tape.value_end, lo, hi, rlo, rhi,
                        flags, point, chunk)
    else:
        flags[:] = 0
    out = np.asarray(tape.outputs if registers is None else registers, np.int64)
    return (np.moveaxis(rlo[out], -1, 0).copy(), np.moveaxis(rhi[out], -1, 0).copy(), flags)


__all__ = ["NotInGrammar", "Tape", "build_tape", "evaluate", "runtime"]
