"""The compiled part of the interval engine: outward-rounded interval primitives, a tape
evaluator over a batch of boxes, and the branch-and-bound (see fpl_verify/interval_kernel.py).

This file is never imported as a package module: :mod:`fpl_verify.interval_kernel` reads
its text and loads it through the on-disk kernel cache (``FPL_VERIFY_CACHE``; the file
there is rewritten if it says anything else), compiled by numba with ``cache=True``. It
holds no problem-specific code: a query reaches it as a tape (an int array of
instructions and the constants' enclosures), so one compiled kernel serves every query.

Rounding (round-to-nearest FPU, checked by the backend with probe()): IEEE + - * / sqrt
are correctly rounded, so one ulp outward (dn/up) encloses the exact result; sin, cos,
tan, exp, log, tanh come from the C library (glibc documents at most 1-2 ulp for them on
x86-64 and aarch64) and are widened by LIBM_ULPS = 4 ulp. Overflow gives an infinite
bound; a NaN bound becomes the infinite one (never a dropped box).
"""

import math

import numba
import numpy as np

CACHE = True
JIT = dict(nogil=True, error_model="numpy", cache=CACHE)

INF = np.inf
LIBM_ULPS = 4
TRIG_MAX = 1.0e6  # |x| beyond this: sin/cos give [-1, 1], tan the whole line
PI_LO = 3.141592653589793  # the double below pi
PI_HI = 3.1415926535897936  # the double above pi

# opcodes (instruction k writes register k; a, b: argument registers or indices)
CONST, VAR, ADD, SUB, MUL, DIV, NEG, POWI, SQRT, EXP, LOG, SIN, COS, TAN, TANH, ABS, \
    MIN, MAX, HEAV, SIGN = range(20)
EMPTY, CLIP = 1, 2  # box flags: a sub-expression undefined on the whole box / on part of it

# search return codes
DONE, BUDGET, FOUND, FULL = 0, 1, 2, 3
DISCARD, LEAF = -1, -2


# One ulp outward without nextafter (a libm call): in round-to-nearest,
# x - max(ETA, PHI |x|) is pred(x) or pred(pred(x)) for every finite x (Rump,
# Zimmermann, Boldo, Melquiond, "Computing predecessor and successor in rounding to
# nearest", BIT 49, 2009), PHI = 2^-53 (1 + 2^-52), ETA = 2^-1074. FLOOR = 2^-400 is
# used instead of ETA: subtracting more is still below pred(x) (rounding is monotone),
# and it keeps a widened 0 and its products normal numbers: subnormal operands cost
# about 100 cycles each, measured 2-3x on the car's decrease query. The backend checks
# that the FPU rounds to nearest (probe()). An infinite x stays infinite, or becomes NaN
# (inf - inf), which sane() turns into the infinite bound.
PHI = 2.0**-53 * (1.0 + 2.0**-52)
FLOOR = 2.0**-400


@numba.njit(**JIT)
def dn(x):
    return x - max(FLOOR, PHI * abs(x))


@numba.njit(**JIT)
def up(x):
    return x + max(FLOOR, PHI * abs(x))


@numba.njit(**JIT)
def dn_libm(x):
    for _ in range(LIBM_ULPS):
        x = dn(x)
    return x


@numba.njit(**JIT)
def up_libm(x):
    for _ in range(LIBM_ULPS):
        x = up(x)
    return x


@numba.njit(**JIT)
def dn0(x):
    # a lower bound of a quantity known to be >= 0 (also when dn(x) is NaN: x = inf)
    y = dn(x)
    return y if y >= 0.0 else 0.0


@numba.njit(**JIT)
def codes():
    # the search's return codes (the backend reads them from either build)
    return DONE, BUDGET, FOUND, FULL


@numba.njit(**JIT)
def probe(a, b):
    # a / b in this code's rounding mode (the backend checks 1/3 and 1/10: nearest)
    return a / b


@numba.njit(**JIT)
def sane(lo, hi):
    # a NaN bound becomes the infinite one
    if lo != lo:
        lo = -INF
    if hi != hi:
        hi = INF
    return lo, hi


@numba.njit(**JIT)
def mulp(a, b):
    # a product of bounds; 0 * inf is 0 (an infinite bound stands for an unbounded real)
    p = a * b
    if p != p:
        return 0.0
    return p


