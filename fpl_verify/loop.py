"""The counterexample-guided loop (the paper's "Formal Learning Framework").

Iteration i (the paper's steps 1-4):

1. the learner proposes theta_i, the MVE centre of Theta_{i-1} (Theorem 2);
2. a verifier accepts pi_i or returns counterexample states (a real trace from
   the falsifier, or abstract points from the formal verifier);
3. witness generation walks the trace at the demonstrator's step and returns
   the first state x with pi_i(x) not in U_lambda(x) (eq. U-extraction);
4. the learner adds (x, U_lambda(x)): rows A Phi(x) theta <= b (Theorem 1).

Outcomes: SUCCESS (the verifier found nothing), FAIL (no K-ball of radius
delta fits in Theta_i: the basis cannot express a compatible policy), or
BUDGET (iterations, seconds, or counterexamples without a witness). The state
of the loop is checkpointed atomically after every iteration; ``resume``
continues from it with the same samples.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from .basis import Basis, Policy
from .errors import BadInput, DemonstratorFailure
from .files import provenance, read_json, sha256_json, write_json_atomic

SUCCESS, FAIL, BUDGET = "SUCCESS", "FAIL", "BUDGET"
BLOCK_ROWS = ("fallback", "always", "never", "adaptive")  # learn(block_rows=...)
SATURATION_ROWS = ("lazy", "all")  # learn(saturation_rows=...)
# learn's relaxation levels of a sample's rows on theta, loosest last (see learn)
RELAXATION = ("as demonstrated", "the joint decrease row where a sample has block rows",
              "every input relaxed at the bound its decrease rows prefer")
CHECKPOINT_FORMAT = "fpl-verify/checkpoint/1"


@dataclass(frozen=True)
class Sample:
    """One demonstration (x_j, U_j) with U_j = {u : A u <= b}."""

    x: tuple[float, ...]
    A: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    u_star: tuple[float, ...]
    value: float
    source: str  # "initial-trace", "witness", "abstract"
    # The paper's U_lambda(x) with the joint decrease row, (A, b), where A, b above hold
    # one decrease row per block (a subset of it): learn's relaxation level 1 uses it.
    joint: tuple[tuple[tuple[float, ...], ...], tuple[float, ...]] | None = None

    @classmethod
    def from_demonstration(cls, d, source: str, joint=None) -> Sample:
        def rows(A, b):
            return (tuple(tuple(map(float, row)) for row in np.atleast_2d(A)),
                    tuple(map(float, b)))

        A, b = rows(d.A, d.b)
        if joint is not None:
            joint = rows(*joint)
            if joint == (A, b):
                joint = None
        return cls(tuple(map(float, d.x)), A, b, tuple(map(float, d.u_star)),
                   float(d.value), source, joint)

    def contains(self, u: np.ndarray, tol: float = 1e-9) -> bool:
        return bool(np.all(np.array(self.A) @ np.asarray(u) <= np.array(self.b) + tol))


@dataclass(frozen=True)
class IterationStats:
    index: int
    samples: int
    rows: int
    # Chebyshev radius of Theta_{i-1} (0 if it is empty), or a lower bound >= delta when
    # the learner skipped its LP (Candidate.radius)
    radius: float
    log_volume: float | None  # log det of the MVE of Theta_{i-1}; None when there is no MVE
    seconds_learner: float
    seconds_verifier: float
    seconds_witness: float
    outcome: str  # "counterexample", "accepted", "no-candidate", "no-witness"
    note: str = ""


@dataclass(frozen=True)
class VerifierVerdict:
    """What a verifier says about a candidate: accepted, or states to look for a witness in.

    ``traces`` is a list of state sequences (each (T, n), in time order); a real
    counterexample trace from the falsifier, or single abstract points (1, n).
    """

    accepted: bool
    summary: str
    traces: tuple[np.ndarray, ...] = ()
    kind: str = "trace"  # "trace" or "abstract"
    seconds: float = 0.0
    detail: dict = field(default_factory=dict)


class Verifier(Protocol):
    name: str

    def __call__(self, policy: Policy, *, seed: int) -> VerifierVerdict: ...


class FalsifierVerifier:
    """The paper's falsifier (random + adversarial simulation) as the loop's verifier."""

    name = "falsifier"
    accepts_skip = True  # __call__ takes skip=: known failing x0 not to report again

    def __init__(self, samples: int = 10**6, searches: int = 8, iterations: int = 1000,
                 max_counterexamples: int = 1, progress: bool = False):
        self.samples, self.searches, self.iterations = samples, searches, iterations
        self.progress = progress
        self.max_counterexamples = max_counterexamples

    def __call__(self, policy: Policy, *, seed: int, skip=()) -> VerifierVerdict:
        from .falsifier import falsify

        t0 = time.perf_counter()
        r = falsify(policy, samples=self.samples, searches=self.searches,
                    iterations=self.iterations, seed=seed, progress=self.progress, skip=skip,
                    counterexamples=self.max_counterexamples)
        seconds = time.perf_counter() - t0
        if not r.found:
            return VerifierVerdict(True, r.summary(), seconds=seconds, detail=r.to_json())
        cx = r.counterexample
        return VerifierVerdict(False, r.summary(),
                               tuple(np.asarray(c.trace.states) for c in r.counterexamples),
                               "trace", seconds,
                               {"x0": [float(v) for v in cx.x0], "reason": cx.reason,
                                "source": cx.source, "step": r.step,
                                "x0s": [[float(v) for v in c.x0] for c in r.counterexamples]})


@dataclass(frozen=True)
class LoopResult:
    outcome: str  # SUCCESS, FAIL or BUDGET
    reason: str
    policy: Policy | None  # the last candidate (the accepted one on SUCCESS)
    samples: tuple[Sample, ...]
    iterations: tuple[IterationStats, ...]
    seconds: float
    seconds_initial: float = 0.0  # the demonstrations along the initial MPC trace

    def totals(self) -> dict[str, float]:
        keys = ("seconds_learner", "seconds_verifier", "seconds_witness")
        out = {k: float(sum(getattr(s, k) for s in self.iterations)) for k in keys}
        out["seconds_initial"] = self.seconds_initial
        return out


# --- compatibility constraints on theta (Theorem 1), saturation-aware ---------------


@dataclass(frozen=True, eq=False)
class SaturationRows:
    """Theorem 1's compatibility set of one sample on the raw policy value r, in max form.

    R = {r : sum_i c_ji(r_i) <= beta_j for every decrease row j, and the kept box rows},
    with c_ji(r_i) = max(a_ji r_i, a_ji bound_i) where input i is relaxed on the side
    row j prefers (a "piece" of row j), else a_ji r_i (see compatibility_rows for why
    r in R implies sat_U(r) in U_j). Each row j with p pieces is the intersection of 2^p
    linear rows, one per choice of term in each max (a ``mask``: True takes the bound).
    :meth:`all_rows` lists them all (up to 2^8 per row at 4 cars; ThetaRows hands the
    learner only those its MVE comes near); :meth:`violated` returns, for a given r, the
    one linear row per decrease row that r violates, if any: the row of the terms
    attained, so it is violated exactly when R's row j is (:meth:`contains`).
    """

    D: np.ndarray  # (k, m) decrease rows
    beta: np.ndarray  # (k,)
    side: np.ndarray  # (m,) +1: relaxed at hi (upper row dropped), -1 at lo, 0 not relaxed
    bound: np.ndarray  # (m,) hi where side > 0, lo elsewhere
    box_A: np.ndarray  # the box rows kept: (q, m)
    box_b: np.ndarray  # (q,)

    def __post_init__(self):
        for name in ("D", "beta", "side", "bound", "box_A", "box_b"):
            v = np.array(getattr(self, name))
            v.setflags(write=False)
            object.__setattr__(self, name, v)

    @property
    def k(self) -> int:
        return len(self.D)

    def pieces(self, j: int) -> np.ndarray:
        """The relaxed inputs row j prefers (its max terms)."""
        return np.flatnonzero(self.side * self.D[j] < 0)

    def row(self, j: int, mask) -> tuple[np.ndarray, float]:
        """The linear row of decrease row j that takes the bound term where mask is True."""
        a = self.D[j]
        row, rhs = a.copy(), float(self.beta[j])
        for i, use_bound in zip(self.pieces(j), mask):
            if use_bound:  # the saturated piece a_ji * bound_i
                row[i] = 0.0
                rhs -= a[i] * self.bound[i]
        return row, rhs

    def masks(self) -> list[tuple[int, tuple[bool, ...]]]:
        """(j, mask) of every linear decrease row, in the order of :meth:`all_rows`."""
        return [(j, mask) for j in range(self.k)
                for mask in itertools.product((False, True), repeat=len(self.pieces(j)))]

    def all_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Every linear decrease row (in the order of :meth:`masks`), then the box rows."""
        rows = [self.row(j, mask) for j, mask in self.masks()]
        return np.vstack([np.array([r for r, _ in rows]).reshape(-1, self.D.shape[1]),
                          self.box_A]), np.concatenate([[h for _, h in rows], self.box_b])

    def active_mask(self, j: int, r: np.ndarray) -> tuple[bool, ...]:
        """The mask of row j's max terms attained at r (ties: the raw term)."""
        a, P = self.D[j], self.pieces(j)
        return tuple(bool(a[i] * self.bound[i] > a[i] * r[i]) for i in P)

    def start_masks(self) -> list[tuple[int, tuple[bool, ...]]]:
        """One linear row per decrease row: its raw terms (the paper's row on r). It is
        the one active at any u in the box, u* included: a piece's bound is the side its
        row prefers, so a_ji bound_i <= a_ji u_i."""
        return [(j, (False,) * len(self.pieces(j))) for j in range(self.k)]

    def violated(self, r: np.ndarray, tol: float = 0.0) -> list[tuple[int, tuple[bool, ...]]]:
        """(j, mask) of every decrease row j whose max-form left side exceeds beta_j + tol
        at r, with the mask of the terms attained there (that linear row is violated too)."""
        r = np.asarray(r, float)
        terms = self.D * r[None, :]
        P = self.side[None, :] * self.D < 0
        lhs = np.where(P, np.maximum(terms, self.D * self.bound[None, :]), terms).sum(axis=1)
        return [(j, self.active_mask(j, r)) for j in np.flatnonzero(lhs > self.beta + tol)]

    def contains(self, r: np.ndarray, tol: float = 1e-12) -> bool:
        r = np.asarray(r, float)
        return not self.violated(r, tol) and bool(np.all(self.box_A @ r <= self.box_b + tol))


