# ruff: noqa: F821
"""The compiled part of the flowpipe engine (see :mod:`fpl_verify.proving.flowpipe`).

This text is never imported as a module of its own: :func:`fpl_verify.proving.flowpipe.runtime`
appends it to the text of :mod:`fpl_verify.interval_runtime` and loads the whole through
the on-disk kernel cache, so the outward-rounded primitives used here (``dn``, ``up``,
``imul``, ``idiv``, ``ipowi``, ``eval_tape``, ``JIT``, ``INF``; hence the file-wide noqa
F821) are interval_runtime's own, not copies. Round-to-nearest is assumed, as there
(the caller runs under :func:`fpl_verify.interval_kernel.to_nearest`).
"""

import numba
import numpy as np

# --- interval helpers over (lo, hi) pairs -----------------------------------------------


@numba.njit(**JIT)
def iadd(al, ah, bl, bh):
    return dn(al + bl), up(ah + bh)


@numba.njit(**JIT)
def isqr(al, ah):
    return ipowi(al, ah, 2)


@numba.njit(**JIT)
def quad_upper(clo, chi, B, rlo, rhi, m, P):
    """An upper bound of (x - m)' P (x - m) over every x = c + B r with c in [clo, chi]
    and r in [rlo, rhi] (B, m, P doubles taken exactly). With d = c - m and S = P + P':
    (d + B r)' P (d + B r) = d' P d + (S d)' B r + r' (B' P B) r, each term evaluated
    in outward-rounded intervals over [d] and [r] (a natural interval extension, so an
    enclosure of the exact range; squares by ipowi, which is tight over a sign change)."""
    n = clo.shape[0]
    dl = np.empty(n)
    dh = np.empty(n)
    for i in range(n):
        dl[i] = dn(clo[i] - m[i])
        dh[i] = up(chi[i] - m[i])
    # d' P d
    ql = 0.0
    qh = 0.0
    for i in range(n):
        sl, sh = isqr(dl[i], dh[i])
        pl, ph = imul(P[i, i], P[i, i], sl, sh)
        ql, qh = iadd(ql, qh, pl, ph)
        for j in range(i + 1, n):
            a = P[i, j] + P[j, i]
            al, ah = dn(a), up(a)
            xl, xh = imul(dl[i], dh[i], dl[j], dh[j])
            pl, ph = imul(al, ah, xl, xh)
            ql, qh = iadd(ql, qh, pl, ph)
    # g = S d (interval), then g' B r = sum_k (sum_i g_i B_ik) r_k
    gl = np.zeros(n)
    gh = np.zeros(n)
    for i in range(n):
        for j in range(n):
            a = P[i, j] + P[j, i]
            pl, ph = imul(dn(a), up(a), dl[j], dh[j])
            gl[i], gh[i] = iadd(gl[i], gh[i], pl, ph)
    for k in range(n):
        wl = 0.0
        wh = 0.0
        for i in range(n):
            pl, ph = imul(gl[i], gh[i], B[i, k], B[i, k])
            wl, wh = iadd(wl, wh, pl, ph)
        pl, ph = imul(wl, wh, rlo[k], rhi[k])
        ql, qh = iadd(ql, qh, pl, ph)
    # W = P B, Q = B' W (intervals), then r' Q r
    Wl = np.zeros((n, n))
    Wh = np.zeros((n, n))
    for i in range(n):
        for k in range(n):
            for j in range(n):
                pl, ph = imul(P[i, j], P[i, j], B[j, k], B[j, k])
                Wl[i, k], Wh[i, k] = iadd(Wl[i, k], Wh[i, k], pl, ph)
    Ql = np.zeros((n, n))
    Qh = np.zeros((n, n))
    for k in range(n):
        for l in range(n):
            for i in range(n):
                pl, ph = imul(B[i, k], B[i, k], Wl[i, l], Wh[i, l])
                Ql[k, l], Qh[k, l] = iadd(Ql[k, l], Qh[k, l], pl, ph)
    for k in range(n):
        sl, sh = isqr(rlo[k], rhi[k])
        pl, ph = imul(Ql[k, k], Qh[k, k], sl, sh)
        ql, qh = iadd(ql, qh, pl, ph)
        for l in range(k + 1, n):
            al, ah = iadd(Ql[k, l], Qh[k, l], Ql[l, k], Qh[l, k])
            xl, xh = imul(rlo[k], rhi[k], rlo[l], rhi[l])
            pl, ph = imul(al, ah, xl, xh)
            ql, qh = iadd(ql, qh, pl, ph)
    if qh != qh:
        return INF
    return qh
