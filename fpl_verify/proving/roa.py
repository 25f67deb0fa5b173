"""A certified region of attraction Omega = {V <= c} around the closed loop's equilibrium.

DESIGN.md section 3b, step (1): flowpipes from a large I need not run into a small G;
they may stop in a set Omega from which every trace is already proven to reach G
within a known time and never to leave X. Omega is the sublevel set ``{V <= c}`` of a
quadratic ``V = (x - x_c)' P (x - x_c)`` about the equilibrium x_c (inside G), proven by
the obligations of :mod:`fpl_verify.certificate` with ``c_out = c`` and without the
start obligation (I need not lie in Omega):

* defined:  V, grad V and the closed loop are defined on B;
* wall:     B (Omega's bounding box, slightly enlarged) lies inside X, and no x on a
  face of B has V <= c;
* goal:     ``{V <= c_in}`` (inside B) lies inside G;
* decrease: no x in B with ``c_in <= V <= c`` has ``V' > -eps - rate (V - c_in)``,
  split by saturation piece.

Then every trace from a point of Omega stays in Omega (inside B, inside X) and enters
``{V <= c_in}``, inside G, within Omega's reach time
(:func:`fpl_verify.certificate.reach_time_bound`, exact rationals).

V's shape comes from the verifier's candidates (imported, not copied): the Lyapunov
equation of the linearisation (:func:`~fpl_verify.verifier.lyapunov_candidates`) and
the counterexample-guided SDP over sampled tubes (:func:`~fpl_verify.verifier.sdp_quadratic`)
from boxes about x_c smaller than I (I itself has no single quadratic V on the car).
The level c: sampling brackets it (the least V at which a sampled V' stops being
negative, and Omega's box inside X), then bisection on the prover (``ivk`` by default:
the compiled interval backend) between the inner level and that bracket.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from ..basis import Policy
from ..certificate import (
    DEFINED,
    NOT_VERIFIED,
    UNKNOWN_VERDICT,
    VERIFIED,
    Certificate,
    Obligation,
    policy_obligations,
    reach_time_bound,
    upward_float,
    verdict_of,
)
from ..problem import Box
from ..verifier import (
    BOX_MARGIN,
    GOAL_SHRINK,
    MARGIN_FRACTIONS,
    check_certificate,
    closed_loop_equilibrium,
    closed_loop_jacobian,
    closed_loop_rhs,
    fastest_margin,
    is_equilibrium,
    lyapunov_candidates,
    outward_box,
    round_sig,
    sample_annulus_quadratic,
    sdp_quadratic,
    simulate_tube,
    tidy_matrix,
    tidy_vector,
)

ROA_BACKEND = "ivk"  # fast; codac is the reference
ROA_KINDS = ("defined", "wall", "goal", "decrease")  # no start (I need not lie in Omega)
SAMPLE_SHRINK = 0.9  # c: at most this fraction of the least sampled V where V' >= 0
MIN_RATIO = 1.5  # c >= this multiple of c_in (a thinner annulus proves nothing useful)
SDP_SCALES = (0.5, 0.25, 0.1)  # the SDP's boxes about x_c: these fractions of I's widths
TIME_SHARE = 0.5  # Omega's reach time at most this fraction of T (the rest: the flowpipes)


# --- the obligations ------------------------------------------------------------------------


def roa_obligations(cert: Certificate, policy: Policy) -> list[Obligation]:
    """The obligations that make ``{V <= c_out}`` a region of attraction of G inside X:
    those of :func:`fpl_verify.certificate.policy_obligations` without start (and the
    definedness of the start query's terms) and without the time bound against T (the
    composite proof adds Omega's reach time to the flowpipes' and compares the sum)."""
    out = []
    for ob in policy_obligations(cert, policy):
        if ob.kind not in ROA_KINDS:
            continue
        if ob.kind == DEFINED and ob.name.startswith("defined on start"):
            continue
        out.append(ob)
    return out


def check_roa(cert: Certificate, policy: Policy, *, backend: str = ROA_BACKEND,
              delta: float = 1e-3, timeout: float = 120.0, workers: int | None = None,
              split: int | None = None, progress: Callable[[str], None] | None = None
              ) -> Certificate:
    """Prove (or refute) every region-of-attraction obligation of ``cert``."""
    return check_certificate(cert, policy, backend=backend, delta=delta, timeout=timeout,
                             workers=workers, split=split, progress=progress,
                             obligations=roa_obligations(cert, policy))


def roa_verdict(cert: Certificate, policy: Policy) -> str:
    """VERIFIED when the certificate's answers are exactly the obligations its numbers
    give (names in order) and every one is unsat; else NOT VERIFIED or UNKNOWN."""
    want = [o.name for o in roa_obligations(cert, policy)]
    if [r.name for r in cert.results] != want:
        return UNKNOWN_VERDICT
    return verdict_of(cert.results)


def omega_reach_time(cert: Certificate) -> Fraction:
    """The exact rational upper bound on the time from Omega to {V <= c_in} (inside G)."""
    return reach_time_bound(cert)[1]


# --- levels, box and margin for one c -------------------------------------------------------


def inner_level(policy: Policy, P: np.ndarray, center: np.ndarray) -> float | str:
    """c_in: a fraction of the largest level set of V inside G (a short number), or why
    there is none."""
    G = policy.problem.goal_set
    room = np.minimum(G.upper - center, center - G.lower)
    if np.any(room <= 0):
        return "the center of V (the closed loop's equilibrium) is not inside G"
    Pinv = np.linalg.inv(P)
    return round_sig(GOAL_SHRINK * float(np.min(room**2 / np.diag(Pinv))), 4, "down")


def domain_level(policy: Policy, P: np.ndarray, center: np.ndarray) -> float:
    """The largest c whose enlarged bounding box of {V <= c} lies inside X."""
    X = policy.problem.domain
    d = np.sqrt(np.diag(np.linalg.inv(P)))
    room = np.minimum(X.upper - center, center - X.lower)
    return float(np.min((room / (BOX_MARGIN * d)) ** 2))


def omega_box(policy: Policy, P: np.ndarray, center: np.ndarray, c: float) -> Box | str:
    """B: the bounding box of {V <= c}, enlarged by BOX_MARGIN, on a dyadic grid; or why
    it leaves X."""
    problem = policy.problem
    X = problem.domain
    half = BOX_MARGIN * np.sqrt(c * np.diag(np.linalg.inv(P)))
    lo, hi = center - half, center + half
    bad = np.flatnonzero((lo < X.lower) | (hi > X.upper))
    if bad.size:
        i = int(bad[0])
        return (f"{{V <= {c:.4g}}} leaves the domain X in {problem.states[i].name} (it "
                f"spans [{lo[i]:.4g}, {hi[i]:.4g}], X is [{X.lo[i]:.4g}, {X.hi[i]:.4g}])")
    return outward_box(lo, hi, X)


def _annulus(policy: Policy, P, center, c_in, c, rng, count):
    Z = sample_annulus_quadratic(P, center, c_in, c, rng, count)
    D = Z - center
    V = np.einsum("bi,ij,bj->b", D, P, D)
    Vdot = 2 * np.einsum("bi,ij,bj->b", D, P, closed_loop_rhs(policy)(Z))
    return Z, V, Vdot


def sampled_level(policy: Policy, P: np.ndarray, center: np.ndarray, c_in: float,
                  c_max: float, rng: np.random.Generator, count: int = 20000) -> float:
    """The bracket from sampling: SAMPLE_SHRINK times the least V on the annulus
    ``c_in <= V <= c_max`` where a sampled V' is not negative (c_max if none is),
    rounded down to a short number."""
    _, V, Vdot = _annulus(policy, P, center, c_in, c_max, rng, count)
    bad = V[~(Vdot < 0)]
    top = min(c_max, SAMPLE_SHRINK * float(bad.min())) if len(bad) else c_max
    return round_sig(top, 4, "down")


def roa_certificate(policy: Policy, P: np.ndarray, center: np.ndarray, c: float, *,
                    rng: np.random.Generator, samples: int = 20000, origin: str = "",
                    proportional: bool = True, max_time: float | None = None
                    ) -> Certificate | str:
    """The certificate of Omega = {V <= c} (B its box, c_in inside G, eps and rate from
    the annulus samples: the smallest time bound they allow, half of each sampled decrease
    in reserve, less when that bound exceeds ``max_time``), or why sampling already
    refutes it."""
    c_in = inner_level(policy, P, center)
    if isinstance(c_in, str):
        return c_in
    if not c > c_in:
        return f"the level {c:.4g} is not above the inner level c_in = {c_in:.4g}"
    B = omega_box(policy, P, center, c)
    if isinstance(B, str):
        return B
    Z, V, Vdot = _annulus(policy, P, center, c_in, c, rng, samples)
    if not np.all(Vdot < 0):
        k = int(np.argmax(Vdot))
        return f"V' = {Vdot[k]:.4g} >= 0 at a sampled point with V = {V[k]:.4g}"
    for fraction in MARGIN_FRACTIONS:
        eps, rate = fastest_margin(Vdot, V, c_in, c, proportional, fraction)
        if not eps > 0:
            return "the sampled decrease leaves no positive margin eps"
        cert = Certificate.quadratic(policy.problem.states, P, center, B, c_in, c, eps,
                                     origin, rate)
        t = upward_float(omega_reach_time(cert))
        if max_time is None or t <= max_time:
            return cert
    return f"Omega's reach time {t:.4g} s exceeds {max_time:.4g} s"


# --- the search -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Shape:
    """A candidate V = (x - center)' P (x - center) (short numbers) and its bracket."""

    origin: str
    P: np.ndarray
    center: np.ndarray
    c_in: float
    c_sampled: float  # the bracket's top from sampling

    def volume(self, c: float) -> float:
        """The volume of {V <= c} (without the unit ball's constant)."""
        n = len(self.center)
        return float(math.sqrt(c**n / np.linalg.det(self.P)))


