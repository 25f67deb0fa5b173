"""The formal verifier's former address: a façade over :mod:`fpl_verify.proving`.

The proving side lives in the package ``fpl_verify.proving`` (analysis: the closed loop
numerically; levels: levels, box, margins and screening of a quadratic V; candidates: the
Lyapunov equations and SDPs, a user's V; scheduling: obligations through backends; search:
:func:`verify`; files: certificate files and recheck; adapter: the learning loop's formal
verifier). This module re-exports their names, so that ``from fpl_verify.verifier import
verify`` keeps working; new code imports from the package. Patch a name (tests'
monkeypatch) in the module that defines it, not here.
"""

# ruff: noqa: F401  (every import here is a re-export)

from .certificate import NOT_VERIFIED, UNKNOWN_VERDICT, VERIFIED
from .proving.adapter import FormalLoopVerifier
from .proving.analysis import (
    Tube,
    closed_loop_equilibrium,
    closed_loop_jacobian,
    closed_loop_rhs,
    is_equilibrium,
    lqr_policy,
    settles_outside_goal,
    settling_point,
    simulate_tube,
)
from .proving.candidates import (
    DOMAIN_SHRINK,
    derivative_fn,
    lyapunov_candidates,
    sdp_fast_quadratic,
    sdp_quadratic,
    user_certificate,
)
from .proving.files import (
    ReachCertificateFile,
    RecheckResult,
    bound_policy,
    certificate_files,
    certified_policy,
    load_bound,
    load_reach_certificate,
    recheck,
    recheck_reach,
)
from .proving.levels import (
    BOX_MARGIN,
    EPS_FRACTION,
    GOAL_SHRINK,
    MARGIN_FRACTIONS,
    START_MARGIN,
    Screening,
    beyond_horizon,
    fastest_margin,
    outward_box,
    quadratic_levels,
    round_sig,
    sample_annulus_quadratic,
    screen_quadratic,
    tidy_matrix,
    tidy_vector,
)
from .proving.scheduling import (
    DEFAULT_BACKEND,
    DEFAULT_DELTA,
    DEFAULT_TIMEOUT,
    INTERVAL_BACKENDS,
    WORKER_GRACE,
    check_certificate,
    get_backend_guarded,
    rounding_mode,
    solve_guarded,
    solve_obligations,
    split_query,
    time_note,
)
from .proving.search import (
    FAST_ROUNDS,
    Attempt,
    VerificationResult,
    synthesize_candidate,
    verify,
)
