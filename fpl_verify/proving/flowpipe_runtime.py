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


# --- the validated Taylor integrator ------------------------------------------------------
#
# Tapes (stacked, padded: codes[k], cls[k], chs[k]; lens[k] instructions, vends[k] of them
# values; outs[k, j] the register of output j, gouts[k, j, i] of d output_j / d x_i):
#   0: the saturated closed loop f (n outputs, gradients: sat' is Heaviside, [0, 1] at a
#      kink), 1: the raw policy (m outputs), 2: the chord surrogate f~(x, l) = F(x, l o pi(x))
#      over the states and the slopes l (n outputs, gradients), 3: H(x) = dF/du (n m
#      outputs, row-major; 2 and 3 only for input-affine dynamics, else placeholders), then
#      per saturation mode q (each input below its lower bound, free or above its upper
#      bound, q = sum_j code_j 3^j): 4 + 2q: the Lie derivatives f^[1..p-1] of the mode's
#      smooth closed loop (n (p - 1) outputs, gradients), 5 + 2q: f^[p] (n outputs).

RUNNING, REACHED, SPLIT, LEFT, STALLED, HORIZON, BLEWUP, PAUSED, UNDEFINED = range(9)


@numba.njit(**JIT)
def run_tape(codes, cls, chs, lens, vends, k, full, xlo, xhi, rl, rh, fl):
    """Tape k over the one box xlo/xhi (1, n): registers into rl/rh[:, 0]; True if every
    value is defined on the box (no flags: no division by an interval holding 0)."""
    upto = lens[k] if full else vends[k]
    eval_tape(codes[k], cls[k], chs[k], upto, vends[k], xlo, xhi, 0, 1, rl, rh, fl, False)
    return fl[0] == 0


@numba.njit(**JIT)
def finite(lo, hi):
    return lo > -INF and hi < INF


@numba.njit(**JIT)
def form_hull_c(c, B, rlo, rhi, xlo, xhi):
    """xlo/xhi <- an outward-rounded hull of {c + B r : r in [rlo, rhi]}."""
    n = c.shape[0]
    for i in range(n):
        lo = c[i]
        hi = c[i]
        for k in range(n):
            pl, ph = imul(B[i, k], B[i, k], rlo[k], rhi[k])
            lo = dn(lo + pl)
            hi = up(hi + ph)
        xlo[i] = lo
        xhi[i] = hi


@numba.njit(**JIT)
def in_target(tkind, tlo, thi, tm, tP, tlevel, c, B, rlo, rhi, xlo, xhi):
    """True only if the set {c + B r} (hull xlo/xhi) lies inside the target: a box
    (tkind 0) by the hull, an ellipsoid (tkind 1) by its Lohner form or its hull."""
    n = c.shape[0]
    if tkind == 0:
        for i in range(n):
            if not (xlo[i] >= tlo[i] and xhi[i] <= thi[i]):
                return False
        return True
    eye = np.eye(n)
    z = np.zeros(n)
    if quad_upper(xlo, xhi, eye, z, z, tm, tP) <= tlevel:
        return True
    return quad_upper(c, c, B, rlo, rhi, tm, tP) <= tlevel


@numba.njit(**JIT)
def inside_box(xlo, xhi, dlo, dhi):
    for i in range(xlo.shape[0]):
        if not (xlo[i] >= dlo[i] and xhi[i] <= dhi[i]):
            return False
    return True


@numba.njit(**JIT)
def apriori(codes, cls, chs, lens, vends, outs, k, par, xlo, xhi, h, dlo, dhi, elo, ehi, b1l,
            b1h, rl, rh, fl):
    """elo/ehi <- a box E with X + [0, h] f(E0) in E0 and E = X + [0, h] f(E0) (Picard-
    Lindeloef: every trace from X stays in E on [0, h]), f the vector field of tape k
    (Lipschitz; 0: the saturated closed loop; its variables after the n states are fixed
    at ``par``, b1l/b1h hold n + len(par) of them). 0 on success, LEFT if a candidate
    leaves the domain, UNDEFINED if f is not defined on it, STALLED if none was found."""
    n = xlo.shape[0]
    for j in range(par.shape[0]):
        b1l[0, n + j] = par[j]
        b1h[0, n + j] = par[j]
    for i in range(n):
        b1l[0, i] = xlo[i]
        b1h[0, i] = xhi[i]
    if not run_tape(codes, cls, chs, lens, vends, k, False, b1l, b1h, rl, rh, fl):
        return UNDEFINED
    for i in range(n):
        r = outs[k, i]
        fl_, fh_ = imul(0.0, h, rl[r, 0], rh[r, 0])
        lo = dn(xlo[i] + fl_)
        hi = up(xhi[i] + fh_)
        w = 0.1 * (hi - lo) + 1e-9 * (1.0 + abs(lo) + abs(hi))
        elo[i] = dn(lo - w)
        ehi[i] = up(hi + w)
    for _ in range(6):
        if not inside_box(elo, ehi, dlo, dhi):
            return LEFT
        for i in range(n):
            b1l[0, i] = elo[i]
            b1h[0, i] = ehi[i]
        if not run_tape(codes, cls, chs, lens, vends, k, False, b1l, b1h, rl, rh, fl):
            return UNDEFINED
        ok = True
        for i in range(n):
            r = outs[k, i]
            if not finite(rl[r, 0], rh[r, 0]):
                return UNDEFINED
            fl_, fh_ = imul(0.0, h, rl[r, 0], rh[r, 0])
            lo = dn(xlo[i] + fl_)
            hi = up(xhi[i] + fh_)
            b1l[0, i] = lo
            b1h[0, i] = hi
            if not (lo >= elo[i] and hi <= ehi[i]):
                ok = False
        if ok:
            for i in range(n):
                elo[i] = b1l[0, i]
                ehi[i] = b1h[0, i]
            return 0
        for i in range(n):
            lo = min(elo[i], b1l[0, i])
            hi = max(ehi[i], b1h[0, i])
            w = 0.2 * (hi - lo) + 1e-9 * (1.0 + abs(lo) + abs(hi))
            elo[i] = dn(lo - w)
            ehi[i] = up(hi + w)
    return STALLED