@dataclass(frozen=True, eq=False)
class RegionOfAttraction:
    """The result: VERIFIED with the proven certificate of Omega, or why none was proven.
    ``trials``: (origin, c, verdict) of every level sent to the prover."""

    verdict: str
    certificate: Certificate | None
    reason: str = ""
    trials: tuple[tuple[str, float, str], ...] = ()
    seconds: float = 0.0

    @property
    def verified(self) -> bool:
        return self.verdict == VERIFIED

    @property
    def level(self) -> float | None:
        return None if self.certificate is None else self.certificate.c_out

    @property
    def reach_time(self) -> float | None:
        """A double at or above Omega's exact reach-time bound."""
        return None if self.certificate is None else \
            upward_float(omega_reach_time(self.certificate))

    def contains(self, X: np.ndarray) -> np.ndarray:
        return contains(self.certificate, X)

    def volume_fraction(self, I: Box) -> float:
        """vol(Omega) / vol(I) (exact for the ellipsoid, not intersected with I)."""
        return omega_volume_fraction(self.certificate, I)

    def summary(self) -> str:
        if not self.verified:
            return f"{self.verdict}: {self.reason}"
        c = self.certificate
        return (f"Omega = {{V <= {c.c_out:.4g}}} ({c.origin}) VERIFIED by {c.backend}: "
                f"c_in {c.c_in:.4g}, eps {c.eps:.3g}, rate {c.rate:.3g}, reach time "
                f"{self.reach_time:.4g} s, {len(c.results)} obligations in {c.seconds:.1f}s")