def saturation_set(A: np.ndarray, b: np.ndarray, m: int, *, u_star: np.ndarray | None = None,
                    max_relaxed: int | None = None, tol: float = 1e-6,
                    relax: str = "bound") -> SaturationRows:
    """The set R of :func:`compatibility_rows` in max form (see SaturationRows)."""
    if relax not in ("bound", "preferred"):
        raise ValueError(f"relax must be 'bound' or 'preferred', not {relax!r}")
    A, b = np.asarray(A, float), np.asarray(b, float)
    k = len(A) - 2 * m
    if k < 1:
        raise ValueError(f"U_j needs a decrease row and 2m box rows, got {len(A)} rows")
    D, beta = A[:k], b[:k]
    hi, lo = b[k:k + m], -b[k + m:k + 2 * m]
    side = np.zeros(m, int)
    if u_star is not None or relax == "preferred":
        u_star = None if u_star is None else np.asarray(u_star, float)
        weight = {}
        for i in range(m):
            col = D[:, i]
            if relax == "preferred" and np.any(col != 0) and (np.all(col <= 0) or np.all(col >= 0)):
                weight[i] = (1, float(np.max(-col))) if np.any(col < 0) else (-1, float(np.max(col)))
                continue
            if u_star is None:
                continue
            if abs(u_star[i] - hi[i]) <= tol and np.any(D[:, i] < 0):
                side_i, w = 1, float(np.max(-D[:, i]))
            elif abs(u_star[i] - lo[i]) <= tol and np.any(D[:, i] > 0):
                side_i, w = -1, float(np.max(D[:, i]))
            else:
                continue
            weight[i] = (side_i, w)
        chosen = sorted(weight, key=lambda i: -weight[i][1])
        if max_relaxed is not None:
            chosen = chosen[:max_relaxed]
        for i in chosen:
            side[i] = weight[i][0]
    bound = np.where(side > 0, hi, lo)
    eye = np.eye(m)
    box_rows, box_rhs = [], []
    for i in range(m):
        if side[i] <= 0:
            box_rows.append(eye[i])
            box_rhs.append(hi[i])
        if side[i] >= 0:
            box_rows.append(-eye[i])
            box_rhs.append(-lo[i])
    return SaturationRows(D, beta, side, bound, np.array(box_rows).reshape(-1, m),
                          np.array(box_rhs))


