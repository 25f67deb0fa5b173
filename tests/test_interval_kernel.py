"""The compiled interval kernel (fpl_verify.interval_kernel) and its backend (``ivk``).

* Known ranges in closed form are contained (and hit where the bound is exact).
* Containment over random boxes: every grammar function and the shipped models'
  expressions (duffing, car, ducted fan dynamics with the inputs free in U; the learned
  car's and the shipped duffing policy's saturated closed loops; the shipped duffing
  certificate's obligations), and the interval gradients the mean-value form uses.
  1,130,000 boxes in all: at a random point of each box the float value must lie in the
  enclosure up to a 1e-6 relative slack (a float evaluation is not exact: this check only
  catches gross errors), and at 2,160 of them the value computed by mpmath at 50 digits
  must lie in the enclosure, with no slack (the rigorous sample).
* The backend: same verdicts as codac on the soundness corpus (no wrong certificate ever
  VERIFIED, every valid one VERIFIED) and no definite contradiction with codac on any
  obligation of the shipped proof.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import mpmath
import numpy as np
import pytest
import sympy as sp
from fpl_verify.solvers import Constraint, Query, get_backend
from fpl_verify.solvers.query import CANDIDATE, UNKNOWN, UNSAT

from fpl_verify.certificate import VERIFIED, load_certificate, policy_obligations
from fpl_verify.files import load_policy, load_problem
from fpl_verify.interval_kernel import NotInGrammar, build_tape, evaluate
from fpl_verify.verifier import check_certificate, solve_obligations

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_soundness as corpus  # noqa: E402

x, y = sp.symbols("x y")


def enclose1(expr, lo, hi, variables=(x,)):
    tape, _ = build_tape(variables, [expr])
    L, H, F = evaluate(tape, np.array([lo], float), np.array([hi], float))
    return L[0, 0], H[0, 0], F[0]


# --- known ranges -----------------------------------------------------------------------

@pytest.mark.parametrize("expr, lo, hi, want_lo, want_hi", [
    (sp.sin(x), 0.0, 4.0, math.sin(4.0), 1.0),
    (sp.sin(x), -4.0, 0.0, -1.0, -math.sin(4.0)),
    (sp.cos(x), -0.1, 0.1, math.cos(0.1), 1.0),
    (sp.cos(x), 3.0, 3.3, -1.0, max(math.cos(3.0), math.cos(3.3))),
    (sp.sin(x), 1.0, 1.5, math.sin(1.0), math.sin(1.5)),  # no extremum inside
    (x**2, -1.0, 2.0, 0.0, 4.0),
    (x**2, -3.0, -2.0, 4.0, 9.0),
    (x**3, -2.0, 1.0, -8.0, 1.0),
    (x**4 - x**2, 0.0, 0.0, 0.0, 0.0),
    (sp.Abs(x), -3.0, 2.0, 0.0, 3.0),
    (sp.exp(x), 0.0, 1.0, 1.0, math.e),
    (sp.log(x), 1.0, math.e, 0.0, 1.0),
    (sp.sqrt(x), 4.0, 9.0, 2.0, 3.0),
    (sp.sqrt(x), -1.0, 4.0, 0.0, 2.0),  # undefined points dropped (documented)
    (sp.tanh(x), -50.0, 50.0, -1.0, 1.0),
    (sp.tan(x), -1.0, 1.0, -math.tan(1.0), math.tan(1.0)),
    (sp.Min(x, 1) + sp.Max(x, 2), 0.0, 3.0, 2.0, 4.0),
])
def test_known_range(expr, lo, hi, want_lo, want_hi):
    L, H, _ = enclose1(expr, lo, hi)
    assert L <= want_lo and H >= want_hi
    # tight: within a few ulps of the exact bound
    assert want_lo - L <= 1e-12 * (1 + abs(want_lo))
    assert H - want_hi <= 1e-12 * (1 + abs(want_hi))


def test_decimal_constants_enclosed_exactly():
    """1/10 is not a double: its enclosure holds the exact rational, not just 0.1."""
    from fractions import Fraction

    for e, exact in ((x * sp.Rational(1, 10), Fraction(1, 10)),
                     (x / 3, Fraction(1, 3)), (x * sp.pi, None)):
        L, H, _ = enclose1(e, 1.0, 1.0)
        if exact is None:
            assert L <= math.pi <= H and L < H
        else:
            assert Fraction(L) <= exact <= Fraction(H)


@pytest.mark.parametrize("expr, lo, hi", [
    (1 / x, -1.0, 1.0),  # division by an interval holding 0: the whole line
    (1 / x, 0.0, 1.0),
    (1 / x, 0.0, 0.0),
    (sp.tan(x), 1.0, 2.0),  # a pole inside
    (sp.tan(x), 1e7, 1e7 + 1.0),  # beyond the range-reduction bound
    (x / (x - 1), 0.0, 2.0),
])
def test_whole_line(expr, lo, hi):
    L, H, F = enclose1(expr, lo, hi)
    assert L == -math.inf and H == math.inf
    assert F & 2  # marked: no mean-value form over this box


def test_trig_beyond_bound_and_wide_boxes():
    assert enclose1(sp.sin(x), 2e6, 2e6 + 0.1)[:2] == (-1.0, 1.0)
    assert enclose1(sp.cos(x), -3.0, 4.0)[:2] == (-1.0, 1.0)
    # pi/2 + 2 pi k inside a narrow box at k = 1000: the max is exactly 1
    c = math.pi / 2 + 2000 * math.pi
    assert enclose1(sp.sin(x), c - 1e-9, c + 1e-9)[1] == 1.0


def test_overflow_gives_infinite_bounds_never_nan():
    L, H, _ = enclose1(sp.exp(x), 700.0, 800.0)
    assert L > 0 and H == math.inf
    L, H, _ = enclose1(x**3 * 1e300, 1e10, 1e11)
    assert not (math.isnan(L) or math.isnan(H)) and H == math.inf
    L, H, _ = enclose1(sp.exp(x) - sp.exp(2 * x), 800.0, 801.0)  # inf - inf
    assert not (math.isnan(L) or math.isnan(H)) and L == -math.inf


def test_undefined_everywhere_flags_the_box():
    assert enclose1(sp.sqrt(x), -3.0, -2.0)[2] & 1
    assert enclose1(sp.log(x), -3.0, 0.0)[2] & 1
    assert not enclose1(sp.log(x), 0.5, 1.0)[2]


def test_constants_beyond_double_range_refused():
    big = sp.Integer(10) ** 400
    with pytest.raises(NotInGrammar):
        build_tape([x], [x - big])
    q = Query((x,), (0.0,), (1.0,), (Constraint(x - big, "<="),))
    assert get_backend("ivk").accepts(q)


def test_no_user_name_reaches_the_tape():
    """The tape is numbers only: a symbol named like code changes nothing."""
    evil = sp.Symbol("__import__('os').system('false')")
    tape, g = build_tape([evil], [sp.sin(evil) + 1])
    assert tape.code.dtype.kind == "i" and tape.const_lo.dtype.kind == "f"
    L, H, _ = evaluate(tape, np.array([[0.0]]), np.array([[0.0]]))
    assert L[0, 0] <= 1 <= H[0, 0]


# --- containment over random boxes --------------------------------------------------------

def _boxes(rng, lo, hi, count):
    """Random boxes inside [lo, hi]: widths from the whole range down to 1e-9 of it, and
    every fourth box a point (width 0: there only the outward rounding separates the
    enclosure from a wrong one)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = lo.size
    w = (hi - lo) * 10.0 ** rng.uniform(-9, 0, (count, n))
    w[::4] = 0.0
    a = lo + (hi - lo - w) * rng.random((count, n))
    return a, a + w


