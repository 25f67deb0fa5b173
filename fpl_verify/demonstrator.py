"""The MPC based demonstrator (the paper's section "MPC Based Demonstrator").

For a state x the finite-horizon problem of eq. (opt-demonstrator)

    V*(x) = min_{u_0..u_{N-1} in U}  sum_j [u_j; x_j]' diag(Q') [u_j; x_j] + x_N' diag(H') x_N
            s.t. x_0 = x,  x_{j+1} = F_delta(x_j, u_j)

(F_delta: one RK4 or Euler step of length delta of the working dynamics) is solved
in casadi by multiple shooting, the initial state being the NLP parameter p. The
demonstrator returns u* = u_0, V*(x), grad V*(x) = -lam_p (the parameter multiplier:
dV*/dp by the envelope theorem) and the polyhedron of eq. (U-extraction)

    U_lambda(x) = {u in U : gradV . F(x, u) <= lambda gradV . F(x, u*)}

with F the continuous-time dynamics. F is affine in u, F(x, u) = F(x, 0) + B(x) u, so
U_lambda(x) is one row a.u <= beta plus the 2m rows of the box U.

Independent blocks (e.g. l cars that do not interact): where the dynamics and the MPC
cost split into blocks of states and inputs that touch no other block (see
:func:`independent_blocks`), the demonstrator returns one decrease row per block
instead of the joint row; see :meth:`Demonstrator._decrease_rows` for why that is a
sound refinement of eq. (U-extraction).

Solvers (measured, benchmarks/demonstrator.py): fatrop is 2-4x faster than ipopt with
the same optima (V* within 1e-13) on 1 to 4 cars and the ducted fan; sqpmethod+qrqp is
as fast on one car but slower on the rest and fails more often. Every solve's
``stats()['success']`` is checked; a failure falls back to ipopt, then to ipopt
cold-started from several initial guesses (the cheapest local optimum wins), and only
then raises. fatrop has no time limit and can loop forever (measured: from about 3% of
random states of the ducted fan's X, none of 2000 of its I), so it runs in worker
processes that are killed after ``timeout`` seconds; the two workers also share the
solves of a batch.

Warm starts: started from the shifted previous solution, the MPC turns the car round
from some corners of I (it settles at heading +-pi, an equilibrium outside G); the
cold solve from the equilibrium guess reaches G from all of them and costs about 1.3x
a warm one. So every solve is cold unless a warm start is asked for: V* is then a
function of the state alone, not of the history of a run.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .errors import BadInput, DemonstratorFailure

if TYPE_CHECKING:  # the worker processes import this module: keep sympy out of them
    from .problem import Problem

SOLVERS = ("auto", "fatrop", "ipopt", "sqpmethod")
_MULTISTART = 6  # initial guesses tried by the last fallback
_DIVERGED = 1e6  # a closed-loop run stops when a state component exceeds this


class SolveFailure(DemonstratorFailure):
    """The MPC did not converge at a state (no U_lambda is built from it)."""

    kind = "solve"


class NoDecrease(DemonstratorFailure):
    """gradV.F(x, u*) >= 0: the MPC does not decrease its own cost-to-go (D2 fails at x)."""

    kind = "no_decrease"

    def __init__(self, message: str, state=None, status: str | None = None, *,
                 u_star=None, value: float = math.nan, grad=None, vdot: float = math.nan):
        super().__init__(message, state=state, status=status)
        self.u_star, self.value, self.grad, self.vdot = u_star, value, grad, vdot


def _fmt(x) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in np.asarray(x, float).ravel()) + "]"


@dataclass(frozen=True)
class Demonstration:
    """One answer of the demonstrator at a state x (working coordinates).

    Shapes: x (n,), u_star (m,), grad (n,), A (r, m), b (r,) with r = 2m + k: the k
    decrease rows of eq. (U-extraction) (k = 1: the joint row; one per independent
    block otherwise, see :meth:`Demonstrator._decrease_rows`), each scaled to a unit
    normal, then the box rows ``u <= hi`` and ``-u <= -lo``.
    """

    x: np.ndarray
    u_star: np.ndarray
    value: float  # V*(x)
    grad: np.ndarray  # grad V*(x) = -lam_p
    A: np.ndarray
    b: np.ndarray
    lam: float
    solver: str
    status: str
    vdot: float = math.nan  # gradV . F(x, u*) < 0 (assumption D2)
    w: np.ndarray | None = field(default=None, repr=False, compare=False)  # NLP primal

    def contains(self, u, tol: float = 1e-9) -> bool:
        """u (m,) in U_lambda(x), up to ``tol`` on every row."""
        u = np.asarray(u, float).ravel()
        return bool(np.all(self.A @ u <= self.b + tol))

    @property
    def decrease_rows(self) -> int:
        """k, the number of decrease rows before the 2m box rows."""
        return len(self.A) - 2 * len(self.u_star)


@dataclass(frozen=True)
class MPCTrace:
    """A closed-loop MPC run sampled at the MPC step delta.

    states (k+1, n), inputs (k, m) (u* held for delta), values (k+1,) V* at each state,
    grads (k+1, n) grad V*, vdots (k+1,) gradV . F(x, u*) at each state.
    ``stop`` is "goal" (a state in G), "steps" (the step budget) or "diverged".
    ``left_domain``: some state of the run lies outside X (the run goes on: the MPC does
    not know X, and whether leaving X matters is the caller's question).
    """

    states: np.ndarray
    inputs: np.ndarray
    values: np.ndarray
    reached_goal: bool
    grads: np.ndarray
    vdots: np.ndarray
    stop: str
    step: float
    left_domain: bool = False

    @property
    def decreasing(self) -> bool:
        """V* strictly decreasing along the run."""
        return bool(np.all(np.diff(self.values) < 0))

    @property
    def first_increase(self) -> int | None:
        """The first k with V*(x_{k+1}) >= V*(x_k), or None."""
        bad = np.flatnonzero(np.diff(self.values) >= 0)
        return int(bad[0]) if bad.size else None


@dataclass(frozen=True)
class MPCSolution:
    """The solved finite-horizon problem at x: the plan and V*, no U_lambda.

    w is the NLP primal [x_0, u_0, x_1, ..., u_{N-1}, x_N] of length N(n+m)+n;
    lam_p (n,) the multiplier of the parameter p = x, so grad V*(x) = -lam_p.
    """

    x: np.ndarray
    w: np.ndarray
    value: float
    lam_p: np.ndarray
    solver: str
    status: str
    n: int
    m: int

    @property
    def grad(self) -> np.ndarray:
        return -self.lam_p

    @property
    def u_star(self) -> np.ndarray:
        return self.w[self.n:self.n + self.m].copy()

    @property
    def inputs(self) -> np.ndarray:
        """The planned inputs, (N, m)."""
        k = self.n + self.m
        return self.w[:-self.n].reshape(-1, k)[:, self.n:]

    @property
    def states(self) -> np.ndarray:
        """The planned states, (N+1, n)."""
        k = self.n + self.m
        return np.vstack([self.w[:-self.n].reshape(-1, k)[:, :self.n], self.w[None, -self.n:]])

    def at_bound(self, box, tol: float = 1e-6) -> np.ndarray:
        """(N, m, 2) bool: planned input at its lower / upper bound of U (within tol)."""
        u = self.inputs
        return np.stack([u <= box.lower + tol, u >= box.upper - tol], axis=-1)


# --- solver processes -------------------------------------------------------------------
# fatrop has no time limit and was measured to hang (an endless inner loop of its
# inertia correction, 100% CPU) from about 1 in 100 random states of the ducted fan's X.
# So fatrop runs in worker processes (the serialised casadi solver, a pipe, one request
# at a time) that are killed when an answer takes longer than ``timeout`` seconds; two
# workers also give the batches their parallelism, with per-solve success flags.


def _worker_main(fd: int) -> None:  # pragma: no cover - runs in the child process
    """The child: deserialise one casadi nlpsol, then answer (x, guess) requests."""
    from multiprocessing.connection import Connection

    import casadi as ca

    try:  # Linux: die with the parent, even while stuck in a solve
        import ctypes
        import signal

        ctypes.CDLL(None).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except Exception:
        pass
    conn = Connection(fd)
    solver = ca.Function.deserialize(conn.recv_bytes().decode())
    lbx, ubx = conn.recv()
    conn.send("ready")
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            return
        if req is None:
            return
        x, guess = req
        try:
            r = solver(x0=guess, p=x, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
            st = solver.stats()
            out = (bool(st.get("success", False)), _status(st),
                   np.array(r["x"], float).ravel(), float(r["f"]),
                   np.array(r["lam_p"], float).ravel())
        except Exception as exc:  # the plugin threw
            out = (False, f"exception: {str(exc).splitlines()[-1][:120]}", None, math.nan, None)
        conn.send(out)


def _status(stats: dict) -> str:
    """The solver's return status as text (fatrop's own is an integer)."""
    s = stats.get("return_status", "unknown")
    if not isinstance(s, str):
        s = f"{stats.get('unified_return_status', 'status')} ({s})"
    return s


class _Worker:
    def __init__(self, payload: bytes, bounds):
        import multiprocessing
        import os
        import subprocess
        import sys

        parent, child = multiprocessing.Pipe()
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                    else "")
        code = "import sys; from fpl_verify.demonstrator import _worker_main; " \
               "_worker_main(int(sys.argv[1]))"
        fd = child.fileno()
        self.proc = subprocess.Popen([sys.executable, "-c", code, str(fd)], pass_fds=(fd,),
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, env=env)
        child.close()
        self.conn = parent
        self.conn.send_bytes(payload)
        self.conn.send(bounds)
        self.ready = False

    def wait_ready(self, timeout: float = 60.0) -> None:
        if not self.ready:
            if not self.conn.poll(timeout) or self.conn.recv() != "ready":
                raise OSError("the solver process did not start")
            self.ready = True

    def kill(self) -> None:
        try:
            self.proc.kill()
            self.proc.wait(timeout=5)
        except Exception:
            pass
        self.conn.close()

    def close(self) -> None:
        try:
            self.conn.send(None)
            self.proc.wait(timeout=2)
        except Exception:
            self.kill()
        else:
            self.conn.close()


class _SolverPool:
    """Up to ``size`` worker processes running one serialised casadi solver."""

    def __init__(self, solver, bounds, size: int, timeout: float):
        self._payload = solver.serialize().encode()
        self._bounds = bounds
        self.size, self.timeout = size, timeout
        self._workers: list[_Worker | None] = [None] * size
        self.killed = 0  # workers killed after a timeout (hangs)
        import weakref

        weakref.finalize(self, _SolverPool._kill_all, self._workers)

    @staticmethod
    def _kill_all(workers: list) -> None:
        for k, w in enumerate(workers):
            if w is not None:
                w.kill()
                workers[k] = None

    def _worker(self, k: int) -> _Worker:
        w = self._workers[k]
        if w is None or w.proc.poll() is not None:
            w = self._workers[k] = _Worker(self._payload, self._bounds)
        return w

    def solve_many(self, jobs: list[tuple[np.ndarray, np.ndarray]]) -> list[tuple]:
        try:
            return self._solve_many(jobs)
        except BaseException:  # e.g. Ctrl-C: answers may still be in flight, start afresh
            _SolverPool._kill_all(self._workers)
            raise

    def _solve_many(self, jobs: list[tuple[np.ndarray, np.ndarray]]) -> list[tuple]:
        """Results (success, status, w, f, lam_p) in the order of ``jobs``.

        Each worker has up to two requests in flight (so that it never waits for this
        process between solves); the one it is working on must be answered within
        ``timeout`` seconds of its start, else the worker is killed, that job fails with
        "no answer" and the worker's other job is sent again to a fresh worker.
        """
        from collections import deque
        from multiprocessing.connection import wait

        out: list[tuple | None] = [None] * len(jobs)
        todo = deque(range(len(jobs)))
        nworkers = min(self.size, len(jobs))
        depth = 2 if len(jobs) > nworkers else 1
        inflight: dict[int, deque] = {k: deque() for k in range(nworkers)}
        started: dict[int, float] = {}  # worker -> when its head job started
        for k in range(nworkers):  # start them all, then wait for them
            self._worker(k)
        for k in range(nworkers):
            self._ensure_ready(k)

        def drop(k: int, why: str) -> None:
            q = inflight[k]
            if q:
                out[q.popleft()] = (False, why, None, math.nan, None)
            todo.extendleft(reversed(q))  # resend the rest
            q.clear()
            started.pop(k, None)
            self._workers[k].kill()
            self._workers[k] = None

        while todo or any(inflight.values()):
            for k in range(nworkers):
                while todo and len(inflight[k]) < depth:
                    i = todo.popleft()
                    try:
                        self._ensure_ready(k)
                        self._workers[k].conn.send(jobs[i])
                    except (OSError, EOFError):
                        todo.appendleft(i)
                        drop(k, "the solver process died")
                        break
                    if not inflight[k]:
                        started[k] = time.monotonic()
                    inflight[k].append(i)
            busy = [k for k in range(nworkers) if inflight[k]]
            if not busy:
                continue
            conns = {self._workers[k].conn: k for k in busy}
            left = max(0.0, min(started[k] for k in busy) + self.timeout - time.monotonic())
            for c in wait(list(conns), timeout=left):
                k = conns[c]
                try:
                    res = c.recv()
                except (EOFError, OSError):
                    drop(k, "the solver process died")
                    continue
                out[inflight[k].popleft()] = res
                if inflight[k]:
                    started[k] = time.monotonic()
            now = time.monotonic()
            for k in busy:
                if inflight[k] and now > started[k] + self.timeout:
                    self.killed += 1
                    drop(k, f"no answer within {self.timeout:g} s (killed)")
        return out  # type: ignore[return-value]

    def _ensure_ready(self, k: int) -> None:
        w = self._worker(k)
        try:
            w.wait_ready()
        except (OSError, EOFError):  # one restart, then give up
            w.kill()
            self._workers[k] = None
            self._worker(k).wait_ready()

    def close(self) -> None:
        for k, w in enumerate(self._workers):
            if w is not None:
                w.close()
                self._workers[k] = None


def independent_blocks(problem: Problem) -> tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]:
    """The finest split of the MPC problem into independent blocks: ((states, inputs), ...).

    Two variables are in one block when one equation touches both: equation i (x_i' =
    F_i) touches x_i and every state and input in F_i. The MPC's cost terms are
    diagonal (q_i u_i^2, q_i x_i^2, h_i x_i^2: each touches one variable) and U is a box
    (each bound touches one input), so neither joins blocks. Then the MPC problem of
    eq. (opt-demonstrator) is a sum of independent problems, one per block. Blocks are
    listed by their first state (input-only blocks last); one block when nothing splits.
    """
    n, m = problem.n, problem.m
    parent = list(range(n + m))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    index = {s: i for i, s in enumerate(problem.states)}
    index.update({s: n + j for j, s in enumerate(problem.inputs)})
    for i, e in enumerate(problem.f):
        for s in e.free_symbols:
            if s in index:
                parent[find(index[s])] = find(i)
    groups: dict[int, list[int]] = {}
    for v in range(n + m):
        groups.setdefault(find(v), []).append(v)
    blocks = [(tuple(v for v in g if v < n), tuple(v - n for v in g if v >= n))
              for g in groups.values()]
    blocks.sort(key=lambda blk: (blk[0][0] if blk[0] else n + blk[1][0]))
    return tuple(blocks)


class Demonstrator:
    """The MPC demonstrator of a :class:`Problem` (dynamics affine in the inputs).

    ``solver``: "auto" (fatrop, then ipopt, then ipopt multi-start), "fatrop", "ipopt"
    or "sqpmethod" (qrqp, eigen-clipped Hessian); each falls back as "auto" does.
    ``split_blocks``: one decrease row per independent block (the default), or the
    paper's single joint row (False); :meth:`query` can ask for either at one state.
    ``block_lam``: the blocks' lambda (default: lambda; a smaller one keeps the joint
    row as well, since the block rows then no longer imply it).
    """

    def __init__(self, problem: Problem, *, lam: float | None = None, solver: str = "auto",
                 timeout: float = 5.0, processes: int | None = None, split_blocks: bool = True,
                 block_lam: float | None = None):
        if problem.not_input_affine is not None:
            raise BadInput(
                f"the demonstrator needs dynamics affine in the inputs (so that U_lambda is a "
                f"polyhedron): {problem.not_input_affine}", path="$.dynamics")
        if solver not in SOLVERS:
            raise BadInput(f"unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
        lam = problem.learning.lam if lam is None else float(lam)
        if not (0 < lam <= 1):
            raise BadInput(f"lambda must lie in (0, 1], got {lam}", path="$.learning.lambda")
        if not (timeout > 0 and math.isfinite(timeout)):
            raise BadInput("the solver timeout must be a positive number of seconds")
        block_lam = lam if block_lam is None else float(block_lam)
        if not (0 < block_lam <= lam):
            raise BadInput(f"the blocks' lambda must lie in (0, lambda = {lam}], got {block_lam}")
        self.problem = problem
        self.lam = lam
        self.block_lam = block_lam
        self.solver = solver
        self.timeout = float(timeout)
        self.n, self.m = problem.n, problem.m
        self.N, self.delta = problem.mpc.horizon, problem.mpc.step
        self.blocks = independent_blocks(problem)
        self.split_blocks = bool(split_blocks)
        self._build()
        self._solvers: dict[str, object] = {}
        import os

        if processes is None:
            processes = max(1, min(2, os.cpu_count() or 1))
        # fatrop runs in killable worker processes (POSIX), see _SolverPool.
        self._processes = int(processes) if os.name == "posix" else 0
        self._pool: _SolverPool | None = None
        self.pool_error: str | None = None

    def close(self) -> None:
        """Stop the solver processes (they also stop when the demonstrator is collected
        or the interpreter exits)."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self) -> Demonstrator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # --- construction -------------------------------------------------------------------
    def _build(self) -> None:
        import casadi as ca

        p, n, m, N, h = self.problem, self.n, self.m, self.N, self.delta
        F = p.casadi_rhs
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        if p.mpc.integrator == "rk4":
            k1 = F(x, u)
            k2 = F(x + h / 2 * k1, u)
            k3 = F(x + h / 2 * k2, u)
            k4 = F(x + h * k3, u)
            step = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        else:
            step = x + h * F(x, u)
        Fd = ca.Function("Fd", [x, u], [step])
        # The plant for closed-loop runs: the continuous dynamics, RK4 at delta/4.
        hs, xs = h / 4, x
        for _ in range(4):
            k1 = F(xs, u)
            k2 = F(xs + hs / 2 * k1, u)
            k3 = F(xs + hs / 2 * k2, u)
            k4 = F(xs + hs * k3, u)
            xs = xs + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self._plant = ca.Function("plant", [x, u], [xs])
        # F(x, u) = F(x, 0) + B(x) u (affine in u, checked above).
        Fx = F(x, u)
        self._affine = ca.Function("affine", [x], [ca.substitute(Fx, u, ca.DM.zeros(m)),
                                                   ca.substitute(ca.jacobian(Fx, u), u,
                                                                 ca.DM.zeros(m))])
        # Multiple shooting, w = [x_0, u_0, x_1, u_1, ..., u_{N-1}, x_N] (stage order, as
        # fatrop's structure detection wants), g = [x_0 - p; x_{j+1} - F_delta(x_j, u_j)].
        Qp = np.array(p.mpc.stage_weights)
        Hp = np.array(p.mpc.terminal_weights)
        par = ca.SX.sym("p", n)
        xk = ca.SX.sym("x0", n)
        w, g, lbw, ubw = [xk], [xk - par], [-np.inf] * n, [np.inf] * n
        J = 0
        for j in range(N):
            uk = ca.SX.sym(f"u{j}", m)
            w.append(uk)
            lbw += list(p.input_box.lo)
            ubw += list(p.input_box.hi)
            J += ca.dot(Qp[:m] * uk, uk) + ca.dot(Qp[m:] * xk, xk)
            xn = ca.SX.sym(f"x{j + 1}", n)
            w.append(xn)
            lbw += [-np.inf] * n
            ubw += [np.inf] * n
            g.append(xn - Fd(xk, uk))
            xk = xn
        J += ca.dot(Hp * xk, xk)
        self._nlp = {"x": ca.vertcat(*w), "p": par, "f": J, "g": ca.vertcat(*g)}
        self._lbw, self._ubw = np.array(lbw), np.array(ubw)
        self._nw = len(lbw)
        self._uidx = np.concatenate([np.arange(n + j * (n + m), n + j * (n + m) + m)
                                     for j in range(N)])
        self._ng = n * (N + 1)
        # The cold guess: the equilibrium at every stage (a deterministic function of x).
        blk = np.concatenate([p.equilibrium_state, p.equilibrium_input])
        self._cold = np.concatenate([np.tile(blk, N), p.equilibrium_state])
        self._Fd = Fd

    def _nlpsol(self, name: str):
        s = self._solvers.get(name)
        if s is not None:
            return s
        import casadi as ca

        common = {"expand": True, "print_time": False, "show_eval_warnings": False}
        if name == "fatrop":
            opts = common | {"structure_detection": "auto", "equality": [True] * self._ng,
                             "fatrop.print_level": 0, "fatrop.tol": 1e-10,
                             "fatrop.max_iter": 300}
            s = ca.nlpsol("mpc_fatrop", "fatrop", self._nlp, opts)
        elif name == "ipopt":
            opts = common | {"ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-10,
                             "ipopt.max_iter": 300, "ipopt.max_wall_time": self.timeout}
            s = ca.nlpsol("mpc_ipopt", "ipopt", self._nlp, opts)
        elif name == "sqpmethod":
            opts = common | {"qpsol": "qrqp", "convexify_strategy": "eigen-clip",
                             "print_header": False, "print_iteration": False,
                             "print_status": False,  # tighter tolerances: "too small" steps
                             "qpsol_options": {"print_iter": False, "print_header": False,
                                               "error_on_fail": False}}
            s = ca.nlpsol("mpc_sqp", "sqpmethod", self._nlp, opts)
        else:  # pragma: no cover - guarded in __init__
            raise ValueError(name)
        self._solvers[name] = s
        return s

    @property
    def primary(self) -> str:
        """The first solver tried."""
        return "fatrop" if self.solver == "auto" else self.solver

    # --- solving ------------------------------------------------------------------------
    def _result(self, name: str, x: np.ndarray, ok: bool, status: str, w, f, lam_p):
        if not ok:
            return status
        if not (math.isfinite(f) and np.all(np.isfinite(w)) and np.all(np.isfinite(lam_p))):
            return status + " (non-finite output)"
        # Interior-point answers lie up to ~1e-8 outside the input bounds: clip them, so
        # that u* is in U (the box rows of U_lambda hold for u* exactly).
        w = w.copy()
        w[self._uidx] = np.clip(w[self._uidx], self._lbw[self._uidx], self._ubw[self._uidx])
        w.setflags(write=False)
        lam_p.setflags(write=False)
        return MPCSolution(x.copy(), w, f, lam_p, name, status, self.n, self.m)

    def _try(self, name: str, x: np.ndarray, guess: np.ndarray) -> MPCSolution | str:
        """One solve in this process; the solution or the solver's status string."""
        s = self._nlpsol(name)
        try:
            r = s(x0=guess, p=x, lbx=self._lbw, ubx=self._ubw, lbg=0, ubg=0)
            st = s.stats()
        except RuntimeError as exc:  # the plugin threw (e.g. a factorisation failure)
            return f"exception: {str(exc).splitlines()[-1][:120]}"
        return self._result(name, x, bool(st.get("success", False)), _status(st),
                            np.array(r["x"], float).ravel(), float(r["f"]),
                            np.array(r["lam_p"], float).ravel())

    def _first(self, X: list[np.ndarray], guesses: list[np.ndarray]) -> list[MPCSolution | str]:
        """The primary solver at every state; fatrop through the worker processes."""
        name = self.primary
        if name != "fatrop" or not self._processes:
            return [self._try(name, x, g) for x, g in zip(X, guesses)]
        if self._pool is None:
            self._pool = _SolverPool(self._nlpsol("fatrop"), (self._lbw, self._ubw),
                                     self._processes, self.timeout)
        try:
            res = self._pool.solve_many(list(zip(X, guesses)))
        except (OSError, EOFError) as exc:  # no worker process could start: run here
            self.pool_error = f"solver processes unavailable ({exc}); fatrop runs in-process"
            self._pool.close()
            self._pool, self._processes = None, 0
            return [self._try(name, x, g) for x, g in zip(X, guesses)]
        return [self._result(name, x, *r) for x, r in zip(X, res)]

    def _guesses(self, x: np.ndarray) -> list[np.ndarray]:
        """Initial guesses of the multi-start fallback: rollouts of F_delta from x under
        constant inputs (the equilibrium input, then random inputs of U), deterministic."""
        U = self.problem.input_box
        rng = np.random.default_rng(12345)
        inputs = [np.array(self.problem.equilibrium_input)]
        inputs += list(rng.uniform(U.lower, U.upper, size=(_MULTISTART - 1, self.m)))
        out = []
        for uc in inputs:
            xs, w = x, [x]
            for _ in range(self.N):
                xs = np.array(self._Fd(xs, uc), float).ravel()
                if not np.all(np.isfinite(xs)) or np.abs(xs).max() > 1e6:
                    xs = np.array(w[-1])
                w += [uc, xs]
            out.append(np.concatenate(w))
        return out

    def _finish(self, x: np.ndarray, guess: np.ndarray, first: MPCSolution | str) -> MPCSolution:
        """The fallbacks after the primary solver: ipopt from the same guess, then ipopt
        from several guesses (the cheapest local optimum wins); SolveFailure if none."""
        if isinstance(first, MPCSolution):
            return first
        tried = [f"{self.primary}: {first}"]
        if self.primary != "ipopt":
            sol = self._try("ipopt", x, guess)
            if isinstance(sol, MPCSolution):
                return sol
            tried.append(f"ipopt: {sol}")
        best = None
        for g in [self._cold] + self._guesses(x):
            sol = self._try("ipopt", x, g)
            if isinstance(sol, MPCSolution) and (best is None or sol.value < best.value):
                best = sol
        if best is not None:
            return MPCSolution(x.copy(), best.w, best.value, best.lam_p, "ipopt-multistart",
                               best.status, self.n, self.m)
        tried.append(f"ipopt multi-start ({_MULTISTART + 1} guesses): no convergence")
        raise SolveFailure(f"the MPC did not converge at x = {_fmt(x)} ({'; '.join(tried)})",
                           state=x.copy(), status=tried[0])

    def _solve(self, x: np.ndarray, guess: np.ndarray | None = None) -> MPCSolution:
        guess = self._cold if guess is None else guess
        return self._finish(x, guess, self._first([x], [guess])[0])

    def _state(self, x) -> np.ndarray:
        x = np.asarray(x, float).ravel()
        if x.shape != (self.n,):
            raise BadInput(f"a state needs {self.n} entries, got {x.size}")
        if not np.all(np.isfinite(x)):
            raise BadInput(f"the state {_fmt(x)} is not finite")
        return x

    def _vdot(self, x: np.ndarray, grad: np.ndarray, u: np.ndarray):
        """(gradV . F(x, u), a, c) with gradV . F(x, v) = c + a . v for every v (F affine)."""
        f0, B = (np.array(v, float) for v in self._affine(x))
        a = grad @ B  # (m,)
        c = float(grad @ f0.ravel())
        return c + float(a @ u), a, c

    def _demonstration(self, sol: MPCSolution, split: bool | None = None) -> Demonstration:
        x = sol.x
        u_star, grad = sol.u_star, sol.grad
        vdot, a, c = self._vdot(x, grad, u_star)
        if not vdot < 0:
            where = " (x is in G)" if self.problem.goal_set.contains(x) else ""
            raise NoDecrease(
                f"assumption D2 fails at x = {_fmt(x)}{where}: gradV*.F(x, u*) = {vdot:.3g} >= 0"
                f" (V* = {sol.value:.6g}, solver {sol.solver})", state=x.copy(),
                status=sol.status, u_star=u_star, value=sol.value, grad=grad, vdot=vdot)
        split = self.split_blocks if split is None else bool(split)
        A, b = self._with_box(*self._decrease_rows(x, grad, u_star, a, c, vdot, split))
        x = x.copy()
        for arr in (x, u_star, grad, A, b):
            arr.setflags(write=False)
        return Demonstration(x, u_star, sol.value, grad, A, b, self.lam, sol.solver,
                             sol.status, vdot, sol.w)

    def _with_box(self, D: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """U_lambda's rows: the decrease rows, then u <= hi and -u <= -lo."""
        U, m = self.problem.input_box, self.m
        return (np.vstack([D, np.eye(m), -np.eye(m)]),
                np.concatenate([beta, U.upper, -U.lower]))

    def joint_rows(self, d: Demonstration) -> tuple[np.ndarray, np.ndarray]:
        """(A, b) of U_lambda(x) at a demonstration with the paper's joint decrease row
        (what query(x, split=False) gives, without solving the MPC again)."""
        vdot, a, c = self._vdot(d.x, d.grad, d.u_star)
        return self._with_box(*self._decrease_rows(d.x, d.grad, d.u_star, a, c, vdot, False))

    def _decrease_rows(self, x, grad, u_star, a, c: float, vdot: float, split: bool):
        """The decrease rows (k, m) and right-hand sides (k,) of U_lambda(x), unit normals.

        The joint row of eq. (U-extraction) is gradV*.F(x, u) <= lambda gradV*.F(x, u*),
        i.e. a.u <= lambda vdot - c. Where the problem splits into independent blocks
        B_1..B_l (:func:`independent_blocks`), the MPC problem of eq. (opt-demonstrator)
        is a sum of problems over disjoint variables, so V*(x) = sum_k V*_k(x_k), u* =
        (u*_1, ..., u*_l) with u*_k the block's own MPC input, grad V* restricted to B_k is
        grad V*_k, and gradV*.F(x, u) = sum_k gradV*_k.F_k(x_k, u_k) =: sum_k vdot_k(u_k).
        Block row k is vdot_k(u_k) <= lambda vdot_k(u*_k), i.e. eq. (U-extraction) for the
        block's own MPC; u* satisfies it with any lambda <= 1 when vdot_k(u*_k) <= 0, and
        the sum of the block rows is the joint row, so the block rows imply it: a
        policy compatible with them is compatible in the paper's sense, and the MPC
        (each block's demonstrator) stays compatible (Theorem 1's premise). A block
        whose own vdot_k(u*_k) is not negative (its MPC does not decrease its own V*_k
        here), whose inputs do not enter (a_k = 0: nothing to learn from), or that has
        no states gets no row of its own; then the joint row is kept as well.
        """
        rows, rhs = [], []
        joint = not split or len(self.blocks) == 1 or self.block_lam < self.lam
        norm_a = float(np.linalg.norm(a))
        if not joint:
            f0 = np.array(self._affine(x)[0], float).ravel()
            for states, inputs in self.blocks:
                if not states or not inputs:
                    joint = True
                    continue
                ak = np.zeros_like(a)
                ak[list(inputs)] = a[list(inputs)]
                # c_k = grad_k . F_k(x_k, 0): the joint c split by the block's states
                ck = float(grad[list(states)] @ f0[list(states)])
                vk = ck + float(ak @ u_star)
                scale = float(np.linalg.norm(ak))
                if not vk < 0 or not scale > 1e-9 * max(1.0, norm_a):
                    joint = True
                    continue
                rows.append(ak / scale)
                rhs.append((self.block_lam * vk - ck) / scale)
        if joint:
            beta = self.lam * vdot - c
            if norm_a > 0:
                rows.insert(0, a / norm_a)
                rhs.insert(0, beta / norm_a)
            else:
                rows.insert(0, a)
                rhs.insert(0, beta)
        return np.array(rows).reshape(-1, self.m), np.array(rhs, float)

    def _shift(self, w: np.ndarray) -> np.ndarray:
        """A solution shifted by one stage (the last input and state repeated)."""
        blk = self.n + self.m
        return np.concatenate([w[blk:], w[-blk:]])

    def _guess(self, warm) -> np.ndarray | None:
        if warm is None:
            return None
        if isinstance(warm, (Demonstration, MPCSolution)):
            return None if warm.w is None else self._shift(warm.w)
        guess = np.asarray(warm, float).ravel()
        if guess.shape != (self._nw,) or not np.all(np.isfinite(guess)):
            raise BadInput(f"a warm start needs {self._nw} finite entries, got {guess.size}")
        return guess

    # --- public API ---------------------------------------------------------------------
    def solve(self, x, *, warm=None) -> MPCSolution:
        """The MPC at x (n,): plan, V*(x) and grad V*(x), no D2 check. Raises SolveFailure."""
        return self._solve(self._state(x), self._guess(warm))

    def query(self, x, *, warm=None, split: bool | None = None) -> Demonstration:
        """u*, V*, grad V* and U_lambda(x) at a state x (n,).

        ``warm``: a Demonstration or MPCSolution at the previous state of a run (its plan
        is shifted by one stage), or a full primal guess (nw,); cold (the equilibrium
        guess at every stage) if None. Raises :class:`SolveFailure` if the MPC does not
        converge, :class:`NoDecrease` if gradV.F(x, u*) >= 0 (both DemonstratorFailure).
        """
        return self._demonstration(self.solve(x, warm=warm), split)

    def optimal_inputs(self, x) -> tuple[np.ndarray, float]:
        """(u* (m,), V*(x)) without U_lambda (no D2 check): the regression baseline's path."""
        sol = self.solve(x)
        return sol.u_star, sol.value

    def solve_batch(self, X) -> list[MPCSolution | SolveFailure]:
        """solve() at every row of X (B, n), cold; failures are returned, not raised.

        With fatrop the solves are shared by the worker processes (2 on 2 cores, each
        solve's success flag checked); the fallbacks then run here for the failures.
        """
        X = np.atleast_2d(np.asarray(X, float))
        if X.ndim != 2 or X.shape[1] != self.n:
            raise BadInput(f"states need {self.n} columns, got shape {X.shape}")
        xs = [self._state(x) for x in X]
        first = self._first(xs, [self._cold] * len(xs))
        out: list[MPCSolution | SolveFailure] = []
        for x, f in zip(xs, first):
            try:
                out.append(self._finish(x, self._cold, f))
            except SolveFailure as exc:
                out.append(exc)
        return out

    def query_batch(self, X) -> list[Demonstration | DemonstratorFailure]:
        """query() at every row of X (B, n), cold, through :meth:`solve_batch`."""
        out: list[Demonstration | DemonstratorFailure] = []
        for sol in self.solve_batch(X):
            if isinstance(sol, DemonstratorFailure):
                out.append(sol)
                continue
            try:
                out.append(self._demonstration(sol))
            except NoDecrease as exc:
                out.append(exc)
        return out

    @property
    def default_steps(self) -> int:
        """MPC steps within the problem's horizon T: ceil(T / delta)."""
        return int(math.ceil(self.problem.horizon / self.delta - 1e-9))

    def trajectory(self, x0, *, steps: int | None = None, until_goal: bool = True,
                   warm: bool = False) -> MPCTrace:
        """The closed-loop MPC run from x0 (n,): u* held for delta on the continuous plant
        (RK4 at delta/4), for ``steps`` MPC steps (default ceil(T / delta)), stopping at a
        state in G (if ``until_goal``); leaving X is recorded, not a stop. V* is solved at every state of the
        run, the last included. Cold solves unless ``warm`` (see the module note: warm
        starts turned the car round from corners of I). Raises SolveFailure if a solve
        fails; a state where D2 fails is recorded (vdots >= 0), not raised."""
        run = self._runs(np.asarray(x0, float)[None, :], steps, until_goal, warm)[0]
        if isinstance(run, SolveFailure):
            raise run
        return run

    def trajectories(self, X0, *, steps: int | None = None,
                     until_goal: bool = True) -> list[MPCTrace | SolveFailure]:
        """trajectory() from every row of X0 (B, n), cold. The runs advance in lock-step so
        that each step's solves go through :meth:`solve_batch` (threaded). A run whose
        solve fails is returned as its SolveFailure."""
        return self._runs(np.atleast_2d(np.asarray(X0, float)), steps, until_goal, False)

    def _runs(self, X0, steps, until_goal, warm) -> list[MPCTrace | SolveFailure]:
        steps = self.default_steps if steps is None else int(steps)
        if steps < 0:
            raise BadInput("steps must be non-negative")
        P = self.problem
        runs = [{"xs": [self._state(x)], "us": [], "vs": [], "gs": [], "ds": [], "stop": None,
                 "err": None, "w": None} for x in X0]
        active = list(range(len(runs)))
        while active:
            X = np.array([runs[i]["xs"][-1] for i in active])
            if warm:
                sols = []
                for i, x in zip(active, X):
                    prev = runs[i]["w"]
                    try:
                        sols.append(self._solve(x, None if prev is None else self._shift(prev)))
                    except SolveFailure as exc:
                        sols.append(exc)
            else:
                sols = self.solve_batch(X)
            nxt = []
            for i, x, sol in zip(active, X, sols):
                r = runs[i]
                if isinstance(sol, SolveFailure):
                    r["err"] = sol
                    continue
                u = sol.u_star
                r["w"] = sol.w
                r["vs"].append(sol.value)
                r["gs"].append(sol.grad)
                r["ds"].append(self._vdot(x, sol.grad, u)[0])
                if until_goal and P.goal_set.contains(x):
                    r["stop"] = "goal"
                elif not np.all(np.abs(x) < _DIVERGED):
                    r["stop"] = "diverged"
                elif len(r["us"]) >= steps:
                    r["stop"] = "steps"
                else:
                    r["us"].append(u)
                    r["xs"].append(np.array(self._plant(x, u), float).ravel())
                    nxt.append(i)
            active = nxt
        out: list[MPCTrace | SolveFailure] = []
        for r in runs:
            if r["err"] is not None:
                out.append(r["err"])
                continue
            xs = np.array(r["xs"])
            out.append(MPCTrace(xs, np.array(r["us"], float).reshape(-1, self.m),
                                np.array(r["vs"]), bool(P.goal_set.contains(xs[-1])),
                                np.array(r["gs"]), np.array(r["ds"]), r["stop"], self.delta,
                                bool(not np.all(P.domain.contains(xs)))))
        return out


def check_points(problem: Problem, samples: int, seed: int,
                 max_corners: int = 256) -> tuple[np.ndarray, list[str]]:
    """The health check's initial states: the corners of I (warm starts failed there; all
    2^n of them, or ``max_corners`` distinct random ones when 2^n is larger), then
    ``samples`` uniform states of I. Returns (X (k, n), labels)."""
    I = problem.initial_set
    rng = np.random.default_rng(seed)
    if 2 ** problem.n <= max_corners:
        corners = I.corners()
    else:
        bits = np.unique(rng.integers(0, 2, size=(4 * max_corners, problem.n)), axis=0)
        bits = bits[rng.permutation(len(bits))[:max_corners]]
        corners = np.where(bits == 1, I.upper, I.lower)
    X = np.vstack([corners, I.sample(rng, samples)])
    labels = [f"corner {i}" for i in range(len(corners))] + [f"random {i}" for i in range(samples)]
    return X, labels


__all__: Sequence[str] = ("Demonstration", "Demonstrator", "MPCSolution", "MPCTrace",
                          "NoDecrease", "SolveFailure", "check_points", "independent_blocks")