@numba.njit(**JIT)
def mode_of(codes, cls, chs, lens, vends, outs, elo, ehi, Ulo, Uhi, b1l, b1h, rl, rh, fl):
    """The saturation mode on the box E (every input's raw value below its lower bound
    (0), within its bounds (1) or above its upper bound (2) on all of E), or -1 if an
    input straddles a bound there (or the policy is not defined on E)."""
    n = elo.shape[0]
    for i in range(n):
        b1l[0, i] = elo[i]
        b1h[0, i] = ehi[i]
    if not run_tape(codes, cls, chs, lens, vends, 1, False, b1l, b1h, rl, rh, fl):
        return -1
    q = 0
    w = 1
    for j in range(Ulo.shape[0]):
        r = outs[1, j]
        lo = rl[r, 0]
        hi = rh[r, 0]
        if hi <= Ulo[j]:
            k = 0
        elif lo >= Uhi[j]:
            k = 2
        elif lo >= Ulo[j] and hi <= Uhi[j]:
            k = 1
        else:
            return -1
        q += k * w
        w *= 3
    return q


@numba.njit(**JIT)
def raw_range(codes, cls, chs, lens, vends, outs, gouts, rawgrad, c, Bs, rlo, rhi, xlo, xhi,
              elo, ehi, h, use_e, plo, phi, rl, rh, fl):
    """plo/phi <- an enclosure of every input's raw value pi_j over the set S = {c + B r}
    (use_e False) or along every trace from S over [0, h] (use_e True, E its a priori
    box): the natural range over the box (X or E) intersected, when the raw policy has
    gradients (rawgrad), with the mean-value form over the set, pi(S) in pi(c) +
    (grad pi(hull(X, c)) B) [r], plus the drift pi(x(s)) - pi(x(0)) in [0, h] grad pi(E)
    . f(E) (x(s) in E). False if the policy is not defined there."""
    n = c.shape[0]
    m = plo.shape[0]
    b1 = np.empty((1, n))
    b2 = np.empty((1, n))
    for i in range(n):
        b1[0, i] = elo[i] if use_e else xlo[i]
        b2[0, i] = ehi[i] if use_e else xhi[i]
    if not run_tape(codes, cls, chs, lens, vends, 1, False, b1, b2, rl, rh, fl):
        return False
    for j in range(m):
        plo[j] = rl[outs[1, j], 0]
        phi[j] = rh[outs[1, j], 0]
    if not rawgrad:
        return True
    mvl = np.empty(m)
    mvh = np.empty(m)
    for i in range(n):
        b1[0, i] = c[i]
        b2[0, i] = c[i]
    if not run_tape(codes, cls, chs, lens, vends, 1, False, b1, b2, rl, rh, fl):
        return True
    for j in range(m):
        mvl[j] = rl[outs[1, j], 0]
        mvh[j] = rh[outs[1, j], 0]
    for i in range(n):
        b1[0, i] = min(xlo[i], c[i])
        b2[0, i] = max(xhi[i], c[i])
    if not run_tape(codes, cls, chs, lens, vends, 1, True, b1, b2, rl, rh, fl):
        return True
    for j in range(m):
        for k in range(n):
            gl = 0.0
            gh = 0.0
            for i in range(n):
                g = gouts[1, j, i]
                a, b = imul(rl[g, 0], rh[g, 0], Bs[i, k], Bs[i, k])
                gl = dn(gl + a)
                gh = up(gh + b)
            a, b = imul(gl, gh, rlo[k], rhi[k])
            mvl[j] = dn(mvl[j] + a)
            mvh[j] = up(mvh[j] + b)
    if use_e:
        fv_l = np.empty(n)
        fv_h = np.empty(n)
        for i in range(n):
            b1[0, i] = elo[i]
            b2[0, i] = ehi[i]
        if not run_tape(codes, cls, chs, lens, vends, 0, False, b1, b2, rl, rh, fl):
            return True
        for i in range(n):
            fv_l[i] = rl[outs[0, i], 0]
            fv_h[i] = rh[outs[0, i], 0]
        if not run_tape(codes, cls, chs, lens, vends, 1, True, b1, b2, rl, rh, fl):
            return True
        for j in range(m):
            dl = 0.0
            dh = 0.0
            for i in range(n):
                g = gouts[1, j, i]
                a, b = imul(rl[g, 0], rh[g, 0], fv_l[i], fv_h[i])
                dl = dn(dl + a)
                dh = up(dh + b)
            a, b = imul(0.0, h, dl, dh)
            mvl[j] = dn(mvl[j] + a)
            mvh[j] = up(mvh[j] + b)
    for j in range(m):
        if mvl[j] == mvl[j] and mvh[j] == mvh[j]:
            plo[j] = max(plo[j], mvl[j])
            phi[j] = min(phi[j], mvh[j])
    return True


@numba.njit(**JIT)
def mode_from(plo, phi, Ulo, Uhi):
    """The saturation mode of raw values in [plo, phi] (see mode_of), -1 if one straddles."""
    q = 0
    w = 1
    for j in range(Ulo.shape[0]):
        if phi[j] <= Ulo[j]:
            k = 0
        elif plo[j] >= Uhi[j]:
            k = 2
        elif plo[j] >= Ulo[j] and phi[j] <= Uhi[j]:
            k = 1
        else:
            return -1
        q += k * w
        w *= 3
    return q


@numba.njit(**JIT)
def chord(lo, hi, a, b):
    """(l, e_lo, e_hi): sat(z) - l z in [e_lo, e_hi] for every z in [lo, hi], sat the clip
    to [a, b], l the chord slope (any double in [0, 1] is sound): sat - l z is piecewise
    linear, so its extremes are at the ends and at the bounds inside (outward)."""
    sl = min(max(lo, a), b)
    sh = min(max(hi, a), b)
    if hi > lo:
        lam = (sh - sl) / (hi - lo)
    else:
        lam = 1.0 if a < lo and lo < b else 0.0
    lam = min(max(lam, 0.0), 1.0)
    el = INF
    eh = -INF
    for k in range(4):
        z = lo if k == 0 else hi if k == 1 else a if k == 2 else b
        if k >= 2 and not (lo < z and z < hi):
            continue
        sz = min(max(z, a), b)
        pl, ph = imul(lam, lam, z, z)
        el = min(el, dn(sz - ph))
        eh = max(eh, up(sz - pl))
    return lam, el, eh