def contains(cert: Certificate, X: np.ndarray) -> np.ndarray:
    """Floating-point membership in {V <= c_out} (for sampling and reports, not proofs)."""
    X = np.atleast_2d(np.asarray(X, float))
    D = X - np.asarray(cert.center, float)
    return np.einsum("bi,ij,bj->b", D, cert.P, D) <= cert.c_out


def omega_volume_fraction(cert: Certificate, I: Box) -> float:
    n = len(cert.center)
    unit = math.pi ** (n / 2) / math.gamma(n / 2 + 1)
    vol = unit * math.sqrt(cert.c_out**n / np.linalg.det(cert.P))
    return float(vol / np.prod(I.width))


def candidate_shapes(policy: Policy, center: np.ndarray, A_cl: np.ndarray,
                     rng: np.random.Generator, samples: int = 20000,
                     scales: Sequence[float] = SDP_SCALES,
                     log: Callable[[str], None] = lambda s: None) -> list[Shape]:
    """Every candidate V (Lyapunov equations, then the SDP over tubes from boxes about
    x_c of ``scales`` times I's widths) with its sampled bracket, largest Omega first."""
    problem = policy.problem
    raw = list(lyapunov_candidates(policy, center, A_cl))
    I = problem.initial_set
    for s in scales:
        half = s * I.width / 2
        try:
            small = dataclasses.replace(problem, initial_set=Box(
                tuple(np.maximum(center - half, problem.domain.lower)),
                tuple(np.minimum(center + half, problem.domain.upper))))
        except Exception:  # noqa: BLE001 - a box the problem refuses: skip this scale
            continue
        sub = dataclasses.replace(policy, problem=small)
        tube = simulate_tube(sub, rng, traces=200)
        if tube.left is not None or not len(tube.points):
            continue
        pts = tube.points[rng.choice(len(tube.points), min(300, len(tube.points)),
                                     replace=False)]
        sol = sdp_quadratic(sub, center, A_cl, pts)
        if isinstance(sol, str):
            log(f"roa: sdp on {s:g} of I: {sol}")
            continue
        raw.append((f"sdp(box {s:g} of I, rate {sol[1]:.3g})", sol[0]))
    shapes = []
    c0 = tidy_vector(center)
    for origin, P in raw:
        P = tidy_matrix(P, 6)
        try:
            np.linalg.cholesky(P)
        except np.linalg.LinAlgError:
            continue
        c_in = inner_level(policy, P, c0)
        if isinstance(c_in, str):
            continue
        top = sampled_level(policy, P, c0, c_in, domain_level(policy, P, c0), rng, samples)
        if top > MIN_RATIO * c_in:
            shapes.append(Shape(origin, P, c0, c_in, top))
            log(f"roa: {origin}: c_in {c_in:.4g}, sampled level {top:.4g}")
    return sorted(shapes, key=lambda s: -s.volume(s.c_sampled))


