"""The floating-point rounding mode, which codac's interval arithmetic depends on.

``import codac`` switches the FPU to round-upward for the whole thread (GAOL,
codac's interval library, computes lower bounds as -((-a) op b) and relies on
the mode staying upward). Measured here: after the import, fegetround() is
FE_UPWARD; set back to round-to-nearest, ``Interval(1)/Interval(3)`` is the single
double nearest 1/3, which does not contain 1/3 -- unsound. And left upward,
every numpy/scipy/casadi computation of the process rounds upward.

So the codac backend imports codac and restores the caller's mode at once
(:func:`import_codac`), and runs every codac computation inside
:func:`upward` (the caller's mode restored afterwards).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from contextlib import contextmanager
from fractions import Fraction

from fpl_verify.errors import SolverFailure

_LIBM = None
_UPWARD: int | None = None
# FE_UPWARD in glibc's <fenv.h>: x86/x86-64, arm/aarch64, powerpc/mips/s390, riscv
_CANDIDATES = (0x800, 0x400000, 0x2, 0x3)


def _libm():
    global _LIBM
    if _LIBM is None:
        try:
            lib = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
            lib.fegetround.restype = ctypes.c_int
            lib.fesetround.argtypes = [ctypes.c_int]
            lib.fesetround.restype = ctypes.c_int
            _LIBM = lib
        except (OSError, AttributeError):
            _LIBM = False
    return _LIBM or None


def get_mode() -> int | None:
    """The current rounding mode (fegetround), or None where libm is not reachable."""
    lib = _libm()
    return None if lib is None else int(lib.fegetround())


def set_mode(mode: int | None) -> None:
    lib = _libm()
    if lib is not None and mode is not None:
        lib.fesetround(int(mode))


def _rounds_up() -> bool:
    one, three = float(len("1")), 3.0  # runtime values: no constant folding
    return Fraction(one / three) > Fraction(1, 3)


def upward_mode() -> int | None:
    """FE_UPWARD of this platform, found by trying the known values (None if none works)."""
    global _UPWARD
    if _UPWARD is None:
        lib = _libm()
        if lib is None:
            return None
        before = lib.fegetround()
        try:
            for mode in _CANDIDATES:
                if lib.fesetround(mode) == 0 and _rounds_up():
                    _UPWARD = mode
                    break
        finally:
            lib.fesetround(before)
    return _UPWARD


class RoundingUnavailable(SolverFailure):
    """The FPU cannot be switched to round-upward here: interval arithmetic would be unsound."""


def _require_upward() -> tuple[int, int]:
    """(the current mode, FE_UPWARD), or RoundingUnavailable naming what is missing."""
    if _libm() is None:
        raise RoundingUnavailable("cannot reach libm's fesetround to round upward: the "
                                  "interval arithmetic would be unsound, so it does not run")
    mode = upward_mode()
    if mode is None:
        raise RoundingUnavailable("no FE_UPWARD rounding mode found on this platform: the "
                                  "interval arithmetic would be unsound, so it does not run")
    return int(_libm().fegetround()), mode


@contextmanager
def upward():
    """Round upward inside the block (as codac needs), the caller's mode restored after.

    Raises :class:`RoundingUnavailable` (a solver failure) when the mode cannot be set,
    or did not take effect: never a silent round-to-nearest interval computation."""
    before, mode = _require_upward()
    set_mode(mode)
    try:
        if not _rounds_up():
            raise RoundingUnavailable("fesetround(FE_UPWARD) did not make the FPU round "
                                      "upward: the interval arithmetic would be unsound")
        yield
    finally:
        set_mode(before)


def import_codac():
    """``import codac`` without leaving the process in round-upward mode."""
    if "codac" in sys.modules:
        return sys.modules["codac"]
    before = get_mode()
    try:
        import codac
    finally:
        set_mode(before)
    return codac