@numba.njit(**JIT)
def chord_taylor(codes, cls, chs, lens, vends, outs, gouts, p, Ulo, Uhi, kb, dlo, dhi, scale,
                 h, c, xlo, xhi, elo, ehi, pel, peh, xcl, xch, ql, qh, Al, Ah, rl, rh, fl):
    """The chord-Taylor step (see flowpipe.py, "a straddling input"): on the a priori box E
    (elo/ehi) of the true loop from X (xlo/xhi), where pi_j lies in [pel_j, peh_j] along
    every trace (raw_range), sat(pi_j) = l_j pi_j + mu_j + w_j with
    |w_j| <= delta_j; q <- T_l(c) + h^p/p! f_l^[p](E_l) + [-z, z] and A <- J_T_l over the
    expansion box xcl/xch, T_l the order-p Taylor map of the smooth f_l, E_l its own a
    priori box, z the disturbance's componentwise bound. Returns (0 or a failure code,
    the remainder's largest relative width, the disturbance's: 2 z / scale)."""
    n = c.shape[0]
    m = Ulo.shape[0]
    nv = n + 2 * m
    b1 = np.empty((1, n))
    b2 = np.empty((1, n))
    for i in range(n):
        b1[0, i] = elo[i]
        b2[0, i] = ehi[i]
    # 1. the relaxation of every input over [pel, peh], its raw values along the traces
    par = np.empty(2 * m)
    dlt = np.empty(m)
    for j in range(m):
        lo = pel[j]
        hi = peh[j]
        if not finite(lo, hi):
            return UNDEFINED, 0.0, 0.0
        if hi <= Ulo[j]:
            lam, mu, d = 0.0, Ulo[j], 0.0
        elif lo >= Uhi[j]:
            lam, mu, d = 0.0, Uhi[j], 0.0
        elif lo >= Ulo[j] and hi <= Uhi[j]:
            lam, mu, d = 1.0, 0.0, 0.0
        else:
            lam, el, eh = chord(lo, hi, Ulo[j], Uhi[j])
            mu = 0.5 * el + 0.5 * eh
            d = max(up(eh - mu), up(mu - el))
        par[j] = lam
        par[m + j] = mu
        dlt[j] = d
    # 2. the a priori box E_l of the smooth loop f_l from X
    bvl = np.empty((1, nv))
    bvh = np.empty((1, nv))
    fll = np.empty(n)
    flh = np.empty(n)
    got = apriori(codes, cls, chs, lens, vends, outs, kb, par, xlo, xhi, h, dlo, dhi, fll, flh,
                  bvl, bvh, rl, rh, fl)
    if got != 0:
        return got, 0.0, 0.0
    # 3. the disturbance: |x(h) - y(h)| <= z (x the true trace, y f_l's, from one x0):
    #    z = h D + h^2/2 M D + h^3 a/6 e^{h a} ||M D|| (M over hull(E, E_l), D over E)
    for i in range(n):
        bvl[0, i] = min(elo[i], fll[i])
        bvh[0, i] = max(ehi[i], flh[i])
    if not run_tape(codes, cls, chs, lens, vends, kb, True, bvl, bvh, rl, rh, fl):
        return UNDEFINED, 0.0, 0.0
    M = np.empty((n, n))
    a = 0.0
    for i in range(n):
        row = 0.0
        for k in range(n):
            g = gouts[kb, i, k]
            lo = rl[g, 0]
            hi = rh[g, 0]
            if not finite(lo, hi):
                return UNDEFINED, 0.0, 0.0
            M[i, k] = max(hi, 0.0) if i == k else max(abs(lo), abs(hi))
            row = up(row + M[i, k])
        a = max(a, row)
    if not run_tape(codes, cls, chs, lens, vends, 3, False, b1, b2, rl, rh, fl):
        return UNDEFINED, 0.0, 0.0
    D = np.zeros(n)
    for i in range(n):
        for j in range(m):
            r = outs[3, i * m + j]
            if not finite(rl[r, 0], rh[r, 0]):
                return UNDEFINED, 0.0, 0.0
            D[i] = up(D[i] + up(max(abs(rl[r, 0]), abs(rh[r, 0])) * dlt[j]))
    MD = np.zeros(n)
    nmd = 0.0
    for i in range(n):
        for k in range(n):
            MD[i] = up(MD[i] + up(M[i, k] * D[k]))
        nmd = max(nmd, MD[i])
    ha = up(h * a)
    eha = up_libm(math.exp(ha))
    tail = up(up(up(up(h * h) * h) * a) / 6.0)
    tail = up(up(tail * eha) * nmd)
    h2 = up(0.5 * up(h * h))
    z = np.empty(n)
    zmax = 0.0
    for i in range(n):
        z[i] = up(up(up(h * D[i]) + up(h2 * MD[i])) + tail)
        zmax = max(zmax, 2.0 * z[i] / scale[i])
        if not z[i] < INF:
            return UNDEFINED, 0.0, 0.0
    # 4. the remainder h^p/p! f_l^[p](E_l)
    hpl = 1.0
    hph = 1.0
    for j in range(1, p + 1):
        hpl, hph = imul(hpl, hph, h, h)
        hpl, hph = idiv(hpl, hph, float(j), float(j))
    for i in range(n):
        bvl[0, i] = fll[i]
        bvh[0, i] = flh[i]
    kr = kb + 2
    if not run_tape(codes, cls, chs, lens, vends, kr, False, bvl, bvh, rl, rh, fl):
        return UNDEFINED, 0.0, 0.0
    rmax = 0.0
    for i in range(n):
        r = outs[kr, i]
        lo, hi = imul(hpl, hph, rl[r, 0], rh[r, 0])
        rmax = max(rmax, (hi - lo) / scale[i])
        ql[i] = dn(lo - z[i])
        qh[i] = up(hi + z[i])
    # 5. the Taylor map's Jacobian over the expansion box, and T_l(c)
    kp = kb + 1
    for i in range(n):
        bvl[0, i] = xcl[i]
        bvh[0, i] = xch[i]
    if not run_tape(codes, cls, chs, lens, vends, kp, True, bvl, bvh, rl, rh, fl):
        return UNDEFINED, 0.0, 0.0
    for i in range(n):
        for k in range(n):
            Al[i, k] = 1.0 if i == k else 0.0
            Ah[i, k] = Al[i, k]
    hjl = 1.0
    hjh = 1.0
    for j in range(1, p):
        hjl, hjh = imul(hjl, hjh, h, h)
        hjl, hjh = idiv(hjl, hjh, float(j), float(j))
        for i in range(n):
            for k in range(n):
                g = gouts[kp, (j - 1) * n + i, k]
                lo, hi = imul(hjl, hjh, rl[g, 0], rh[g, 0])
                Al[i, k] = dn(Al[i, k] + lo)
                Ah[i, k] = up(Ah[i, k] + hi)
    for i in range(n):
        bvl[0, i] = c[i]
        bvh[0, i] = c[i]
    if not run_tape(codes, cls, chs, lens, vends, kp, False, bvl, bvh, rl, rh, fl):
        return UNDEFINED, 0.0, 0.0
    for i in range(n):
        ql[i] = dn(ql[i] + c[i])
        qh[i] = up(qh[i] + c[i])
    hjl = 1.0
    hjh = 1.0
    for j in range(1, p):
        hjl, hjh = imul(hjl, hjh, h, h)
        hjl, hjh = idiv(hjl, hjh, float(j), float(j))
        for i in range(n):
            r = outs[kp, (j - 1) * n + i]
            lo, hi = imul(hjl, hjh, rl[r, 0], rh[r, 0])
            ql[i] = dn(ql[i] + lo)
            qh[i] = up(qh[i] + hi)
    return 0, rmax, zmax