def entry_times(shape: Shape, traces: np.ndarray, c: float, dt: float) -> np.ndarray:
    """When each simulated trace (steps, k, n) first has V <= c (inf if never)."""
    D = traces - shape.center
    inside = np.einsum("tbi,ij,tbj->tb", D, shape.P, D) <= c
    return np.where(inside.any(0), inside.argmax(0) * dt, np.inf)


def simulate_from_initial(policy: Policy, rng: np.random.Generator, count: int = 256,
                          dt: float = 0.01) -> np.ndarray:
    """RK4 traces from I's corners and random states over [0, T]: (steps + 1, k, n)."""
    problem = policy.problem
    I = problem.initial_set
    f = closed_loop_rhs(policy)
    Z = np.vstack([I.corners() if problem.n <= 8 else I.sample(rng, 256),
                   I.sample(rng, count)])
    out = [Z]
    for _ in range(int(math.ceil(problem.horizon / dt))):
        with np.errstate(over="ignore", invalid="ignore"):  # diverging traces: inf below
            k1 = f(Z)
            k2 = f(Z + dt / 2 * k1)
            k3 = f(Z + dt / 2 * k2)
            Z = Z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + f(Z + dt * k3))
        out.append(Z)
    return np.nan_to_num(np.array(out), nan=np.inf)


