"""Certificate files: loading one with the policy it proves (hashes checked), reach
certificate files, re-checking either from the files alone, finding them in directories."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ..basis import Policy
from ..certificate import NOT_VERIFIED, VERIFIED, Certificate, load_certificate, policy_obligations
from ..errors import BadInput, SolverFailure
from ..solvers import recheck_backend
from .scheduling import (
    DEFAULT_DELTA,
    DEFAULT_TIMEOUT,
    _failure_reason,
    check_certificate,
    time_note,
)

# --- re-checking certificate files ---------------------------------------------------------


@dataclass(frozen=True)
class RecheckResult:
    path: str
    verdict: str  # VERIFIED, NOT VERIFIED, UNKNOWN, REFUSED, SOLVER FAILURE
    seconds: float
    reason: str = ""
    certificate: Certificate | None = None

    @property
    def exit_code(self) -> int:
        from ..errors import EXIT_BAD_INPUT, EXIT_COUNTEREXAMPLE, EXIT_OK, EXIT_SOLVER_ERROR

        return {VERIFIED: EXIT_OK, NOT_VERIFIED: EXIT_COUNTEREXAMPLE,
                "REFUSED": EXIT_BAD_INPUT}.get(self.verdict, EXIT_SOLVER_ERROR)

    def line(self) -> str:
        text = f"{self.path}: {self.verdict} ({self.seconds:.2f}s)"
        return text + (f": {self.reason}" if self.reason else "")


def certified_policy(path: str | os.PathLike) -> Policy:
    """The policy a certificate file (Lyapunov or reach) proves, hashes checked."""
    if _format_of(path).startswith("fpl-verify/reach-certificate/"):
        return load_reach_certificate(path).policy
    if _format_of(path).startswith("fpl-verify/composite/"):
        from .composite import load_composite

        return load_composite(path).policy
    return load_bound(path)[1]


def load_bound(path: str | os.PathLike) -> tuple[Certificate, Policy]:
    """A certificate and the policy it proves, with the hashes checked.

    A policy or problem that changed since the proof is refused (BadInput): the
    proof must be regenerated."""
    cert = load_certificate(path)
    policy = bound_policy(path, cert.policy_path, cert.policy_sha256, cert.problem_sha256)
    return cert, policy


def bound_policy(path: str | os.PathLike, policy_path: str | None, policy_sha256: str | None,
                 problem_sha256: str | None, method: str = "lyapunov") -> Policy:
    """The policy a proof file names (relative to the proof's directory), refused when it
    or its problem changed since the proof (the hashes the proof records); the message
    gives the command that regenerates a proof of this ``method``."""
    from ..files import load_policy, problem_to_dict, sha256_file, sha256_json

    if not policy_path:
        raise BadInput("the certificate names no policy file", file=str(path),
                       path="$.policy.path")
    pp = Path(policy_path)
    ppath = pp if pp.is_absolute() else Path(path).resolve().parent / pp
    if not ppath.is_file():
        raise BadInput(f"the policy file {policy_path!r} it proves is missing",
                       file=str(path), path="$.policy.path")
    how = f" --method {method}" if method != "lyapunov" else ""
    regen = f"the proof must be regenerated (fpl-verify check {ppath}{how} --certificate {path})"
    digest = sha256_file(ppath)
    if policy_sha256 != digest:
        raise BadInput(f"the policy file {policy_path!r} has changed since the proof "
                       f"(sha256 {digest[:12]}..., the certificate records "
                       f"{(policy_sha256 or 'none')[:12]}...): {regen}",
                       file=str(path), path="$.policy.sha256")
    policy = load_policy(ppath)
    pdigest = sha256_json(problem_to_dict(policy.problem))
    if problem_sha256 != pdigest:
        raise BadInput(f"the problem has changed since the proof (sha256 {pdigest[:12]}..., "
                       f"the certificate records {(problem_sha256 or 'none')[:12]}...): "
                       f"{regen}", file=str(path), path="$.problem.sha256")
    return policy


@dataclass(frozen=True)
class ReachCertificateFile:
    """A reach certificate file, checked against the files it names (no integration)."""

    data: dict
    policy: Policy
    settings: object  # reach.ReachSettings
    order: int
    leaves: int
    target: object = None  # proving.flowpipe.Target; None: the box G (files without one)


def load_reach_certificate(path: str | os.PathLike) -> ReachCertificateFile:
    """Schema, bound policy and problem (hashes), states, settings and a well-formed
    cover tree of I; BadInput naming what is wrong."""
    from .. import reach
    from ..files import read_json, validate_schema

    name = str(path)
    d = read_json(path)
    validate_schema(d, "reach-certificate", name)
    policy = bound_policy(path, d["policy"].get("path"), d["policy"].get("sha256"),
                          d["problem"].get("sha256"), method="reach")
    names = [s.name for s in policy.problem.states]
    if d["states"] != names:
        raise BadInput(f"the certificate's states {d['states']} are not the problem's "
                       f"{names}", file=name, path="$.states")
    settings, order = reach.settings_of_file(d, name)
    boxes = reach.leaves_of_file(d, policy.problem.initial_set, name)
    from .flowpipe import target_of_file

    target = target_of_file(d, policy.problem, name)
    return ReachCertificateFile(d, policy, settings, order, len(boxes), target)


def recheck_reach(path: str | os.PathLike, *, workers: int | None = None,
                  timeout: float | None = None) -> RecheckResult:
    """Re-check a reach certificate: rebuild its cover of I, integrate every leaf again
    (within ``timeout`` seconds, default 600: past it SOLVER FAILURE, never a verdict)."""
    from .. import reach

    t0 = time.perf_counter()
    name = str(path)
    try:
        f = load_reach_certificate(path)
        verdict, reason, t = reach.recheck_cover(f.policy, f.data["cover"]["tree"], f.settings,
                                                 f.order, workers=workers,
                                                 timeout=timeout or 600.0, target=f.target,
                                                 splits=reach.splits_of_file(f.data, f.leaves,
                                                                             name))
        if verdict == VERIFIED and f.target is not None \
                and not f.target.inside_box(f.policy.problem.goal_set):
            return RecheckResult(name, "UNKNOWN", time.perf_counter() - t0,
                                 f"every trace reaches {f.target.describe()}, which is not "
                                 "proven inside G by this file (a composite proof does that)")
        if verdict == VERIFIED:  # the recomputed time, never the file's reach_time
            reason = reach.time_text(t, f.policy.problem.horizon)
    except BadInput as exc:
        return RecheckResult(name, "REFUSED", time.perf_counter() - t0, str(exc))
    except SolverFailure as exc:
        return RecheckResult(name, "SOLVER FAILURE", time.perf_counter() - t0, str(exc))
    return RecheckResult(name, verdict, time.perf_counter() - t0, reason)


def recheck(path: str | os.PathLike, *, backend: str | None = None, delta: float | None = None,
            timeout: float | None = None, workers: int | None = None,
            split: int | None = None) -> RecheckResult:
    """Re-prove every obligation of a certificate file from the files alone (no synthesis).
    By default with the backend, delta and timeout the certificate records."""
    t0 = time.perf_counter()
    name = str(path)
    if _format_of(path).startswith("fpl-verify/reach-certificate/"):
        return recheck_reach(path, workers=workers, timeout=timeout)
    if _format_of(path).startswith("fpl-verify/composite/"):
        from .composite import recheck_composite

        return recheck_composite(path, backend=backend, delta=delta, timeout=timeout,
                                 workers=workers)
    try:
        cert, policy = load_bound(path)
    except BadInput as exc:
        return RecheckResult(name, "REFUSED", time.perf_counter() - t0, str(exc))
    # the obligations its V, B and levels give (definedness ones included), compared with
    # the file's before any backend runs
    try:
        obls = policy_obligations(cert, policy)
    except BadInput as exc:
        return RecheckResult(name, "REFUSED", time.perf_counter() - t0, str(exc))
    # (the time obligation is recomputed from the numbers and T, never read from the file)
    recorded = [r.name for r in cert.results if r.kind != "time"]
    now = [o.name for o in obls if o.kind != "time"]
    if recorded and recorded != now:
        missing = [k for k in now if k not in recorded]
        return RecheckResult(name, "REFUSED", time.perf_counter() - t0,
                             "the certificate's obligations are not the ones its V, B and "
                             "levels give" + (f" (it lacks {missing[0]!r})" if missing else "")
                             + ": the proof must be regenerated")
    try:
        checked = check_certificate(
            cert, policy, backend=backend or recheck_backend(cert.backend),
            delta=delta or cert.delta or DEFAULT_DELTA,
            timeout=timeout or cert.timeout or DEFAULT_TIMEOUT, workers=workers, split=split,
            obligations=obls)
    except BadInput as exc:
        return RecheckResult(name, "REFUSED", time.perf_counter() - t0, str(exc))
    except SolverFailure as exc:
        return RecheckResult(name, "SOLVER FAILURE", time.perf_counter() - t0, str(exc))
    reason = time_note(checked) if checked.verdict == VERIFIED else _failure_reason(checked)
    return RecheckResult(name, checked.verdict, time.perf_counter() - t0, reason, checked)


def _format_of(path: str | os.PathLike) -> str:
    """The "format" a JSON file declares ("" when unreadable: the caller reports it)."""
    from ..files import read_json

    try:
        d = read_json(path)
    except BadInput:
        return ""
    f = d.get("format") if isinstance(d, dict) else None
    return f if isinstance(f, str) else ""


CERTIFICATE_KINDS = ("certificate", "reach-certificate", "composite")


def certificate_files(targets: Sequence[str | os.PathLike]) -> list[Path]:
    """Certificate files among FILES|DIRS (a directory: its *.json files whose format is a
    certificate, recursively)."""
    import json

    out: list[Path] = []
    for t in targets:
        p = Path(t)
        if p.is_dir():
            for f in sorted(p.rglob("*.json")):
                try:
                    head = f.read_text(errors="replace")[:4096]
                except OSError:
                    continue
                if any(f'"fpl-verify/{k}/' in head for k in CERTIFICATE_KINDS):
                    out.append(f)
                else:
                    try:
                        if json.loads(f.read_text()).get("format", "").startswith(
                                tuple(f"fpl-verify/{k}/" for k in CERTIFICATE_KINDS)):
                            out.append(f)
                    except (ValueError, AttributeError, OSError):
                        continue
        elif p.exists():
            out.append(p)
        else:
            raise BadInput("no such file or directory", file=str(p))
    return out