@numba.njit(**JIT)
def straddle_axis(codes, cls, chs, lens, vends, outs, gouts, pxl, pxh, c, Bs, rlo, rhi, Ulo,
                  Uhi, ssplit, normal, b1l, b1h, rl, rh, fl):
    """Where the set itself (raw values in [pxl, pxh]) straddles a bound so widely that the chord's
    disturbance exceeds ``ssplit`` of the input's range: the frame direction that
    contributes most to that input's raw value over the set, or (``normal``) n + j for
    input j: split in the switching surface's normal coordinate (normal_frame). A search
    splits there; any choice is sound, a re-check takes it from the file. -1 otherwise."""
    n = c.shape[0]
    worst = -1
    most = ssplit
    for j in range(Ulo.shape[0]):
        lo = pxl[j]
        hi = pxh[j]
        if not finite(lo, hi) or (lo >= Ulo[j] and hi <= Uhi[j]) or hi <= Ulo[j] \
                or lo >= Uhi[j]:
            continue
        _, el, eh = chord(lo, hi, Ulo[j], Uhi[j])
        rel = 0.5 * (eh - el) / (Uhi[j] - Ulo[j])
        if rel > most:
            most = rel
            worst = j
    if worst < 0:
        return -1
    if normal:
        return n + worst
    for i in range(n):
        b1l[0, i] = c[i]
        b1h[0, i] = c[i]
    if not run_tape(codes, cls, chs, lens, vends, 1, True, b1l, b1h, rl, rh, fl):
        return -1
    best = -1
    score = 0.0
    for k in range(n):
        gb = 0.0
        for i in range(n):
            g = gouts[1, worst, i]
            gb += (0.5 * rl[g, 0] + 0.5 * rh[g, 0]) * Bs[i, k]
        w = abs(gb) * (rhi[k] - rlo[k])
        if w > score:
            score = w
            best = k
    return best


@numba.njit(**JIT)
def normal_frame(codes, cls, chs, lens, vends, outs, gouts, j, c, B, rlo, rhi, inflate, Bn, slo,
                 shi):
    """The set {c + B r : r in [rlo, rhi]} in a frame one of whose coordinates is input j's
    raw value linearised at c (the switching surface's normal coordinate), so that a split
    there halves the raw range's linear part at once (a split along r_k halves only
    r_k's share of it). With a = grad pi_j(c) B (midpoints; any doubles are sound) and k
    the direction of the largest |a_k| w_k: s = N r, N = I with row k replaced by a;
    Bn <- B N^-1 (doubles: its other columns lie in the surface's tangent plane), and
    [slo, shi] <- an outward enclosure of inv(Bn) B [r] (inv(Bn) enclosed by the Neumann
    series around Y = fl(inv(Bn)): ||inv(Bn) - Y|| <= ||Y|| delta / (1 - delta), delta >=
    ||I - Y Bn||_inf), so {c + Bn s : s in [slo, shi]} holds the set. Returns k; n + k
    (not re-framed) when sum_i |a_i| w_i > inflate |a_k| w_k (the re-framed set would be
    that many times the set's volume); -1 if the gradient is not defined or vanishes, or
    Bn is too ill-conditioned."""
    n = c.shape[0]
    L = codes.shape[1]
    rl = np.empty((L, 1))
    rh = np.empty((L, 1))
    fl = np.empty(1, np.int64)
    b1 = np.empty((1, n))
    for i in range(n):
        b1[0, i] = c[i]
    if not run_tape(codes, cls, chs, lens, vends, 1, True, b1, b1, rl, rh, fl):
        return -1
    a = np.zeros(n)
    for k in range(n):
        for i in range(n):
            g = gouts[1, j, i]
            a[k] += (0.5 * rl[g, 0] + 0.5 * rh[g, 0]) * B[i, k]
    best = -1
    score = 0.0
    for k in range(n):
        w = abs(a[k]) * (rhi[k] - rlo[k])
        if w > score:
            score = w
            best = k
    if best < 0 or not (abs(a[best]) > 0.0 and abs(a[best]) < INF):
        return -1
    total = 0.0
    for k in range(n):
        total += abs(a[k]) * (rhi[k] - rlo[k])
    if not total <= inflate * score:
        # the re-framed set's volume is total / score times the set's: split r_best instead
        return n + best
    for i in range(n):
        for k in range(n):
            Bn[i, k] = B[i, k] / a[best] if k == best else B[i, k] - (a[k] / a[best]) * B[i, best]
            if not abs(Bn[i, k]) < INF:
                return -1
    Y = np.linalg.inv(Bn)
    delta = 0.0
    for i in range(n):
        row = 0.0
        for q in range(n):
            lo = 1.0 if i == q else 0.0
            hi = lo
            for k in range(n):
                pl, ph = imul(Y[i, k], Y[i, k], Bn[k, q], Bn[k, q])
                lo = dn(lo - ph)
                hi = up(hi - pl)
            row = up(row + max(abs(lo), abs(hi)))
        delta = max(delta, row)
    if not delta < 0.5:
        return -1
    norm = 0.0
    for i in range(n):
        row = 0.0
        for q in range(n):
            row = up(row + abs(Y[i, q]))
        norm = max(norm, row)
    if not norm < INF:
        return -1
    e = up(up(norm * delta) / dn(1.0 - delta))
    Il = np.empty((n, n))
    Ih = np.empty((n, n))
    for i in range(n):
        for q in range(n):
            Il[i, q] = dn(Y[i, q] - e)
            Ih[i, q] = up(Y[i, q] + e)
    Bp = B.copy()
    Ml = np.empty((n, n))
    Mh = np.empty((n, n))
    imatmat(Il, Ih, Bp, Bp, Ml, Mh)
    imatvec(Ml, Mh, rlo, rhi, slo, shi)
    for i in range(n):
        if not finite(slo[i], shi[i]):
            return -1
    return best