def _mp_value(fn, point):
    try:
        v = fn(*[mpmath.mpf(float(p)) for p in point])
    except (ZeroDivisionError, ValueError, OverflowError):
        return None
    if isinstance(v, mpmath.mpc):
        if abs(v.imag) > 0:
            return None  # undefined (sqrt, log of a negative number): not required
        v = v.real
    return v


def _exact(e):
    """Floats as the exact binary values they are (mpmath would read 17-digit decimals)."""
    return e.xreplace({f: sp.Rational(f) for f in e.atoms(sp.Float)})


def check_containment(variables, exprs, lo, hi, count, mp_count, seed, gradients=False):
    """Enclosures of ``exprs`` (or, with ``gradients``, of their partial derivatives as the
    tape computes them for the mean-value form) over random boxes contain the values at
    random points of the boxes."""
    rng = np.random.default_rng(seed)
    blo, bhi = _boxes(rng, lo, hi, count)
    tape, gout = build_tape(variables, exprs)
    if gradients:
        keep = [j for j in range(len(exprs)) if gout[j, 0] >= 0]
        exprs = [sp.diff(exprs[j], v) for j in keep for v in variables]
        L, H, F = evaluate(tape, blo, bhi, registers=gout[keep].reshape(-1))
    else:
        L, H, F = evaluate(tape, blo, bhi)
    assert not (np.isnan(L).any() or np.isnan(H).any())
    assert (L <= H).all()
    pts = blo + (bhi - blo) * rng.random(blo.shape)
    pts = np.minimum(np.maximum(pts, blo), bhi)
    defined = (F & 1) == 0
    for j, e in enumerate(exprs):
        f = sp.lambdify(variables, e, "numpy")
        with np.errstate(all="ignore"):
            v = np.broadcast_to(np.asarray(f(*pts.T), float), (count,))
        ok = np.isfinite(v) & defined
        slack = 1e-6 * (1 + np.abs(v[ok]))
        bad = np.flatnonzero(ok)[(v[ok] < L[ok, j] - slack) | (v[ok] > H[ok, j] + slack)]
        assert bad.size == 0, (e, blo[bad[0]], bhi[bad[0]], v[bad[0]], L[bad[0], j],
                               H[bad[0], j])
    # the rigorous sample: mpmath at 50 digits, no slack
    with mpmath.workdps(50):
        fns = [sp.lambdify(variables, _exact(e), "mpmath") for e in exprs]
        for b in range(min(mp_count, count)):
            if not defined[b]:
                continue
            for j, fn in enumerate(fns):
                v = _mp_value(fn, pts[b])
                if v is None:
                    continue
                assert mpmath.mpf(L[b, j]) <= v <= mpmath.mpf(H[b, j]), \
                    (exprs[j], blo[b], bhi[b], pts[b], v, L[b, j], H[b, j])