@numba.njit(**JIT)
def imul(al, ah, bl, bh):
    p1 = mulp(al, bl)
    p2 = mulp(al, bh)
    p3 = mulp(ah, bl)
    p4 = mulp(ah, bh)
    return dn(min(min(p1, p2), min(p3, p4))), up(max(max(p1, p2), max(p3, p4)))


@numba.njit(**JIT)
def idiv(al, ah, bl, bh):
    if bl <= 0.0 and bh >= 0.0:  # the divisor holds 0: the whole line
        return -INF, INF
    q1 = al / bl
    q2 = al / bh
    q3 = ah / bl
    q4 = ah / bh
    lo = min(min(q1, q2), min(q3, q4))
    hi = max(max(q1, q2), max(q3, q4))
    if lo != lo or hi != hi:  # inf / inf
        return -INF, INF
    return dn(lo), up(hi)


@numba.njit(**JIT)
def pow_round(x, p, upward):
    # x^p for x >= 0 by squaring, every product rounded in one direction
    r = 1.0
    base = x
    while p > 0:
        if p & 1:
            r = r * base
            if r != r:
                r = INF if upward else 0.0
            r = up(r) if upward else dn0(r)
        p >>= 1
        if p > 0:
            base = base * base
            if base != base:
                base = INF if upward else 0.0
            base = up(base) if upward else dn0(base)
    return r


@numba.njit(**JIT)
def ipowi(al, ah, p):
    # x^p, p >= 2 an integer; exact handling of an even power over an interval holding 0
    if p % 2 == 0:
        if al >= 0.0:
            return pow_round(al, p, False), pow_round(ah, p, True)
        if ah <= 0.0:
            return pow_round(-ah, p, False), pow_round(-al, p, True)
        return 0.0, pow_round(max(-al, ah), p, True)
    lo = pow_round(al, p, False) if al >= 0.0 else -pow_round(-al, p, True)
    hi = pow_round(ah, p, True) if ah >= 0.0 else -pow_round(-ah, p, False)
    return lo, hi


@numba.njit(**JIT)
def holds_point(lo, hi, c):
    # True unless it is certain that no x = (c + 2k) pi, k an integer, lies in [lo, hi]
    # (pi enclosed by its two bracketing doubles; c in {0, 0.5, 1, 1.5})
    tl = dn(lo / PI_HI) if lo >= 0.0 else dn(lo / PI_LO)
    th = up(hi / PI_LO) if hi >= 0.0 else up(hi / PI_HI)
    tl = dn(dn(tl - c) * 0.5)
    th = up(up(th - c) * 0.5)
    return math.ceil(tl) <= th


@numba.njit(**JIT)
def itrig(al, ah, is_cos):
    if not (al >= -TRIG_MAX and ah <= TRIG_MAX) or ah - al >= 6.3:
        return -1.0, 1.0
    if is_cos:
        fa = math.cos(al)
        fb = math.cos(ah)
        cmax, cmin = 0.0, 1.0
    else:
        fa = math.sin(al)
        fb = math.sin(ah)
        cmax, cmin = 0.5, 1.5
    lo = max(dn_libm(min(fa, fb)), -1.0)
    hi = min(up_libm(max(fa, fb)), 1.0)
    if holds_point(al, ah, cmax):
        hi = 1.0
    if holds_point(al, ah, cmin):
        lo = -1.0
    return lo, hi


@numba.njit(**JIT)
def holds_pole(lo, hi):
    # True unless certain that no pi/2 + k pi lies in [lo, hi]
    tl = dn(lo / PI_HI) if lo >= 0.0 else dn(lo / PI_LO)
    th = up(hi / PI_LO) if hi >= 0.0 else up(hi / PI_HI)
    return math.ceil(dn(tl - 0.5)) <= up(th - 0.5)