def timed_level(policy: Policy, shape: Shape, limit: float, rng: np.random.Generator,
                samples: int, proportional: bool, steps: int = 12) -> float | None:
    """The largest level (up to the sampled bracket) whose sampled certificate's reach
    time is at most ``limit``, by geometric bisection on samples alone; None if none."""
    def ok(c):
        cert = roa_certificate(policy, shape.P, shape.center, c, rng=rng, samples=samples,
                               proportional=proportional, max_time=limit)
        return not isinstance(cert, str)

    hi = shape.c_sampled
    if ok(hi):
        return hi
    lo = MIN_RATIO * shape.c_in
    if not ok(lo):
        return None
    for _ in range(steps):
        mid = round_sig(math.sqrt(lo * hi), 4, "down")
        if not lo < mid < hi:
            break
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def find_roa(policy: Policy, *, backend: str = ROA_BACKEND, delta: float = 1e-3,
             timeout: float = 120.0, seed: int = 0, samples: int = 20000, steps: int = 5,
             shapes: int = 2, max_time: float | None = None, proportional: bool = True,
             workers: int | None = None, scales: Sequence[float] = SDP_SCALES,
             log: Callable[[str], None] | None = None) -> RegionOfAttraction:
    """A proven Omega, as useful to flowpipes from I as the candidates allow.

    For every candidate shape: the sampled bracket (V' < 0 on the annulus samples, the box
    inside X), lowered until Omega's sampled reach time is at most ``max_time`` (default
    TIME_SHARE T). The shapes are ranked by the latest time at which simulated traces from
    I enter that Omega (earlier is better: the flowpipes stop sooner), and the best
    ``shapes`` go to the prover: ``steps`` calls bisecting c geometrically between
    MIN_RATIO c_in and the level. VERIFIED when some level's obligations are all unsat."""
    say = log or (lambda s: None)
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    problem = policy.problem
    limit = TIME_SHARE * float(problem.horizon) if max_time is None else float(max_time)

    def done(verdict, cert=None, reason="", trials=()):
        return RegionOfAttraction(verdict, cert, reason, tuple(trials), time.perf_counter() - t0)

    center = closed_loop_equilibrium(policy)
    if not is_equilibrium(policy, center):
        return done(UNKNOWN_VERDICT, reason="no closed-loop equilibrium found (|f| > 1e-9 at "
                    f"{_fmt(center)})")
    if not problem.goal_set.contains(center[None])[0]:
        return done(NOT_VERIFIED, reason=f"the closed loop's equilibrium {_fmt(center)} lies "
                    "outside G: no region of attraction of it reaches G")
    A_cl = closed_loop_jacobian(policy, center)
    if not np.all(np.isfinite(A_cl)) or np.max(np.linalg.eigvals(A_cl).real) >= 0:
        return done(UNKNOWN_VERDICT, reason=f"the closed loop's linearisation at "
                    f"{_fmt(center)} is not Hurwitz (or not finite): no quadratic V from it")
    found = candidate_shapes(policy, center, A_cl, rng, samples, scales, log=say)
    traces = simulate_from_initial(policy, rng)
    ranked = []
    for shape in found:
        top = timed_level(policy, shape, limit, rng, samples, proportional)
        if top is None:
            say(f"roa: {shape.origin}: no level with a reach time within {limit:.4g} s")
            continue
        late = float(entry_times(shape, traces, top, 0.01).max())
        say(f"roa: {shape.origin}: level {top:.4g} (c/c_in {top / shape.c_in:.3g}), the "
            f"simulated traces from I enter it by {late:.3g} s")
        ranked.append((late, -shape.volume(top), top, shape))
    ranked.sort(key=lambda r: r[:2])
    if not ranked:
        return done(UNKNOWN_VERDICT, reason="no candidate V decreases on sampled points "
                    f"above its inner level with a reach time within {limit:.4g} s")
    trials: list[tuple[str, float, str]] = []
    best = None
    reasons = []
    for _late, _, top, shape in ranked[:shapes]:
        cert, why = _bisect(policy, shape, top, rng, samples, steps, limit, proportional,
                            backend, delta, timeout, workers, trials, say)
        if cert is not None:
            score = (float(entry_times(shape, traces, cert.c_out, 0.01).max()),
                     -shape.volume(cert.c_out))
            if best is None or score < best[0]:
                best = (score, cert)
        if why:
            reasons.append(f"{shape.origin}: {why}")
    if best is None:
        return done(UNKNOWN_VERDICT, reason="; ".join(reasons) or "no level was proven",
                    trials=trials)
    return done(VERIFIED, best[1], trials=trials)


def _bisect(policy, shape: Shape, top: float, rng, samples, steps, limit, proportional,
            backend, delta, timeout, workers, trials, say) -> tuple[Certificate | None, str]:
    """The largest proven level of one shape at most ``top`` (geometric bisection), or
    None and why."""
    lo, hi = MIN_RATIO * shape.c_in, top
    c = hi
    best, why = None, ""
    for _ in range(steps):
        c = round_sig(c, 4, "down")
        cert = roa_certificate(policy, shape.P, shape.center, c, rng=rng, samples=samples,
                               origin=shape.origin, proportional=proportional,
                               max_time=limit)
        if isinstance(cert, str):
            verdict, why = "SCREENED OUT", cert
        else:
            checked = check_roa(cert, policy, backend=backend, delta=delta, timeout=timeout,
                                workers=workers)
            bad = [r for r in checked.results if r.status != "unsat"]
            if bad and all(r.status == "candidate" and r.real is False for r in bad):
                # delta-artefacts only: a finer search before giving the level up
                checked = check_roa(cert, policy, backend=backend, delta=delta / 8,
                                    timeout=timeout, workers=workers)
                bad = [r for r in checked.results if r.status != "unsat"]
            verdict = roa_verdict(checked, policy)
            if verdict == VERIFIED:
                best = checked
            else:
                why = bad[0].describe() if bad else verdict
        trials.append((shape.origin, float(c), verdict))
        say(f"roa: {shape.origin}: c = {c:.4g}: {verdict}" +
            (f" ({why})" if verdict != VERIFIED else ""))
        if verdict == VERIFIED:
            lo = c
            if c >= hi:
                break
        else:
            hi = c
        if hi / lo < 1.05:
            break
        c = math.sqrt(lo * hi)
    return best, ("" if best is not None else why)


def _fmt(x) -> str:
    return "[" + ", ".join(f"{v:.4g}" for v in np.asarray(x, float)) + "]"