FUNCTIONS = [
    (sp.sin(x), -20, 20), (sp.cos(x), -20, 20), (sp.tan(x), -5, 5), (sp.exp(x), -30, 30),
    (sp.log(x), 1e-6, 1e3), (sp.log(x), -1, 2), (sp.sqrt(x), 0, 1e4), (sp.sqrt(x), -1, 1),
    (sp.tanh(x), -20, 20), (sp.Abs(x), -3, 3), (x**2, -3, 3), (x**3, -3, 3),
    (x**-2, -3, 3), (1 / x, -3, 3), (x ** sp.Rational(3, 2), 0, 10), (x ** 7, -2, 2),
    (sp.sin(1000 * x), -1, 1),
]


@pytest.mark.parametrize("expr, lo, hi", FUNCTIONS, ids=[f"{e}[{a},{b}]" for e, a, b in FUNCTIONS])
def test_containment_function(expr, lo, hi):
    check_containment((x,), [expr], [lo], [hi], 40_000, 80, seed=hash(str(expr)) % 2**32)


TWO = [sp.Min(x, y), sp.Max(x, 2 * y), x * y, x / y, sp.sin(x) * sp.cos(y) + sp.exp(-x**2),
       sp.Min(sp.Max(x - y, -1), 1) * x**2, sp.sqrt(x**2 + y**2) - sp.Abs(x)]


def test_containment_two_variables():
    check_containment((x, y), TWO, [-3, -3], [3, 3], 60_000, 100, seed=11)


SMOOTH = [sp.sin(x) * sp.cos(y) + sp.exp(-x**2), x**3 * y - y / (x**2 + 1),
          sp.tanh(x * y) + sp.log(x**2 + 1) + sp.sqrt(y**2 + 2), sp.tan(x / 4) * y**2]


def test_containment_gradients():
    """The interval gradient of the mean-value form (the tape differentiated) contains the
    exact derivative (a box where it is not defined never uses the form)."""
    check_containment((x, y), SMOOTH, [-3, -3], [3, 3], 40_000, 100, seed=5, gradients=True)