@numba.njit(**JIT)
def eval_tape(code, cl, ch, upto, vend, xlo, xhi, start, count, rlo, rhi, flags, point):
    """Registers 0..upto-1 for boxes xlo/xhi[start:start+count] (at their midpoints if
    ``point``) into rlo/rhi[k, b]; flags[b]: EMPTY (a value sub-expression, k < vend,
    is undefined on the whole box), CLIP (some sub-expression is undefined or not smooth
    on part of it)."""
    for b in range(count):
        flags[b] = 0
    for k in range(upto):
        op = code[k, 0]
        a = code[k, 1]
        c = code[k, 2]
        if op == CONST:
            for b in range(count):
                rlo[k, b] = cl[a]
                rhi[k, b] = ch[a]
        elif op == VAR:
            for b in range(count):
                lo = xlo[start + b, a]
                hi = xhi[start + b, a]
                if point:
                    m = min(max(0.5 * lo + 0.5 * hi, lo), hi)
                    lo = m
                    hi = m
                rlo[k, b] = lo
                rhi[k, b] = hi
        elif op == ADD:
            for b in range(count):
                rlo[k, b] = dn(rlo[a, b] + rlo[c, b])
                rhi[k, b] = up(rhi[a, b] + rhi[c, b])
        elif op == SUB:
            for b in range(count):
                rlo[k, b] = dn(rlo[a, b] - rhi[c, b])
                rhi[k, b] = up(rhi[a, b] - rlo[c, b])
        elif op == MUL:
            for b in range(count):
                lo, hi = imul(rlo[a, b], rhi[a, b], rlo[c, b], rhi[c, b])
                rlo[k, b] = lo
                rhi[k, b] = hi
        elif op == DIV:
            for b in range(count):
                bl = rlo[c, b]
                bh = rhi[c, b]
                if bl <= 0.0 and bh >= 0.0:
                    flags[b] |= CLIP
                lo, hi = idiv(rlo[a, b], rhi[a, b], bl, bh)
                rlo[k, b] = lo
                rhi[k, b] = hi
        elif op == NEG:
            for b in range(count):
                rlo[k, b] = -rhi[a, b]
                rhi[k, b] = -rlo[a, b]
        elif op == POWI:
            for b in range(count):
                lo, hi = ipowi(rlo[a, b], rhi[a, b], c)
                rlo[k, b] = lo
                rhi[k, b] = hi
        elif op == SQRT:
            for b in range(count):
                lo = rlo[a, b]
                hi = rhi[a, b]
                if hi < 0.0:
                    flags[b] |= EMPTY if k < vend else CLIP
                    lo = 0.0
                    hi = 0.0
                elif lo < 0.0:  # defined on the part >= 0 only
                    flags[b] |= CLIP
                    lo = 0.0
                rlo[k, b] = dn0(math.sqrt(lo))
                rhi[k, b] = up(math.sqrt(hi))
        elif op == EXP:
            for b in range(count):
                e = dn_libm(math.exp(rlo[a, b]))
                rlo[k, b] = e if e >= 0.0 else 0.0  # also when e is NaN (exp = inf)
                rhi[k, b] = up_libm(math.exp(rhi[a, b]))
        elif op == LOG:
            for b in range(count):
                lo = rlo[a, b]
                hi = rhi[a, b]
                if hi <= 0.0:
                    flags[b] |= EMPTY if k < vend else CLIP
                    rlo[k, b] = 0.0
                    rhi[k, b] = 0.0
                    continue
                if lo <= 0.0:
                    flags[b] |= CLIP
                    rlo[k, b] = -INF
                else:
                    rlo[k, b] = dn_libm(math.log(lo))
                rhi[k, b] = up_libm(math.log(hi))
        elif op == SIN or op == COS:
            for b in range(count):
                lo, hi = itrig(rlo[a, b], rhi[a, b], op == COS)
                rlo[k, b] = lo
                rhi[k, b] = hi
        elif op == TAN:
            for b in range(count):
                lo = rlo[a, b]
                hi = rhi[a, b]
                if not (lo >= -TRIG_MAX and hi <= TRIG_MAX) or holds_pole(lo, hi):
                    flags[b] |= CLIP
                    rlo[k, b] = -INF
                    rhi[k, b] = INF
                else:
                    rlo[k, b] = dn_libm(math.tan(lo))
                    rhi[k, b] = up_libm(math.tan(hi))
        elif op == TANH:
            for b in range(count):
                rlo[k, b] = max(dn_libm(math.tanh(rlo[a, b])), -1.0)
                rhi[k, b] = min(up_libm(math.tanh(rhi[a, b])), 1.0)
        elif op == ABS:
            for b in range(count):
                lo = rlo[a, b]
                hi = rhi[a, b]
                if lo >= 0.0:
                    rlo[k, b] = lo
                    rhi[k, b] = hi
                elif hi <= 0.0:
                    rlo[k, b] = -hi
                    rhi[k, b] = -lo
                else:
                    rlo[k, b] = 0.0
                    rhi[k, b] = max(-lo, hi)
        elif op == MIN:
            for b in range(count):
                rlo[k, b] = min(rlo[a, b], rlo[c, b])
                rhi[k, b] = min(rhi[a, b], rhi[c, b])
        elif op == MAX:
            for b in range(count):
                rlo[k, b] = max(rlo[a, b], rlo[c, b])
                rhi[k, b] = max(rhi[a, b], rhi[c, b])
        elif op == HEAV or op == SIGN:
            neg = 0.0 if op == HEAV else -1.0
            for b in range(count):
                lo = rlo[a, b]
                hi = rhi[a, b]
                if lo > 0.0:
                    rlo[k, b] = 1.0
                    rhi[k, b] = 1.0
                elif hi < 0.0:
                    rlo[k, b] = neg
                    rhi[k, b] = neg
                else:
                    rlo[k, b] = neg
                    rhi[k, b] = 1.0
        else:  # an unknown opcode: nothing is known
            for b in range(count):
                rlo[k, b] = -INF
                rhi[k, b] = INF
                flags[b] |= CLIP
        for b in range(count):
            lo, hi = sane(rlo[k, b], rhi[k, b])
            rlo[k, b] = lo
            rhi[k, b] = hi