@numba.njit(**JIT)
def rigorous_inverse(Q, Il, Ih):
    """Il/Ih <- an interval matrix holding inv(Q): M = Q' (Q near orthogonal), with
    ||I - M Q||_inf <= delta < 1 (outward) inv(Q) = sum_k (I - MQ)^k M lies within
    ||M|| delta / (1 - delta) of M entrywise. False if delta >= 1/2."""
    n = Q.shape[0]
    delta = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            lo = 1.0 if i == j else 0.0
            hi = lo
            for k in range(n):
                pl, ph = imul(Q[k, i], Q[k, i], Q[k, j], Q[k, j])
                lo = dn(lo - ph)
                hi = up(hi - pl)
            row = up(row + max(abs(lo), abs(hi)))
        delta = max(delta, row)
    if not delta < 0.5:
        return False
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row = up(row + abs(Q[j, i]))
        norm = max(norm, row)
    e = up(up(norm * delta) / dn(1.0 - delta))
    for i in range(n):
        for j in range(n):
            Il[i, j] = dn(Q[j, i] - e)
            Ih[i, j] = up(Q[j, i] + e)
    return True


@numba.njit(**JIT)
def imatvec(Al, Ah, xl, xh, yl, yh):
    """y <- A x (interval matrix, interval vector), outward."""
    n = Al.shape[0]
    for i in range(n):
        lo = 0.0
        hi = 0.0
        for k in range(Al.shape[1]):
            pl, ph = imul(Al[i, k], Ah[i, k], xl[k], xh[k])
            lo = dn(lo + pl)
            hi = up(hi + ph)
        yl[i] = lo
        yh[i] = hi


@numba.njit(**JIT)
def imatmat(Al, Ah, Bl, Bh, Cl, Ch):
    n = Al.shape[0]
    for i in range(n):
        for j in range(Bl.shape[1]):
            lo = 0.0
            hi = 0.0
            for k in range(Al.shape[1]):
                pl, ph = imul(Al[i, k], Ah[i, k], Bl[k, j], Bh[k, j])
                lo = dn(lo + pl)
                hi = up(hi + ph)
            Cl[i, j] = lo
            Ch[i, j] = hi