def compatibility_rows(A: np.ndarray, b: np.ndarray, m: int, *, u_star: np.ndarray | None = None,
                       max_relaxed: int | None = None, tol: float = 1e-6,
                       relax: str = "bound") -> tuple[np.ndarray, np.ndarray]:
    """Rows on the raw policy value r = Theta phi(x) that imply sat_U(r) in U_j (Theorem 1).

    ``A, b`` is U_j = {u : A u <= b} as the demonstrator builds it: k >= 1 decrease rows
    a_j.u <= beta_j of eq. (U-extraction) (one for the whole system, or one per
    independent block, see demonstrator.py), then the m upper and m lower box rows;
    k = len(A) - 2m. The applied input is sat_U(r), not r, so the paper's rows (r in
    U_j) are needlessly strict where the MPC saturates: if a_ji < 0 the row prefers a
    large u_i and any r_i >= hi_i saturates to the best value hi_i. For every input i
    where u* sits at a bound that some row prefers (``max_relaxed``: at most that many,
    the largest |a_ji| first; None = all), the box row on that side is dropped and, on
    the half-line r_i >= lo_i (mirrored at lo), each row j uses
      a_ji sat(r_i) = max(a_ji r_i, a_ji hi_i)  if a_ji < 0 (the row prefers hi_i),
      a_ji sat(r_i) <= a_ji r_i                 if a_ji >= 0,
    so the row's left side is a sum of convex maxima (<= beta_j: 2^|S_j| linear rows,
    S_j the relaxed inputs row j prefers) bounding a_j.sat(r) from above. The result R
    is convex, contains the paper's set, and r in R implies sat(r) in U_j; a witness
    has sat(r) not in U_j, hence r not in R, so the new rows still cut off the current
    centre (Theorem 2 still applies).

    ``relax="preferred"`` relaxes every input whose decrease rows all prefer the same
    side (all a_ji <= 0, some < 0: hi; or mirrored: lo), wherever u* is: the argument
    above does not use u*, so R is again convex, contains the set of relax="bound" and
    implies sat(r) in U_j; it is larger (weaker cuts, fewer contradictions).
    All 2^|S_j| rows are listed here; :class:`SaturationRows` gives them one at a time.
    """
    return saturation_set(A, b, m, u_star=u_star, max_relaxed=max_relaxed, tol=tol,
                           relax=relax).all_rows()