@numba.njit(**JIT)
def evaluate(code, cl, ch, vend, xlo, xhi, rlo, rhi, flags, point, chunk):
    """Every register over every box xlo/xhi[B, n], in chunks of boxes: rlo/rhi[L, B],
    flags[B]."""
    B = xlo.shape[0]
    L = code.shape[0]
    tl = np.empty((L, chunk))
    th = np.empty((L, chunk))
    fl = np.empty(chunk, np.int64)
    for s in range(0, B, chunk):
        cnt = min(chunk, B - s)
        eval_tape(code, cl, ch, L, vend, xlo, xhi, s, cnt, tl, th, fl, point)
        for k in range(L):
            for b in range(cnt):
                rlo[k, s + b] = tl[k, b]
                rhi[k, s + b] = th[k, b]
        for b in range(cnt):
            flags[s + b] = fl[b]


@numba.njit(**JIT)
def refutes(rel, lo, hi):
    # rel: 0 <=, 1 <, 2 >=, 3 >, 4 ==; True if the constraint is false on the whole box
    if lo > hi:
        return True
    if rel == 0:
        return lo > 0.0
    if rel == 1:
        return lo >= 0.0
    if rel == 2:
        return hi < 0.0
    if rel == 3:
        return hi <= 0.0
    return lo > 0.0 or hi < 0.0


@numba.njit(**JIT)
def proves(rel, lo, hi):
    # True if the constraint certainly holds (enclosure at a point)
    if rel == 0:
        return hi <= 0.0
    if rel == 1:
        return hi < 0.0
    if rel == 2:
        return lo >= 0.0
    if rel == 3:
        return lo > 0.0
    return lo == 0.0 and hi == 0.0