@numba.njit(**JIT)
def flow_one(s, codes, cls, chs, lens, vends, outs, gouts, p, Ulo, Uhi, affine, kb, rawgrad, straddle,
             ssplit, snormal, dlo, dhi, scale,
             tkind, tlo, thi, tm, tP, tlevel, horizon, hmax, kink_h, hmin, split_w, max_w,
             split_g, tol, grow, max_steps, C, B, Rlo, Rhi, T, H, budget, may_split, status, nsteps,
             kinds, rec, axis):
    """Advance set s ({C[s] + B[s] r : r in [Rlo[s], Rhi[s]]} at time T[s], next step H[s])
    until it lies in the target (REACHED), ``budget[s]`` steps were taken (PAUSED; -1: no
    limit), it grew wider than split_w (relative to ``scale``) and than split_g times its
    width at the call's start (SPLIT, if may_split[s]) or wider than max_w (BLEWUP), or
    a step failed (LEFT: the a priori enclosure left the domain;
    STALLED; HORIZON; UNDEFINED). The set's arrays hold the state reached; nsteps[s] the
    steps taken; kinds[s, 0/1] the smooth / first-order steps; rec[s, k] (if it has room)
    the time and hull after step k."""
    n = C.shape[1]
    m = Ulo.shape[0]
    L = codes.shape[1]
    rl = np.empty((L, 1))
    rh = np.empty((L, 1))
    fl = np.empty(1, np.int64)
    b1l = np.empty((1, n))
    b1h = np.empty((1, n))
    xlo = np.empty(n)
    xhi = np.empty(n)
    elo = np.empty(n)
    ehi = np.empty(n)
    ql = np.empty(n)
    qh = np.empty(n)
    Al = np.empty((n, n))
    Ah = np.empty((n, n))
    ABl = np.empty((n, n))
    ABh = np.empty((n, n))
    Il = np.empty((n, n))
    Ih = np.empty((n, n))
    Ml = np.empty((n, n))
    Mh = np.empty((n, n))
    vl = np.empty(n)
    vh = np.empty(n)
    wl = np.empty(n)
    wh = np.empty(n)
    nopar = np.empty(0)
    pel = np.empty(Ulo.shape[0])
    peh = np.empty(Ulo.shape[0])
    pxl = np.empty(Ulo.shape[0])
    pxh = np.empty(Ulo.shape[0])
    zmax = 0.0
    chordal = affine and straddle == 1  # a straddling input: the chord-Taylor step
    # the mean-value raw ranges come with the chord-Taylor step (a FIRST_ORDER file is
    # replayed with the natural ranges over E it was found with)
    rawgrad = rawgrad and straddle == 1
    c = C[s].copy()
    Bs = B[s].copy()
    rlo = Rlo[s].copy()
    rhi = Rhi[s].copy()
    t = T[s]
    h = H[s]
    taken = 0
    code = RUNNING
    form_hull_c(c, Bs, rlo, rhi, xlo, xhi)
    w0 = 0.0  # the set's width when this call began (a split compares with it)
    for i in range(n):
        w0 = max(w0, (xhi[i] - xlo[i]) / scale[i])
    if in_target(tkind, tlo, thi, tm, tP, tlevel, c, Bs, rlo, rhi, xlo, xhi):
        code = REACHED
    elif not inside_box(xlo, xhi, dlo, dhi):
        code = LEFT
    while code == RUNNING:
        if budget[s] >= 0 and taken >= budget[s]:
            code = PAUSED
            break
        if nsteps[s] + taken >= max_steps or not t < horizon:
            code = HORIZON
            break
        h = min(h, hmax, horizon - t)
        # 1. the a priori enclosure E over [t, t + h] and the saturation mode on it
        mode = -1
        fail = 0
        while True:
            if h < hmin:
                fail = STALLED if fail == 0 else fail
                break
            got = apriori(codes, cls, chs, lens, vends, outs, 0, nopar, xlo, xhi, h, dlo, dhi,
                          elo, ehi, b1l, b1h, rl, rh, fl)
            if got != 0:
                fail = got
                h = 0.5 * h
                continue
            fail = 0
            if raw_range(codes, cls, chs, lens, vends, outs, gouts, rawgrad, c, Bs, rlo, rhi,
                         xlo, xhi, elo, ehi, h, True, pel, peh, rl, rh, fl):
                mode = mode_from(pel, peh, Ulo, Uhi)
            else:
                mode = -1
            if mode < 0 and h > kink_h:  # straddling: a shorter step may fit one mode,
                # unless the set itself straddles (then the chord-Taylor step takes h)
                if chordal and raw_range(codes, cls, chs, lens, vends, outs, gouts, rawgrad, c,
                                         Bs, rlo, rhi, xlo, xhi, elo, ehi, h, False, pxl, pxh,
                                         rl, rh, fl) and mode_from(pxl, pxh, Ulo, Uhi) < 0:
                    mode = -2
                    break
                h = max(kink_h, 0.5 * h)
                continue
            if mode < 0 and chordal:
                mode = -2
            break
        if fail != 0:
            code = fail
            break
        if mode == -2 and may_split[s] and ssplit > 0.0 and raw_range(
                codes, cls, chs, lens, vends, outs, gouts, rawgrad, c, Bs, rlo, rhi, xlo, xhi,
                elo, ehi, h, False, pxl, pxh, rl, rh, fl):
            k = straddle_axis(codes, cls, chs, lens, vends, outs, gouts, pxl, pxh, c, Bs, rlo,
                              rhi, Ulo, Uhi, ssplit, snormal, b1l, b1h, rl, rh, fl)
            if k >= 0:
                axis[s] = k
                code = SPLIT
                break
        # the expansion box: the hull of the set and of its centre c (after a split c
        # may lie outside its half)
        for i in range(n):
            b1l[0, i] = min(xlo[i], c[i])
            b1h[0, i] = max(xhi[i], c[i])
        # 2. x(t + h) in q + A B [r] with q = T(c) + R, A = the Taylor map's interval
        #    Jacobian over the expansion box (mean-value form)
        if mode >= 0:
            kp = 4 + 2 * mode
            kr = kp + 1
            # remainder h^p / p! f^[p](E)
            hpl = 1.0
            hph = 1.0
            for j in range(1, p + 1):
                hpl, hph = imul(hpl, hph, h, h)
                hpl, hph = idiv(hpl, hph, float(j), float(j))
            bl2 = np.empty((1, n))
            bh2 = np.empty((1, n))
            for i in range(n):
                bl2[0, i] = elo[i]
                bh2[0, i] = ehi[i]
            if not run_tape(codes, cls, chs, lens, vends, kr, False, bl2, bh2, rl, rh, fl):
                code = UNDEFINED
                break
            rmax = 0.0
            for i in range(n):
                r = outs[kr, i]
                a, b = imul(hpl, hph, rl[r, 0], rh[r, 0])
                ql[i] = a
                qh[i] = b
                rmax = max(rmax, (b - a) / scale[i])
            # Jacobian over the expansion box
            if not run_tape(codes, cls, chs, lens, vends, kp, True, b1l, b1h, rl, rh, fl):
                code = UNDEFINED
                break
            for i in range(n):
                for k in range(n):
                    Al[i, k] = 1.0 if i == k else 0.0
                    Ah[i, k] = Al[i, k]
            hjl = 1.0
            hjh = 1.0
            for j in range(1, p):
                hjl, hjh = imul(hjl, hjh, h, h)
                hjl, hjh = idiv(hjl, hjh, float(j), float(j))
                for i in range(n):
                    for k in range(n):
                        g = gouts[kp, (j - 1) * n + i, k]
                        a, b = imul(hjl, hjh, rl[g, 0], rh[g, 0])
                        Al[i, k] = dn(Al[i, k] + a)
                        Ah[i, k] = up(Ah[i, k] + b)
            # T(c): the polynomial at the point c
            for i in range(n):
                bl2[0, i] = c[i]
                bh2[0, i] = c[i]
            if not run_tape(codes, cls, chs, lens, vends, kp, False, bl2, bh2, rl, rh, fl):
                code = UNDEFINED
                break
            for i in range(n):
                ql[i] = dn(ql[i] + c[i])
                qh[i] = up(qh[i] + c[i])
            hjl = 1.0
            hjh = 1.0
            for j in range(1, p):
                hjl, hjh = imul(hjl, hjh, h, h)
                hjl, hjh = idiv(hjl, hjh, float(j), float(j))
                for i in range(n):
                    r = outs[kp, (j - 1) * n + i]
                    a, b = imul(hjl, hjh, rl[r, 0], rh[r, 0])
                    ql[i] = dn(ql[i] + a)
                    qh[i] = up(qh[i] + b)
            kinds[s, 0] += 1
        elif chordal:
            got, rmax, zmax = chord_taylor(codes, cls, chs, lens, vends, outs, gouts, p, Ulo, Uhi, kb,
                                     dlo, dhi, scale, h, c, xlo, xhi, elo, ehi, pel, peh,
                                     b1l[0],
                                     b1h[0], ql, qh, Al, Ah, rl, rh, fl)
            if got != 0:  # f_l's a priori box: a shorter step, or the failure
                if got != UNDEFINED and 0.5 * h >= max(hmin, 0.5 * kink_h):
                    h = 0.5 * h
                    continue
                code = got
                break
            kinds[s, 2] += 1
        elif affine:
            # a kink, input-affine dynamics: the saturated input as a bounded input.
            # sat(pi_j) = l_j pi_j + e_j(t), e_j(t) in [e_j] (chord over pi_j(E)), so
            # x' = f~(x) + H(x) e(t) with f~(x) = F(x, l o pi(x)) smooth:
            # x(t+h) in x0 + h f~(x0) + (h^2/2) J~(E) f(E) + h H(E) [e]
            nv = n + m
            bl2 = np.empty((1, nv))
            bh2 = np.empty((1, nv))
            for i in range(n):
                bl2[0, i] = elo[i]
                bh2[0, i] = ehi[i]
            b1 = np.empty((1, n))
            b2 = np.empty((1, n))
            for i in range(n):
                b1[0, i] = elo[i]
                b2[0, i] = ehi[i]
            if not run_tape(codes, cls, chs, lens, vends, 1, False, b1, b2, rl, rh, fl):
                code = UNDEFINED
                break
            lam = np.empty(m)
            errl = np.empty(m)
            errh = np.empty(m)
            for j in range(m):
                r = outs[1, j]
                lam[j], errl[j], errh[j] = chord(rl[r, 0], rh[r, 0], Ulo[j], Uhi[j])
            for j in range(m):
                bl2[0, n + j] = lam[j]
                bh2[0, n + j] = lam[j]
            # f(E), the true loop's values (tape 0), then J~(E) (tape 2 over E and l)
            if not run_tape(codes, cls, chs, lens, vends, 0, False, b1, b2, rl, rh, fl):
                code = UNDEFINED
                break
            for i in range(n):
                r = outs[0, i]
                vl[i] = rl[r, 0]
                vh[i] = rh[r, 0]
            if not run_tape(codes, cls, chs, lens, vends, 2, True, bl2, bh2, rl, rh, fl):
                code = UNDEFINED
                break
            h2l, h2h = imul(h, h, h, h)
            h2l, h2h = 0.5 * h2l, 0.5 * h2h  # exact
            for i in range(n):
                lo = 0.0
                hi = 0.0
                for k in range(n):
                    g = gouts[2, i, k]
                    a, b = imul(rl[g, 0], rh[g, 0], vl[k], vh[k])
                    lo = dn(lo + a)
                    hi = up(hi + b)
                a, b = imul(h2l, h2h, lo, hi)
                ql[i] = a
                qh[i] = b
            # h H(E) [e]
            if not run_tape(codes, cls, chs, lens, vends, 3, False, b1, b2, rl, rh, fl):
                code = UNDEFINED
                break
            rmax = 0.0
            for i in range(n):
                lo = 0.0
                hi = 0.0
                for j in range(m):
                    r = outs[3, i * m + j]
                    a, b = imul(rl[r, 0], rh[r, 0], errl[j], errh[j])
                    lo = dn(lo + a)
                    hi = up(hi + b)
                a, b = imul(h, h, lo, hi)
                ql[i] = dn(ql[i] + a)
                qh[i] = up(qh[i] + b)
                rmax = max(rmax, (qh[i] - ql[i]) / scale[i])
            # A = I + h J~(hull(X, c)), then c + h f~(c)
            for i in range(n):
                bl2[0, i] = b1l[0, i]
                bh2[0, i] = b1h[0, i]
            if not run_tape(codes, cls, chs, lens, vends, 2, True, bl2, bh2, rl, rh, fl):
                code = UNDEFINED
                break
            for i in range(n):
                for k in range(n):
                    g = gouts[2, i, k]
                    a, b = imul(h, h, rl[g, 0], rh[g, 0])
                    one = 1.0 if i == k else 0.0
                    Al[i, k] = dn(one + a)
                    Ah[i, k] = up(one + b)
            for i in range(n):
                bl2[0, i] = c[i]
                bh2[0, i] = c[i]
            if not run_tape(codes, cls, chs, lens, vends, 2, False, bl2, bh2, rl, rh, fl):
                code = UNDEFINED
                break
            for i in range(n):
                r = outs[2, i]
                a, b = imul(h, h, rl[r, 0], rh[r, 0])
                ql[i] = dn(dn(ql[i] + c[i]) + a)
                qh[i] = up(up(qh[i] + c[i]) + b)
            kinds[s, 1] += 1
        else:
            # first order on the Lipschitz closed loop (sat' in [0, 1]):
            # x(t+h) in x0 + h f(x0) + (h^2/2) J(E) f(E)
            bl2 = np.empty((1, n))
            bh2 = np.empty((1, n))
            for i in range(n):
                bl2[0, i] = elo[i]
                bh2[0, i] = ehi[i]
            if not run_tape(codes, cls, chs, lens, vends, 0, True, bl2, bh2, rl, rh, fl):
                code = UNDEFINED
                break
            h2l, h2h = imul(h, h, h, h)
            h2l, h2h = 0.5 * h2l, 0.5 * h2h  # exact
            rmax = 0.0
            for i in range(n):
                lo = 0.0
                hi = 0.0
                for k in range(n):
                    g = gouts[0, i, k]
                    fk = outs[0, k]
                    a, b = imul(rl[g, 0], rh[g, 0], rl[fk, 0], rh[fk, 0])
                    lo = dn(lo + a)
                    hi = up(hi + b)
                a, b = imul(h2l, h2h, lo, hi)
                ql[i] = a
                qh[i] = b
                rmax = max(rmax, (b - a) / scale[i])
            if not run_tape(codes, cls, chs, lens, vends, 0, True, b1l, b1h, rl, rh, fl):
                code = UNDEFINED
                break
            for i in range(n):
                for k in range(n):
                    g = gouts[0, i, k]
                    a, b = imul(h, h, rl[g, 0], rh[g, 0])
                    one = 1.0 if i == k else 0.0
                    Al[i, k] = dn(one + a)
                    Ah[i, k] = up(one + b)
            for i in range(n):
                bl2[0, i] = c[i]
                bh2[0, i] = c[i]
            if not run_tape(codes, cls, chs, lens, vends, 0, False, bl2, bh2, rl, rh, fl):
                code = UNDEFINED
                break
            for i in range(n):
                r = outs[0, i]
                a, b = imul(h, h, rl[r, 0], rh[r, 0])
                ql[i] = dn(dn(ql[i] + c[i]) + a)
                qh[i] = up(up(qh[i] + c[i]) + b)
            kinds[s, 1] += 1
        bad = False
        for i in range(n):
            if not finite(ql[i], qh[i]):
                bad = True
            for k in range(n):
                if not finite(Al[i, k], Ah[i, k]):
                    bad = True
        if bad:
            code = UNDEFINED
            break
        # 3. A B (B a point matrix), the new frame: c' = mid(q), B' = Q of mid(A B)'s
        #    columns scaled by rad(r), largest first; r' = inv(B') (q - c') + (inv(B') A B) r
        for i in range(n):
            for k in range(n):
                lo = 0.0
                hi = 0.0
                for j in range(n):
                    a, b = imul(Al[i, j], Ah[i, j], Bs[j, k], Bs[j, k])
                    lo = dn(lo + a)
                    hi = up(hi + b)
                ABl[i, k] = lo
                ABh[i, k] = hi
        cn = np.empty(n)
        for i in range(n):
            cn[i] = 0.5 * ql[i] + 0.5 * qh[i]
        Ms = np.empty((n, n))
        norms = np.empty(n)
        for k in range(n):
            rad = max(0.5 * (rhi[k] - rlo[k]), 1e-300)
            sq = 0.0
            for i in range(n):
                Ms[i, k] = (0.5 * ABl[i, k] + 0.5 * ABh[i, k]) * rad
                sq += Ms[i, k] * Ms[i, k]
            norms[k] = sq
        order = np.argsort(-norms)
        Mp = np.empty((n, n))
        for k in range(n):
            for i in range(n):
                Mp[i, k] = Ms[i, order[k]]
        ok = True
        for i in range(n):
            for k in range(n):
                if not (Mp[i, k] == Mp[i, k]) or abs(Mp[i, k]) == INF:
                    ok = False
        Qn = np.eye(n)
        if ok:
            Qn, _ = np.linalg.qr(Mp)
        if not (ok and rigorous_inverse(Qn, Il, Ih)):
            Qn = np.eye(n)
            for i in range(n):
                for k in range(n):
                    Il[i, k] = 1.0 if i == k else 0.0
                    Ih[i, k] = Il[i, k]
        for i in range(n):
            vl[i] = dn(ql[i] - cn[i])
            vh[i] = up(qh[i] - cn[i])
        imatvec(Il, Ih, vl, vh, wl, wh)
        imatmat(Il, Ih, ABl, ABh, Ml, Mh)
        imatvec(Ml, Mh, rlo, rhi, vl, vh)
        for i in range(n):
            rlo[i] = dn(wl[i] + vl[i])
            rhi[i] = up(wh[i] + vh[i])
            c[i] = cn[i]
        for i in range(n):
            for k in range(n):
                Bs[i, k] = Qn[i, k]
        t = up(t + h)
        taken += 1
        form_hull_c(c, Bs, rlo, rhi, xlo, xhi)
        wide = 0.0
        for i in range(n):
            # x(t + h) also lies in E
            xlo[i] = max(xlo[i], elo[i])
            xhi[i] = min(xhi[i], ehi[i])
            if not finite(xlo[i], xhi[i]) or not xlo[i] <= xhi[i]:
                wide = INF
            else:
                wide = max(wide, (xhi[i] - xlo[i]) / scale[i])
        k = nsteps[s] + taken - 1
        if k < rec.shape[1]:
            rec[s, k, 0] = t
            for i in range(n):
                rec[s, k, 1 + i] = xlo[i]
                rec[s, k, 1 + n + i] = xhi[i]
                rec[s, k, 1 + 2 * n + i] = elo[i]
                rec[s, k, 1 + 3 * n + i] = ehi[i]
            rec[s, k, 1 + 4 * n] = h
            rec[s, k, 2 + 4 * n] = mode
        # step-size control on the remainder's width (relative to the scale), before any
        # return: a re-check that pauses here continues with the same step
        # (a first-order kink step's error is first order in h: no control)
        if rmax > 0.0 and (mode >= 0 or mode == -2):
            fac = 0.9 * (tol / rmax) ** (1.0 / p)
            fac = min(grow, max(0.5, fac))
        else:
            fac = grow
        if mode == -2 and zmax > 0.0:
            # the disturbance's bound, about h^2 while delta grows with E's reach h f(E)
            # (not below kink_h: a set that straddles widely has delta from its own width)
            fac = min(fac, max(0.5, 0.9 * (tol / zmax) ** 0.5))
        if mode == -2:  # a chord-Taylor step is never shorter than kink_h by the control
            fac = max(fac, kink_h / h)
        h = h * fac
        if in_target(tkind, tlo, thi, tm, tP, tlevel, c, Bs, rlo, rhi, xlo, xhi):
            code = REACHED
            break
        if not wide <= max_w:
            code = BLEWUP
            break
        if may_split[s] and wide > split_w and wide > split_g * w0:
            code = SPLIT
            break
    C[s] = c
    B[s] = Bs
    Rlo[s] = rlo
    Rhi[s] = rhi
    T[s] = t
    H[s] = max(h, hmin)
    nsteps[s] += taken
    status[s] = code


@numba.njit(parallel=True, nogil=True, error_model="numpy", cache=CACHE)
def flow_batch(codes, cls, chs, lens, vends, outs, gouts, p, Ulo, Uhi, affine, kb, rawgrad, straddle,
               ssplit, snormal, dlo, dhi, scale,
               tkind, tlo, thi, tm, tP, tlevel, horizon, hmax, kink_h, hmin, split_w, max_w,
               split_g, tol, grow, max_steps, C, B, Rlo, Rhi, T, H, budget, may_split, status, nsteps,
               kinds, rec, axis):
    """flow_one over every set, in parallel (numba threads)."""
    for s in numba.prange(C.shape[0]):
        flow_one(s, codes, cls, chs, lens, vends, outs, gouts, p, Ulo, Uhi, affine, kb, rawgrad, straddle,
                 ssplit, snormal, dlo, dhi, scale,
                 tkind, tlo, thi, tm, tP, tlevel, horizon, hmax, kink_h, hmin, split_w,
                 max_w, split_g, tol, grow, max_steps, C, B, Rlo, Rhi, T, H, budget, may_split,
                 status, nsteps, kinds, rec, axis)
