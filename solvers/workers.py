"""Child processes whose every wait is bounded, and which are killed, never left behind.

``multiprocessing.Pool`` is not enough for a verdict path: when a worker dies (a
segfault in native code, SIGKILL) the pool replaces it and silently drops its task,
so ``AsyncResult.get()`` without a timeout waits forever; a stopped worker (SIGSTOP)
ignores ``terminate()``'s SIGTERM, so ``pool.join()`` waits forever too.

:class:`Workers` runs tasks ``fn(*args)`` (``fn`` a module-level function) in ``n``
processes, one pipe each. :meth:`Workers.wait` returns the next finished task within a
timeout, or raises :class:`WorkerLost` (the process died: its exit code or signal
named) or :class:`WorkerTimeout`; :meth:`Workers.close` SIGKILLs every process (a
stopped one included) and reaps it.

:func:`call_isolated` runs one call in a persistent child (started on first use with
the fork start method where available, and reused: a small query pays a pipe round
trip, not a process start), so that a crash of native code in it cannot take the
caller down. It is restarted after a crash or a timeout.
"""

from __future__ import annotations

import atexit
import multiprocessing
import os
import signal
import time
from multiprocessing.connection import wait as wait_ready


class WorkerLost(RuntimeError):
    """A worker process died (crashed, or was killed) before answering."""


class WorkerTimeout(TimeoutError):
    """No worker answered within the time allowed."""


class WorkerError(RuntimeError):
    """The task raised in the worker (its type and message, as text)."""


def context():
    """fork where the platform has it (cheap, inherits the loaded modules), else spawn."""
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if "fork" in methods else "spawn")


def describe_exit(code: int | None) -> str:
    """'killed by SIGSEGV' / 'exit code 3' / 'still running'."""
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _serve(conn, initializer, initargs, own_group: bool) -> None:
    """A worker's loop: (tag, fn, args) in, (tag, 'ok'|'error', value) out; None or EOF
    ends it."""
    if own_group:
        os.setpgid(0, 0)  # its own children share the group: one killpg ends them all
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    if initializer is not None:
        try:
            initializer(*initargs)
        except BaseException as exc:  # reported with the first task
            failed = f"initialising the worker: {type(exc).__name__}: {exc}"
        else:
            failed = None
    else:
        failed = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        tag, fn, args = msg
        if failed is not None:
            out = (tag, "error", failed)
        else:
            try:
                out = (tag, "ok", fn(*args))
            except BaseException as exc:  # every failure goes back to the parent
                out = (tag, "error", f"{type(exc).__name__}: {exc}")
        try:
            conn.send(out)
        except (BrokenPipeError, EOFError, OSError):
            return
        except Exception as exc:  # the result does not pickle
            conn.send((tag, "error", f"the result could not be sent: {exc}"))