@numba.njit(**JIT)
def decide(b, blo, bhi, rlo, rhi, plo, phi, flags, pflags, vout, gout, rel, delta, smear,
           enc):
    """The fate of batch box b: DISCARD, LEAF or the direction to split.
    enc[b, j, :]: the enclosure used for constraint j (natural and centred intersected)."""
    n = blo.shape[1]
    if flags[b] & EMPTY:
        return DISCARD
    centred = (flags[b] & CLIP) == 0 and (pflags[b] & EMPTY) == 0
    for j in range(vout.shape[0]):
        r = vout[j]
        lo = rlo[r, b]
        hi = rhi[r, b]
        if centred and gout[j, 0] >= 0 and not refutes(rel[j], lo, hi):
            # mean-value form g(m) + sum_i G_i(X) (X_i - m_i), m the midpoint
            clo = plo[r, b]
            chi = phi[r, b]
            for i in range(n):
                g = gout[j, i]
                xl = blo[b, i]
                xh = bhi[b, i]
                m = min(max(0.5 * xl + 0.5 * xh, xl), xh)
                ql, qh = imul(rlo[g, b], rhi[g, b], dn(xl - m), up(xh - m))
                clo = dn(clo + ql)
                chi = up(chi + qh)
            clo, chi = sane(clo, chi)
            lo = max(lo, clo)
            hi = min(hi, chi)
        enc[b, j, 0] = lo
        enc[b, j, 1] = hi
        if refutes(rel[j], lo, hi):
            return DISCARD
    best = -1
    score = -1.0
    widest = -1
    wmax = -1.0
    for i in range(n):
        xl = blo[b, i]
        xh = bhi[b, i]
        w = xh - xl
        m = 0.5 * xl + 0.5 * xh
        if not (w > delta and xl < m and m < xh):
            continue
        if w > wmax:
            wmax = w
            widest = i
        if smear:
            sm = 0.0
            for j in range(vout.shape[0]):
                g = gout[j, i]
                if g >= 0:
                    sm = max(sm, max(abs(rlo[g, b]), abs(rhi[g, b])))
            if sm * w > score:
                score = sm * w
                best = i
    if widest < 0:
        return LEAF
    if best < 0 or score <= 0.0:
        return widest
    return best


@numba.njit(**JIT)
def search(code, cl, ch, vend, vout, gout, rel, slo, shi, sp, budget, delta, smear, chunk,
           blo, bhi, rlo, rhi, plo, phi, flags, pflags, fate, enc, clo, chi, ccert):
    """Depth-first branch-and-bound over the stack slo/shi[:sp] in batches of up to
    ``chunk`` boxes, until the stack is empty, ``budget`` boxes were processed, a batch
    gave candidates (up to clo.shape[0], in clo/chi with ccert: the midpoint proves every
    constraint) or the stack could overflow. No GIL: the backend runs one search per
    thread, each on its own stack. Returns (code, sp, boxes, candidates, batches)."""
    n = slo.shape[1]
    cap = slo.shape[0]
    L = code.shape[0]
    done = 0
    batches = 0
    while sp > 0 and done < budget:
        nb = min(sp, chunk)
        if sp + nb > cap:
            return FULL, sp, done, 0, batches
        batches += 1
        base = sp - nb
        for s in range(nb):
            for i in range(n):
                blo[s, i] = slo[base + s, i]
                bhi[s, i] = shi[base + s, i]
        sp = base
        eval_tape(code, cl, ch, L, vend, blo, bhi, 0, nb, rlo, rhi, flags, False)
        eval_tape(code, cl, ch, vend, vend, blo, bhi, 0, nb, plo, phi, pflags, True)
        for b in range(nb):
            fate[b] = decide(b, blo, bhi, rlo, rhi, plo, phi, flags, pflags, vout, gout, rel,
                             delta, smear, enc)
        done += nb
        found = 0
        for s in range(nb - 1, -1, -1):  # pushed in reverse: the batch's first box on top
            f = fate[s]
            if f == DISCARD:
                continue
            if f == LEAF:
                if found < clo.shape[0]:
                    ok = (pflags[s] & EMPTY) == 0
                    for j in range(vout.shape[0]):
                        r = vout[j]
                        if not proves(rel[j], plo[r, s], phi[r, s]):
                            ok = False
                    for i in range(n):
                        clo[found, i] = blo[s, i]
                        chi[found, i] = bhi[s, i]
                    ccert[found] = ok
                    found += 1
                continue
            m = 0.5 * blo[s, f] + 0.5 * bhi[s, f]
            for i in range(n):
                slo[sp, i] = blo[s, i]
                shi[sp, i] = bhi[s, i]
                slo[sp + 1, i] = blo[s, i]
                shi[sp + 1, i] = bhi[s, i]
            slo[sp, f] = m  # upper half below, lower half on top
            shi[sp + 1, f] = m
            sp += 2
        if found > 0:
            return FOUND, sp, done, found, batches
    return (DONE if sp == 0 else BUDGET), sp, done, 0, batches