def _models():
    out = []
    for name in ("duffing", "car", "ducted_fan"):
        p = load_problem(ROOT / "examples" / f"{name}.json")
        variables = (*p.states, *p.inputs)
        lo = (*p.domain.lo, *p.input_box.lo)
        hi = (*p.domain.hi, *p.input_box.hi)
        out.append((f"{name} dynamics", variables, list(p.f), lo, hi))
    for name, path in (("car learned", ROOT / "examples" / "car.learned.policy.json"),
                       ("duffing shipped", ROOT / "proofs" / "duffing.policy.json")):
        pol = load_policy(path)
        p = pol.problem
        out.append((f"{name} closed loop", tuple(p.states), list(pol.closed_loop()),
                    p.domain.lo, p.domain.hi))
    return out


@pytest.mark.parametrize("name, variables, exprs, lo, hi", _models(),
                         ids=[m[0] for m in _models()])
def test_containment_models(name, variables, exprs, lo, hi):
    check_containment(variables, exprs, lo, hi, 40_000, 60, seed=len(name))


def test_containment_shipped_obligations():
    """The shipped proof's obligations (V, V' with saturation, shell queries)."""
    cert = load_certificate(ROOT / "proofs" / "duffing_pd.cert.json")
    pol = load_policy(ROOT / "proofs" / "duffing_pd.policy.json")
    for k, ob in enumerate(o for o in policy_obligations(cert, pol) if o.query is not None):
        for q in (ob.query, ob.shell_query):
            if q is None:
                continue
            check_containment(q.variables, [c.expr for c in q.constraints], q.lower, q.upper,
                              10_000, 20, seed=k)


# --- mean-value form ----------------------------------------------------------------------

def test_centred_form_tighter_on_small_boxes():
    """The backend intersects the natural and mean-value forms: (x + 1)^2 - x^2 - 2x - 1
    is 0, its natural form over a box of width w about [-4w, 4w], its mean-value form
    about [-4w^2, 4w^2]; so at delta 1e-2 only the latter refutes ... >= 1e-3."""
    e = (x + 1)**2 - x**2 - 2 * x - 1 - sp.Rational(1, 1000)
    q = Query((x,), (0.0,), (1.0,), (Constraint(e, ">="),))
    assert get_backend("ivk").solve(q, delta=1e-2).status == UNSAT
    natural = get_backend("ivk", centred=False).solve(q, delta=1e-2)
    assert natural.status == CANDIDATE  # the natural form alone cannot refute it


# --- the backend ------------------------------------------------------------------------

def _q(exprs, rels, lo, hi, variables=(x, y)):
    return Query(variables, lo, hi, tuple(Constraint(e, r) for e, r in zip(exprs, rels)))


@pytest.mark.parametrize("query, expect", [
    (_q([x**2 + y**2 - 1], ["<="], (-2, -2), (2, 2)), CANDIDATE),
    (_q([x**2 + y**2 + 1], ["<="], (-2, -2), (2, 2)), UNSAT),
    (_q([x**2 + y**2 - 1, x - 0.8, y - 0.8], ["<=", ">=", ">="], (-2, -2), (2, 2)), UNSAT),
    (_q([x**2 + y**2 - 1, x - 0.7, y - 0.7], ["<=", ">=", ">="], (-2, -2), (2, 2)), CANDIDATE),
    (_q([sp.sin(x) - 1], ["=="], (0, 0), (3, 1)), CANDIDATE),  # at pi/2
    (_q([sp.sin(x) - 1.0001], [">="], (-10, 0), (10, 1)), UNSAT),
    (_q([1 / x - 1e6], [">="], (-1, 0), (1, 1)), CANDIDATE),  # near 0: the pole
    (_q([sp.sqrt(x) + 1], ["<="], (-5, 0), (5, 1)), UNSAT),
    (_q([sp.log(x)], ["<="], (-5, 0), (-1, 1)), UNSAT),  # undefined everywhere
    (_q([x - y], ["<"], (0, 0), (1, 1)), CANDIDATE),
    (_q([x - y], [">"], (0, 1.5), (1, 2)), UNSAT),
    (_q([sp.Min(x, y) - sp.Max(x, y) - 0.01], [">"], (-1, -1), (1, 1)), UNSAT),
    (_q([sp.Abs(x) + sp.Abs(y) - sp.Rational(1, 10)], ["<"], (-1, -1), (1, 1)), CANDIDATE),
])
def test_backend_answers(query, expect):
    a = get_backend("ivk").solve(query, delta=1e-3, timeout=20)
    assert a.status == expect, a
    if a.status == CANDIDATE:
        assert all(lo <= p <= hi for p, (lo, hi) in zip(a.point, a.box))
        assert all(hi - lo <= 1e-3 for lo, hi in a.box)