class ThetaRows:
    """Theta_i as the learner holds it: every sample's saturation set on theta (mutable).

    :meth:`add` takes a sample's SaturationRows and Phi(x_j) (r = Phi(x_j) theta);
    ``lazy=False`` hands the learner all 2^p linear rows of each decrease row,
    ``lazy=True`` the box rows and each decrease row's raw-term row (the one active at
    u*), and :meth:`candidate` then adds the rows its MVE crosses, until the MVE lies
    inside every sample's whole set.
    An ellipsoid of maximum volume in a superset that lies in the set is the set's own
    MVE, so the candidate is the one of ``lazy=False`` (up to the solver's tolerance)
    while the learner holds only the rows near it; and the held polytope is a superset
    of Theta_i, so its NoCandidate (FAIL) holds for Theta_i too. (The Dikin fallback
    past mve.MAX_SYSTEM_ROWS depends on redundant rows: there the two differ.)
    """

    # a row enters when the MVE crosses it by more than this fraction of its half-width
    # (the native MVE's own test for its working set)
    CROSS = 1e-7

    def __init__(self, learner, *, lazy: bool = True):
        self.learner = learner
        self.lazy = lazy
        # per sample: its (j, mask) labels, every linear row on theta, and which are held
        self._samples: list[tuple[list, np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, rows: SaturationRows, Phi: np.ndarray, masks=()) -> None:
        """``masks``: (j, mask) rows to hold from the start (a checkpoint's pieces);
        those that do not fit this set (another relaxation level) are ignored."""
        from .learner import sample_constraints

        G, h = sample_constraints(*rows.all_rows(), Phi)
        labels = rows.masks()
        held = np.zeros(len(h), bool)
        held[len(labels):] = True  # the box rows
        if self.lazy:
            where = {lab: i for i, lab in enumerate(labels)}
            for lab in list(rows.start_masks()) + [(j, tuple(mk)) for j, mk in masks]:
                if lab in where:
                    held[where[lab]] = True
        else:
            held[:] = True
        self.learner.add(G[held], h[held])
        self._samples.append((labels, G, h, held))

    def candidate(self):
        """The learner's MVE centre, once its MVE lies in every sample's whole set."""
        cand = self.learner.candidate()
        while self.lazy:
            ell = cand.ellipsoid
            new_G, new_h = [], []
            for _, G, h, held in self._samples:
                free = np.flatnonzero(~held)
                if len(free) == 0:
                    continue
                hw = ell.half_widths(G[free])
                slack = h[free] - G[free] @ ell.center
                with np.errstate(divide="ignore", invalid="ignore"):
                    excess = (hw - slack) / hw
                # a zero row (hw = 0: Phi(x_j) is 0 there, or every term at its bound)
                # is 0 <= h: held if it fails, so that an empty set is seen as empty
                cross = free[(excess > self.CROSS) | ((hw == 0) & (slack < 0))]
                if len(cross):
                    held[cross] = True
                    new_G.append(G[cross])
                    new_h.append(h[cross])
            if not new_G:
                break
            self.learner.add(np.vstack(new_G), np.concatenate(new_h))
            cand = self.learner.candidate()
        return cand

    @property
    def rows(self) -> int:
        return self.learner.rows

    def pieces(self) -> list[list[tuple[int, tuple[bool, ...]]]]:
        """Per sample, the (decrease row, mask) rows held (for a checkpoint)."""
        return [[labels[i] for i in np.flatnonzero(held[:len(labels)])]
                for labels, _, _, held in self._samples]


# --- witness generation ----------------------------------------------------------------


def trace_at_step(states: np.ndarray, trace_step: float, step: float) -> np.ndarray:
    """Sub-sample a trace recorded every ``trace_step`` seconds at the demonstrator's step."""
    stride = max(1, int(round(step / trace_step)))
    return np.asarray(states)[::stride]


def find_witness(policy: Policy, demonstrator, states: np.ndarray, *,
                 max_queries: int = 200, split: bool | None = None) -> tuple[object | None, str]:
    """The first state along ``states`` where pi(x) is not in U_lambda(x) (paper, witness
    state generation). Returns (Demonstration or None, note). States inside G and states
    where the demonstrator fails (solve failure, or D2 violated) are skipped and counted.
    ``split``: ask for one decrease row per independent block (True), the joint row
    (False), or the demonstrator's default (None)."""
    ask = {} if split is None else {"split": split}
    problem = policy.problem
    goal = problem.goal_set
    skipped_goal = asked = 0
    failures: dict[str, int] = {}  # DemonstratorFailure.kind -> count
    last_failure = ""
    for k, x in enumerate(np.asarray(states)[:max_queries]):
        if not np.all(np.isfinite(x)) or not problem.domain.contains(x):
            break  # the model is not meant to be used outside X
        if goal.contains(x, tol=-1e-12):  # interior of G: no demonstration is needed there
            skipped_goal += 1
            continue
        asked += 1
        try:
            d = demonstrator.query(x, **ask)
        except DemonstratorFailure as exc:
            kind = getattr(exc, "kind", "failure")
            failures[kind] = failures.get(kind, 0) + 1
            last_failure = str(exc)
            continue
        u = policy(x[None, :])[0]
        if not d.contains(u):
            return d, f"witness at step {k} of the trace"
    note = f"no witness on the trace ({asked} states asked, {skipped_goal} in G"
    if failures:
        counts = ", ".join(f"{v} {k}" for k, v in sorted(failures.items()))
        note += f"; demonstrator failures: {counts}: {last_failure})"
    else:
        note += "; the policy is in U_lambda at every one)"
    return None, note


def no_witness_cause(notes: Sequence[str]) -> str:
    """Why counterexamples gave no witness, from find_witness's notes: D2 only when the
    demonstrator said so (NoDecrease), else the solver, else weak demonstrations."""
    text = " ".join(notes)
    if "no_decrease" in text:
        return ("the demonstrator does not decrease its own V* at states of the failing "
                "traces (assumption D2 is violated there)")
    if "solve" in text:
        return "the MPC did not converge at states of the failing traces"
    return ("the policy stays in U_lambda(x) at every demonstrated state of the failing "
            "traces, yet they fail (leave X or miss G within T): the demonstrations at the "
            "demonstrator's step do not constrain the policy enough there (a smaller lambda "
            "or MPC step, or a finer trace)")


# --- checkpoints -----------------------------------------------------------------------


def _problem_hash(problem) -> str:
    from .files import problem_to_dict

    return sha256_json(problem_to_dict(problem))


def _basis_key(basis: Basis) -> dict:
    from .expr import to_text

    return {"terms": [to_text(t) for t in basis.terms], "degree": basis.degree,
            "constant": basis.constant}


def save_checkpoint(path: Path, *, problem, basis: Basis, seed: int, samples: Sequence[Sample],
                    iterations: Sequence[IterationStats], settings: dict, level: int = 0,
                    restart_base: int | None = None, pieces: Sequence = ()) -> None:
    """``pieces``: per sample, the (decrease row, mask) saturation rows the learner holds
    (learn(saturation_rows="lazy")), so that a resumed run rebuilds the same polytope."""
    write_json_atomic(path, {
        "format": CHECKPOINT_FORMAT,
        "problem_sha256": _problem_hash(problem),
        "basis": _basis_key(basis),
        "seed": seed,
        "settings": settings,
        "samples": [asdict(s) for s in samples],
        "relaxation_level": level,
        "restart_base": restart_base,
        "saturation_pieces": [[[int(j), [bool(v) for v in mask]] for j, mask in p]
                              for p in pieces],
        "iterations": [asdict(s) for s in iterations],
        "provenance": provenance(),
    })


def load_checkpoint(path: Path, *, problem, basis: Basis, seed: int):
    d = read_json(path)
    where = str(path)
    if not isinstance(d, dict) or d.get("format") != CHECKPOINT_FORMAT:
        raise BadInput("not a learning checkpoint", file=where, path="$.format")
    if d.get("problem_sha256") != _problem_hash(problem):
        raise BadInput("the checkpoint was made for a different problem", file=where,
                       path="$.problem_sha256")
    if d.get("basis") != _basis_key(basis):
        raise BadInput("the checkpoint was made for a different basis", file=where, path="$.basis")
    if d.get("seed") != seed:
        raise BadInput(f"the checkpoint was made with seed {d.get('seed')}, not {seed}", file=where,
                       path="$.seed")
    try:
        samples = [Sample(tuple(s["x"]), tuple(map(tuple, s["A"])), tuple(s["b"]),
                          tuple(s["u_star"]), float(s["value"]), str(s["source"]),
                          None if s.get("joint") is None else
                          (tuple(map(tuple, s["joint"][0])), tuple(s["joint"][1])))
                   for s in d["samples"]]
        iterations = [IterationStats(**s) for s in d["iterations"]]
        level = d.get("relaxation_level", 0)
        if isinstance(level, bool) or level not in range(len(RELAXATION)):
            raise ValueError(f"relaxation level {level!r}")
        restart_base = d.get("restart_base")
        if restart_base is not None and (isinstance(restart_base, bool) or
                                         not isinstance(restart_base, int) or
                                         not 0 <= restart_base <= len(iterations)):
            raise ValueError(f"restart_base {restart_base!r}")
        pieces = []
        for p in d.get("saturation_pieces", []):
            entry = []
            for j, mask in p:
                if isinstance(j, bool) or not isinstance(j, int) or j < 0 or \
                        not all(isinstance(v, bool) for v in mask):
                    raise ValueError(f"saturation piece {[j, mask]!r}")
                entry.append((j, tuple(mask)))
            pieces.append(entry)
        if len(pieces) > len(samples):
            raise ValueError("more saturation pieces than samples")
    except (KeyError, TypeError, ValueError) as exc:
        raise BadInput(f"malformed checkpoint ({exc})", file=where, path="$.samples") from None
    n, m = problem.n, problem.m
    for i, s in enumerate(samples):
        joint = s.joint or (s.A, s.b)
        if len(s.x) != n or any(len(r) != m for r in s.A + joint[0]) or len(s.A) != len(s.b) \
                or len(joint[0]) != len(joint[1]):
            raise BadInput("sample has the wrong dimensions", file=where, path=f"$.samples[{i}]")
    return samples, iterations, level, restart_base, pieces


# --- the loop --------------------------------------------------------------------------


def initial_samples(problem, demonstrator, rng: np.random.Generator,
                    split: bool | None = None, keep_joint: bool = False) -> list[Sample]:
    """Demonstrations along one MPC trace from a random state of I (the paper's start);
    ``keep_joint``: each sample also keeps its joint row (learn's block_rows="adaptive")."""
    ask = {} if split is None else {"split": split}
    x0 = problem.initial_set.sample(rng, 1)[0]
    trace = demonstrator.trajectory(x0)
    out = []
    for x in np.asarray(trace.states):
        if problem.goal_set.contains(x, tol=-1e-12):
            continue
        try:
            d = demonstrator.query(x, **ask)
            out.append(Sample.from_demonstration(
                d, "initial-trace", demonstrator.joint_rows(d) if keep_joint else None))
        except DemonstratorFailure:
            continue
    return out


def learn(problem, basis: Basis, *, demonstrator, verifier: Verifier, seed: int = 0,
          max_iterations: int = 200, max_seconds: float = math.inf, max_no_witness: int = 3,
          checkpoint: Path | None = None, resume: bool = False, learner_method: str = "native",
          report: Callable[[str], None] | None = None, settings: dict | None = None,
          block_rows: str = "fallback", escalate: bool = True,
          saturation_rows: str = "lazy") -> LoopResult:
    """Run the counterexample-guided loop; see the module docstring for the outcomes.

    ``block_rows`` (a demonstrator whose problem splits into independent blocks, see
    demonstrator.independent_blocks): "fallback" (the default) walks a counterexample
    with the paper's joint decrease row first and, where that finds no witness (the
    joint V* falls while one block runs away), again with one decrease row per block;
    "always" uses the block rows everywhere, "never" the joint row only. "adaptive" uses
    the block rows everywhere. Each sample's rows contain u* either way
    (demonstrator.Demonstrator._decrease_rows). With "fallback" and ``escalate``, a run
    whose joint rows leave no candidate even at the loosest level starts again from a
    new initial trace with the block rows everywhere ("adaptive"; its iterations are
    counted after the failed ones, which are recorded as one "no-candidate" iteration,
    its falsifier seeds are those of a fresh run; the joint-row samples are set aside:
    the block rows imply the joint rows, so keeping them would keep the contradiction).

    ``escalate``: where Theta has no candidate (its Chebyshev radius is below delta),
    rebuild it from every sample at the next relaxation level (RELAXATION) and go on,
    rather than FAIL at once. Each level's rows on theta contain the level before's and
    still imply sat_U(pi(x_j)) in U_lambda(x_j) (Theorem 1), so every candidate is still
    compatible with every demonstration, and a witness still cuts off the candidate
    (Theorem 2); FAIL then means no candidate even at the loosest level.

    ``saturation_rows``: a sample's saturation-relaxed rows (compatibility_rows) are,
    per decrease row, 2^p linear rows for p relaxed inputs (264 rows per sample at 4
    cars with every input relaxed). "all" hands the learner them all; "lazy" (the
    default) the box rows and the raw-term row (active at u*), then the rows each MVE crosses
    until the MVE lies in every sample's whole set (ThetaRows): the same candidate from
    a fraction of the rows; a FAIL on the rows held is a FAIL of Theta_i.
    """
    if block_rows not in BLOCK_ROWS:
        raise BadInput(f"block_rows must be one of {', '.join(BLOCK_ROWS)}, not {block_rows!r}")
    if saturation_rows not in SATURATION_ROWS:
        raise BadInput(f"saturation_rows must be one of {', '.join(SATURATION_ROWS)}, "
                       f"not {saturation_rows!r}")
    blocks = len(getattr(demonstrator, "blocks", ())) > 1
    first_split = (block_rows in ("always", "adaptive")) if blocks else None
    retry_split = blocks and block_rows == "fallback"
    keep_joint = blocks and block_rows in ("fallback", "adaptive", "always")
    level = 0  # index into RELAXATION
    restart_base: int | None = None  # iterations before the restart with block rows
    from .learner import Learner, NoCandidate

    say = report or (lambda _msg: None)
    t_start = time.perf_counter()
    m, K = problem.m, basis.size
    def new_learner():
        return Learner(m * K, theta_bound=problem.learning.theta_bound,
                       min_radius=problem.learning.min_radius, method=learner_method)

    theta_rows: ThetaRows  # built from the samples by rebuild() below
    samples: list[Sample] = []
    iterations: list[IterationStats] = []
    restored: list = []  # a checkpoint's saturation rows per sample (ThetaRows.pieces)
    seconds_initial = 0.0
    if resume and checkpoint is not None and Path(checkpoint).exists():
        samples, iterations, level, restart_base, restored = load_checkpoint(
            Path(checkpoint), problem=problem, basis=basis, seed=seed)
        if restart_base is not None:  # resumed after the restart: block rows everywhere
            first_split, retry_split = True, False
        say(f"resumed from {checkpoint}: {len(samples)} samples, {len(iterations)} iterations")
    else:
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        samples = initial_samples(problem, demonstrator, rng, first_split, keep_joint)
        seconds_initial = time.perf_counter() - t0
        say(f"initial MPC trace: {len(samples)} demonstrations")
    def add(s: Sample, masks=()) -> None:
        A, b = (s.joint or (s.A, s.b)) if level >= 1 else (s.A, s.b)
        theta_rows.add(saturation_set(np.array(A), np.array(b), m, u_star=np.array(s.u_star),
                                      relax="preferred" if level >= 2 else "bound"),
                       basis.block_features(np.array(s.x), m), masks)

    def rebuild(masks=()):
        nonlocal theta_rows
        theta_rows = ThetaRows(new_learner(), lazy=saturation_rows == "lazy")
        for i, s in enumerate(samples):
            add(s, masks[i] if i < len(masks) else ())

    rebuild(restored)

    def checkpoint_now():
        if checkpoint is not None:
            save_checkpoint(Path(checkpoint), problem=problem, basis=basis, seed=seed,
                            samples=samples, iterations=iterations, settings=settings or {},
                            level=level, restart_base=restart_base,
                            pieces=theta_rows.pieces())

    checkpoint_now()
    template = Policy(problem, basis, np.zeros((m, K)), provenance(seed=seed, method="cegis"))
    policy = None
    # Counterexamples without a witness, distinct initial states: the candidate does not
    # change after one (no new rows), so the falsifier is asked again with them skipped
    # (it would return the same deterministic corner otherwise).
    no_witness_x0: list[np.ndarray] = []
    no_witness_notes: list[str] = []
    takes_skip = bool(getattr(verifier, "accepts_skip", False))

    def result(outcome, reason):
        return LoopResult(outcome, reason, policy, tuple(samples), tuple(iterations),
                          time.perf_counter() - t_start, seconds_initial)

    while True:
        index = len(iterations) + 1
        if index > max_iterations:
            return result(BUDGET, f"stopped after {max_iterations} iterations")
        if time.perf_counter() - t_start > max_seconds:
            return result(BUDGET, f"stopped after {max_seconds:.0f} s")
        t0 = time.perf_counter()
        try:
            cand = theta_rows.candidate()
        except NoCandidate as exc:
            up = [k for k in range(level + 1, len(RELAXATION))
                  if k != 1 or any(s.joint is not None for s in samples)]
            if escalate and up:
                radius = f"{exc.radius:.3g}" if math.isfinite(exc.radius) else "empty"
                say(f"no candidate at relaxation level {level} ({RELAXATION[level]}; Chebyshev "
                    f"radius: {radius}): Theta rebuilt from the {len(samples)} samples at "
                    f"level {up[0]} ({RELAXATION[up[0]]})")
                level = up[0]
                rebuild()
                checkpoint_now()
                continue
            radius = exc.radius if math.isfinite(exc.radius) else 0.0
            iterations.append(IterationStats(index, len(samples), theta_rows.rows, radius,
                                             None, time.perf_counter() - t0, 0.0, 0.0,
                                             "no-candidate", str(exc)))
            if escalate and retry_split and restart_base is None:
                say(f"no candidate at relaxation level {level} ({RELAXATION[level]}) from "
                    f"{len(samples)} samples: starting again with one decrease row per block "
                    "everywhere (block_rows='adaptive')")
                restart_base = len(iterations)
                first_split, retry_split, level = True, False, 0
                t0 = time.perf_counter()
                samples = initial_samples(problem, demonstrator, np.random.default_rng(seed),
                                          first_split, keep_joint)
                seconds_initial += time.perf_counter() - t0
                rebuild()
                no_witness_x0.clear()
                no_witness_notes.clear()
                checkpoint_now()
                continue
            checkpoint_now()
            return result(FAIL, f"no candidate: the Chebyshev radius of Theta_{index - 1} is "
                                f"{radius:.3g} < delta = {problem.learning.min_radius:g}"
                                + (" (empty)" if radius == 0 else "")
                                + (f" at relaxation level {level} ({RELAXATION[level]})"
                                   if level else ""))
        t_learn = time.perf_counter() - t0
        policy = template.with_theta(cand.theta)
        run_index = index - (restart_base or 0)  # the falsifier's seeds: a fresh run's
        if takes_skip and no_witness_x0:
            verdict = verifier(policy, seed=seed * 100_003 + run_index,
                               skip=tuple(no_witness_x0))
        else:
            verdict = verifier(policy, seed=seed * 100_003 + run_index)
        t0 = time.perf_counter()
        if verdict.accepted:
            iterations.append(IterationStats(index, len(samples), theta_rows.rows, cand.radius,
                                             cand.log_volume, t_learn, verdict.seconds, 0.0,
                                             "accepted", verdict.summary))
            checkpoint_now()
            say(_line(iterations[-1]))
            return result(SUCCESS, verdict.summary)
        # one witness per counterexample trace (the falsifier may return several)
        found: list[tuple[object, str]] = []
        witness, note = None, "no states"
        for states in verdict.traces:
            # Walk at the demonstrator's step first; if that finds nothing, every
            # recorded state (the paper: "a small enough time-step").
            walks = [states]
            if verdict.kind != "abstract":
                h = (verdict.detail or {}).get("step") or _trace_step(problem)
                walks = [trace_at_step(states, h, problem.mpc.step), states]
            splits = [first_split] + ([True] if retry_split else [])
            for split in splits:  # joint rows first; then per block (see block_rows)
                for walk in walks:
                    witness, note = find_witness(policy, demonstrator, walk, split=split)
                    if witness is not None:
                        break
                if witness is not None:
                    if split and not first_split:
                        note += " (one decrease row per block: the joint row found none)"
                    break
            if witness is not None:
                found.append((witness, note))
        t_wit = time.perf_counter() - t0
        if not found:
            x0 = (verdict.detail or {}).get("x0")
            if x0 is None and verdict.traces:
                x0 = verdict.traces[0][0]
            if x0 is not None and not any(np.array_equal(x0, y) for y in no_witness_x0):
                no_witness_x0.append(np.asarray(x0, float))
            no_witness_notes.append(note)
            iterations.append(IterationStats(index, len(samples), theta_rows.rows, cand.radius,
                                             cand.log_volume, t_learn, verdict.seconds, t_wit,
                                             "no-witness", f"{verdict.summary}; {note}"))
            checkpoint_now()
            say(_line(iterations[-1]))
            # distinct initial states; a verifier that cannot skip (or repeats itself) is
            # stopped after a few more
            distinct = len(no_witness_x0) if takes_skip else len(no_witness_notes)
            if distinct >= max_no_witness or len(no_witness_notes) >= max_no_witness + 2:
                return result(BUDGET, f"{distinct} counterexamples (distinct initial states) "
                                      f"without a witness state: "
                                      f"{no_witness_cause(no_witness_notes)}")
            continue
        for witness, _ in found:
            s = Sample.from_demonstration(
                witness, "abstract" if verdict.kind == "abstract" else "witness",
                demonstrator.joint_rows(witness) if keep_joint else None)
            samples.append(s)
            add(s)
        note = found[0][1] + (f" (and {len(found) - 1} more witnesses, one per counterexample)"
                              if len(found) > 1 else "")
        iterations.append(IterationStats(index, len(samples), theta_rows.rows, cand.radius,
                                         cand.log_volume, t_learn, verdict.seconds, t_wit,
                                         "counterexample", f"{verdict.summary}; {note}"))
        checkpoint_now()
        say(_line(iterations[-1]))


def _trace_step(problem) -> float:
    from .simulate import default_step

    return default_step(problem)


def _line(s: IterationStats) -> str:
    logvol = f"{s.log_volume:9.2f}" if s.log_volume is not None else "        -"
    return (f"iter {s.index:3d}: samples {s.samples:4d}  rows {s.rows:5d}  radius {s.radius:9.3g}  "
            f"logvol {logvol}  learner {s.seconds_learner:6.2f}s  "
            f"verifier {s.seconds_verifier:6.2f}s  witness {s.seconds_witness:6.2f}s  {s.outcome}")