class Workers:
    """``n`` worker processes, each running ``initializer(*initargs)`` once, then tasks.

    ``daemon``: the usual multiprocessing flag (a daemonic process may not start
    processes of its own); ``own_group``: each worker leads a new process group, and
    :meth:`close` kills the group (the worker's own children too). ``what`` names the
    workers in error messages."""

    def __init__(self, n: int, initializer=None, initargs: tuple = (), *, daemon: bool = True,
                 own_group: bool = False, what: str = "worker"):
        if n < 1:
            raise ValueError("at least one worker")
        self.what = what
        self.own_group = own_group
        ctx = context()
        self._procs, self._conns = [], []
        self._busy: dict[int, object] = {}  # worker index -> task tag
        try:
            for _ in range(n):
                mine, theirs = ctx.Pipe(duplex=True)
                p = ctx.Process(target=_serve, args=(theirs, initializer, initargs, own_group),
                                daemon=daemon)
                p.start()
                theirs.close()
                if own_group:
                    try:  # also from this side: no window where a kill misses it
                        os.setpgid(p.pid, p.pid)
                    except OSError:
                        pass
                self._procs.append(p)
                self._conns.append(mine)
        except BaseException:
            self.close()
            raise
        self._owner = os.getpid()

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def size(self) -> int:
        return len(self._procs)

    @property
    def idle(self) -> int:
        return len(self._procs) - len(self._busy)

    @property
    def busy(self) -> int:
        return len(self._busy)

    def pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    def submit(self, fn, args: tuple = (), tag=None) -> None:
        """Give ``fn(*args)`` to an idle worker (ValueError if none is idle)."""
        free = [i for i in range(len(self._procs)) if i not in self._busy]
        if not free:
            raise ValueError("no idle worker")
        i = free[0]
        try:
            self._conns[i].send((tag, fn, args))
        except (BrokenPipeError, EOFError, OSError):
            self._procs[i].join(1.0)
            raise WorkerLost(f"a {self.what} process died "
                             f"({describe_exit(self._procs[i].exitcode)})") from None
        self._busy[i] = tag

    def wait(self, timeout: float):
        """(tag, result) of the next task to finish within ``timeout`` seconds.

        Raises WorkerTimeout (no task finished in time; the tasks stay running),
        WorkerLost (a busy worker died) or WorkerError (the task raised)."""
        if not self._busy:
            raise ValueError("no task is running")
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            busy = list(self._busy)
            ready = wait_ready([self._conns[i] for i in busy] + [self._procs[i].sentinel
                                                                  for i in busy],
                               timeout=max(0.0, deadline - time.monotonic()))
            if not ready:
                raise WorkerTimeout(f"no {self.what} process answered within {timeout:g} s")
            for i in busy:
                conn, proc = self._conns[i], self._procs[i]
                if conn in ready or proc.sentinel in ready:
                    try:
                        has = conn.poll()
                    except (EOFError, OSError):
                        has = False
                    if not has:
                        if proc.sentinel in ready or not proc.is_alive():
                            proc.join(1.0)
                            raise WorkerLost(f"a {self.what} process died "
                                             f"({describe_exit(proc.exitcode)})")
                        continue
                    try:
                        tag, kind, value = conn.recv()
                    except (EOFError, OSError):
                        proc.join(1.0)
                        raise WorkerLost(f"a {self.what} process died "
                                         f"({describe_exit(proc.exitcode)})") from None
                    del self._busy[i]
                    if kind == "error":
                        raise WorkerError(f"in a {self.what} process: {value}")
                    return tag, value
            if time.monotonic() >= deadline:
                raise WorkerTimeout(f"no {self.what} process answered within {timeout:g} s")

    def close(self) -> None:
        """Kill every worker (SIGKILL ends a stopped process too) and reap it."""
        if getattr(self, "_owner", os.getpid()) != os.getpid():
            return  # a copy inherited by a forked child: the processes are not ours
        for p in self._procs:
            if p.pid is None:
                continue
            if self.own_group:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except OSError:
                    pass
            if p.is_alive():
                p.kill()
        for p in self._procs:
            if p.pid is not None:
                p.join(5.0)
        for c in self._conns:
            c.close()
        self._procs, self._conns, self._busy = [], [], {}


# --- one persistent isolated child ---------------------------------------------------------

_ISOLATED: dict[int, Workers] = {}  # the caller's pid -> its child (a fork copies the dict)


def _isolated() -> Workers:
    w = _ISOLATED.get(os.getpid())
    if w is None or not w._procs[0].is_alive():
        if w is not None:
            w.close()
        # not daemonic: the child may start worker processes of its own (the codac
        # backend's pool); its own process group, so that killing it kills them too
        w = Workers(1, daemon=False, own_group=True, what="solver")
        _ISOLATED[os.getpid()] = w
    return w


def shutdown_isolated() -> None:
    """Kill this process's isolated child, if any (the next call starts a new one)."""
    w = _ISOLATED.pop(os.getpid(), None)
    if w is not None:
        w.close()


atexit.register(shutdown_isolated)


def call_isolated(fn, args: tuple, timeout: float, what: str = "solver"):
    """``fn(*args)`` in this process's persistent isolated child; its (picklable) result.

    Raises WorkerTimeout after ``timeout`` seconds, WorkerLost if the child died (a
    segfault), WorkerError if ``fn`` raised. After a timeout, a death or an interrupt
    the child is killed (with its own children) and the next call starts a new one."""
    w = _isolated()
    w.what = what  # names the process in the errors: "a codac process died (...)"
    try:
        w.submit(fn, args)
        _, value = w.wait(timeout)
    except WorkerError:
        raise  # the child is fine: keep it
    except BaseException:
        shutdown_isolated()
        raise
    return value


__all__ = ["WorkerError", "WorkerLost", "WorkerTimeout", "Workers", "call_isolated",
           "context", "describe_exit", "shutdown_isolated"]