# 0 >= 1e-9 in disguise: unsat, but only boxes about 1e-5 wide refute it (4e10 of them)
HARD = _q([(x + 1)**2 - x**2 - 2 * x + (y + 1)**2 - y**2 - 2 * y - 2 - sp.Rational(1, 10**9)],
          [">="], (-1, -1), (1, 1))


def test_backend_timeout_is_unknown():
    a = get_backend("ivk").solve(HARD, delta=1e-7, timeout=0.5)
    assert a.status == UNKNOWN and "timeout" in a.reason


def test_backend_stack_cap_is_unknown(monkeypatch):
    from fpl_verify.solvers import interval_backend

    monkeypatch.setattr(interval_backend, "MAX_STACK", 1 << 8)
    a = get_backend("ivk", threads=1).solve(HARD, delta=1e-7, timeout=10)
    assert a.status == UNKNOWN and "stack" in a.reason


def test_backend_restores_rounding_mode():
    from fpl_verify.solvers.rounding import get_mode, set_mode, upward_mode

    up = upward_mode()
    if up is None or get_mode() is None:
        pytest.skip("rounding mode not reachable here")
    before = get_mode()
    set_mode(up)
    try:
        q = _q([x * 3 - 1], ["=="], (0, 0), (1, 1))
        a = get_backend("ivk").solve(q, delta=1e-6)
        assert a.status == CANDIDATE
        assert get_mode() == up
    finally:
        set_mode(before)


# --- agreement with codac on the soundness corpus ------------------------------------------

@pytest.mark.parametrize("name, cert, policy, defect", corpus.WRONG, ids=corpus._ids(corpus.WRONG))
def test_wrong_certificate_never_verified_by_ivk(name, cert, policy, defect):
    r = check_certificate(cert, policy, backend="ivk", timeout=10)
    assert r.verdict != VERIFIED, f"SOUNDNESS BUG: {name} VERIFIED by ivk"
    assert any(x.status == CANDIDATE and (x.real or x.kind == "time") for x in r.results
               if x.kind == defect), \
        (name, [(x.name, x.status) for x in r.results])


@pytest.mark.parametrize("name, cert, policy", corpus.RIGHT, ids=corpus._ids(corpus.RIGHT))
def test_valid_certificate_verified_by_ivk(name, cert, policy):
    r = check_certificate(cert, policy, backend="ivk", timeout=20)
    assert r.verdict == VERIFIED, [x.describe() for x in r.failures()]


@pytest.mark.parametrize("name, cert, policy, expected", corpus.HAND, ids=corpus._ids(corpus.HAND))
def test_short_number_certificates_ivk(name, cert, policy, expected):
    r = check_certificate(cert, policy, backend="ivk", timeout=20)
    if expected == VERIFIED:
        assert r.verdict == VERIFIED, [x.describe() for x in r.failures()]
    else:
        assert r.verdict != VERIFIED
        assert any(x.status == CANDIDATE and x.real for x in r.results if x.kind == expected)


def test_same_answers_as_codac_on_the_shipped_proof():
    cert = load_certificate(ROOT / "proofs" / "duffing_pd.cert.json")
    pol = load_policy(ROOT / "proofs" / "duffing_pd.policy.json")
    obls = policy_obligations(cert, pol)
    for shell in (True, False):
        a = solve_obligations(obls, "ivk", timeout=30, shell=shell)
        b = solve_obligations(obls, "codac", timeout=30, shell=shell)
        assert not corpus._agree(a, b)
        assert [r.status for r in a] == [r.status for r in b]
