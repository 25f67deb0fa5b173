"""Independent cells of a proof, run on a local process pool or on Dask distributed.

A proof over a cover of I is many independent cells (a part of I to cover, a chunk of
leaves to integrate again). :func:`cells_executor` runs them behind one interface::

    with cells_executor(scheduler=None, workers=None, setup=Setup(init, (policy, order)),
                        what="reach worker") as ex:
        for k, result in ex.map_unordered(fn, items, timeout=seconds):
            results[k] = result

``fn`` and ``setup.fn`` are module-level functions (a worker imports them by name);
``items`` are argument tuples; ``map_unordered`` yields ``(k, fn(*items[k]))`` as cells
finish, and the caller assembles the results by ``k``, so nothing depends on where or
in which order the cells ran. ``timeout`` (seconds, or a function giving them, read
before each wait) bounds the wait for the next result. ``ex.size`` is how many cells
run at once, which callers use to size their partition (so the cover a proof builds
depends on ``workers`` or the cluster's size, never on the executor).

Where the cells run:

- locally (``scheduler`` None): ``workers`` processes of
  :class:`fpl_verify.solvers.workers.Workers` (default: the cores, at most 4), each
  running ``setup`` once; a daemonic process (which may not start processes) runs the
  cells itself, one after another.
- on Dask distributed (``scheduler`` "tcp://host:8786"; without one, the address of
  the innermost :func:`using_scheduler` block, which ``fpl-verify check`` and
  ``recheck`` open for ``--scheduler``, else FPL_VERIFY_SCHEDULER): the scheduler's
  workers. What
  travels to them: ``fn`` and ``setup.fn`` by name; the setup's arguments, a
  :class:`~fpl_verify.basis.Policy` among them as its file form (problem embedded),
  rebuilt on the worker by the file parser and refused unless the rebuilt policy has
  the client's sha256; the items (boxes, settings: numbers and fpl_verify
  dataclasses). Before any cell, every worker must import this fpl_verify and run the
  same version and code as the client (:func:`identity`), else the run is refused.
  Each worker process runs the setup once per executor and one cell at a time (a lock:
  the integrator keeps its closed loop per process, and codac's rounding mode is per
  thread), so start workers with ``--nthreads 1`` and as many processes as cores.

Failures: the exceptions of :mod:`fpl_verify.solvers.workers`, so callers treat both
executors alike: WorkerTimeout (no result in time), WorkerLost (a worker died; on Dask,
when the scheduler gives a cell up after its workers died running it), WorkerError (a
cell raised; its type and message). :class:`ClusterError` (a SolverFailure, exit 4):
the scheduler cannot be reached, has no workers, or its workers cannot import
fpl_verify or run another version. A malformed address is BadInput (exit 3), from
:func:`scheduler_address`. On any exit (Ctrl-C included) the Dask futures still
pending are cancelled and the local processes killed.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import logging
import os
import re
import threading
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import BadInput, SolverFailure

ENV = "FPL_VERIFY_SCHEDULER"
CONNECT_TIMEOUT = 10.0  # seconds to reach the scheduler, and to see a first worker there

_ADDRESS = re.compile(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]{0,252}))"
                      r":([0-9]{1,5})")


def scheduler_address(option: str | None) -> str | None:
    """The Dask scheduler to use: ``option`` (--scheduler), else the environment variable
    FPL_VERIFY_SCHEDULER, else None (the local pool). BadInput if it is not of the form
    tcp://HOST:PORT (or tls://), naming where it came from."""
    source, text = ("--scheduler", option) if option is not None else (ENV, os.environ.get(ENV))
    if text is None or (source == ENV and not text.strip()):
        return None
    m = _ADDRESS.fullmatch(text.strip())
    if m is None or not 1 <= int(m.group(3)) <= 65535:
        shown = text if len(text) <= 80 else text[:77] + "..."
        raise BadInput(f"{source}: {shown!r} is not a Dask scheduler address "
                       "(expected tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786)")
    return m.group(0)


_SCHEDULER: contextvars.ContextVar[str | None] = contextvars.ContextVar("fpl_verify_scheduler",
                                                                       default=None)


@contextlib.contextmanager
def using_scheduler(address: str | None):
    """Inside the block, :func:`cells_executor` without a ``scheduler`` uses ``address``
    (None: the environment variable, else local processes). The commands wrap their
    work in it, so every prover below them (reach, recheck, a composite proof) runs its
    cells there without the address passed down through each layer."""
    token = _SCHEDULER.set(address)
    try:
        yield
    finally:
        _SCHEDULER.reset(token)


def current_scheduler() -> str | None:
    """The scheduler :func:`cells_executor` uses when given none: the one of the
    innermost :func:`using_scheduler` block, else FPL_VERIFY_SCHEDULER, else None."""
    return _SCHEDULER.get() or scheduler_address(None)


class ClusterError(SolverFailure):
    """The Dask cluster cannot run the cells (unreachable, no workers, wrong install)."""


class VersionMismatch(RuntimeError):
    """A worker runs other fpl_verify code than the client, or rebuilt another policy."""


@dataclass(frozen=True)
class Setup:
    """``fn(*args)``, run once in each worker process before its first cell."""

    fn: Callable
    args: tuple = ()


# --- what identifies the code a worker runs ------------------------------------------------

_IDENTITY: list[str] = []


def identity() -> str:
    """"fpl_verify VERSION, code SHA": the version and a sha256 of every .py file of the
    installed package (fpl_verify and fpl_verify.solvers), so that two installs of one
    version with different code are told apart."""
    if _IDENTITY:
        return _IDENTITY[0]
    import fpl_verify
    import fpl_verify.solvers

    files: dict[str, Path] = {}
    for prefix, mod in (("fpl_verify", fpl_verify), ("fpl_verify/solvers", fpl_verify.solvers)):
        root = Path(mod.__file__).resolve().parent
        for p in root.rglob("*.py"):
            if "__pycache__" not in p.parts:
                files[f"{prefix}/{p.relative_to(root).as_posix()}"] = p
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(name.encode() + b"\0" + files[name].read_bytes() + b"\0")
    _IDENTITY.append(f"fpl_verify {fpl_verify.__version__}, code {h.hexdigest()[:16]}")
    return _IDENTITY[0]


# --- a policy on its way to a worker -------------------------------------------------------


@dataclass(frozen=True)
class PolicyFile:
    """A policy in its file form (problem embedded) and the sha256 of that form."""

    data: dict
    sha256: str


def ship(value):
    """What a setup argument travels as: a Policy as its PolicyFile (checked here to
    rebuild to the same closed loop), anything else as itself."""
    from ..basis import Policy

    if not isinstance(value, Policy):
        return value
    from ..files import policy_from_dict, policy_to_dict, sha256_json

    data = policy_to_dict(value)
    back = policy_from_dict(data)
    same = (back.problem.states == value.problem.states and back.problem.inputs ==
            value.problem.inputs and tuple(back.problem.f) == tuple(value.problem.f)
            and tuple(back.raw_expressions()) == tuple(value.raw_expressions())
            and back.problem.input_box == value.problem.input_box)
    if not same:
        raise ClusterError("the policy does not rebuild to the same closed loop from its file "
                           "form, so it cannot be sent to Dask workers; run without --scheduler")
    return PolicyFile(data, sha256_json(data))


def unship(value):
    """On the worker: a PolicyFile back to a Policy (VersionMismatch unless the rebuilt
    policy's file form has the client's sha256)."""
    if not isinstance(value, PolicyFile):
        return value
    from ..files import policy_from_dict, policy_to_dict, sha256_json

    policy = policy_from_dict(value.data)
    got = sha256_json(policy_to_dict(policy))
    if got != value.sha256:
        raise VersionMismatch(f"the policy rebuilt on the worker has sha256 {got[:12]}..., the "
                              f"client's {value.sha256[:12]}...: refused")
    return policy


# --- the executors -------------------------------------------------------------------------


def _seconds(timeout) -> float | None:
    if timeout is None:
        return None
    return float(timeout() if callable(timeout) else timeout)


def _one_line(text: str, limit: int = 300) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


class LocalCells:
    """Cells on local worker processes (started per map, at most one per item)."""

    def __init__(self, workers: int | None, setup: Setup | None, what: str):
        import multiprocessing

        self.size = max(1, int(workers or min(4, os.cpu_count() or 1)))
        self.setup = setup
        self.what = what
        self.inline = multiprocessing.current_process().daemon
        self.where = ("this process (a daemonic process starts no workers)" if self.inline
                      else f"{self.size} local process{'es' if self.size > 1 else ''}")
        self._pool = None
        self._set_up = False

    def map_unordered(self, fn: Callable, items: Sequence[tuple], *, timeout=None
                      ) -> Iterator[tuple[int, object]]:
        from ..solvers.workers import Workers, WorkerTimeout

        items = [tuple(a) for a in items]
        if not items:
            return
        if self.inline:
            if not self._set_up and self.setup is not None:
                self.setup.fn(*self.setup.args)
                self._set_up = True
            for k, a in enumerate(items):
                left = _seconds(timeout)
                if left is not None and left <= 0:
                    raise WorkerTimeout(f"no {self.what} answered in time")
                yield k, fn(*a)
            return
        setup = self.setup or Setup(None)
        self._pool = pool = Workers(min(self.size, len(items)), setup.fn, setup.args,
                                    what=self.what)
        try:
            done = sent = 0
            while done < len(items):
                while pool.idle and sent < len(items):
                    pool.submit(fn, items[sent], tag=sent)
                    sent += 1
                left = _seconds(timeout)
                k, value = pool.wait(3600.0 * 24 if left is None else left)
                done += 1
                yield k, value
        finally:
            self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None


_CELL_LOCK = threading.Lock()
_CELL_SETUP: list = [None]  # the key of the setup this worker process last ran


def dask_cell(expected: str, key: str, setup_fn, setup_args: tuple, fn, args: tuple):
    """One cell on a Dask worker: the identity check, the setup (once per key and
    process), then ``fn(*args)``; one cell at a time per process."""
    with _CELL_LOCK:
        mine = identity()
        if mine != expected:
            raise VersionMismatch(f"this worker runs {mine}, the client {expected}: refused")
        if _CELL_SETUP[0] != key:
            _CELL_SETUP[0] = None
            if setup_fn is not None:
                setup_fn(*[unship(a) for a in setup_args])
            _CELL_SETUP[0] = key
        return fn(*args)


def _probe():
    """A function that travels by value (defined inside a function, cloudpickle copies
    it): it runs on a worker without fpl_verify too, and says what it found."""

    def probe():
        import importlib
        import sys

        try:
            mod = importlib.import_module("fpl_verify.proving.cluster")
            return ("ok", mod.identity(), sys.executable)
        except BaseException as exc:  # noqa: B036 -- reported, not raised
            return ("missing", f"{type(exc).__name__}: {exc}", sys.executable)

    return probe


def _import_distributed():
    try:
        import distributed
    except ImportError as exc:  # a dependency, but an install may lack it
        raise ClusterError(f"--scheduler needs the package distributed ({exc}); "
                           "pip install distributed") from None
    if os.environ.get("FPL_VERIFY_DEBUG") != "1":
        # its warnings (reconnecting, a worker restarted) would break the one-line errors
        for name in ("distributed", "tornado"):
            logging.getLogger(name).setLevel(logging.CRITICAL)
    return distributed


class DaskCells:
    """Cells on the workers of a Dask distributed scheduler."""

    def __init__(self, address: str, workers: int | None, setup: Setup | None, what: str,
                 connect_timeout: float = CONNECT_TIMEOUT):
        distributed = _import_distributed()
        self.distributed = distributed
        self.address = address
        self.what = what
        self.setup = setup
        self.key = uuid.uuid4().hex
        self._futures: list = []
        try:
            self.client = distributed.Client(address, timeout=connect_timeout,
                                             set_as_default=False)
        except Exception as exc:  # OSError, TimeoutError; a tls:// address without keys
            raise ClusterError(f"cannot reach the Dask scheduler at {address} within "
                               f"{connect_timeout:g} s ({_one_line(exc, 120)})") from None
        try:
            try:
                self.client.wait_for_workers(1, timeout=connect_timeout)
            except (OSError, TimeoutError):
                raise ClusterError(f"the Dask scheduler at {address} has no workers after "
                                   f"{connect_timeout:g} s (start some: dask worker {address} "
                                   "--nthreads 1)") from None
            self.ident = identity()
            self._check_workers()
            count = len(self.client.nthreads())
            self.size = max(1, int(workers or count))
            self.where = f"the Dask scheduler {address} ({count} worker{'s' * (count != 1)})"
            self.shipped = (tuple(ship(a) for a in setup.args) if setup is not None else ())
        except BaseException:
            self.close()
            raise

    def _check_workers(self) -> None:
        try:
            answers = self.client.run(_probe(), on_error="return")
        except Exception as exc:
            raise ClusterError(f"the Dask workers at {self.address} could not be asked for "
                               f"their fpl_verify: {_one_line(exc)}") from None
        for worker, a in sorted(answers.items()):
            if isinstance(a, BaseException) or not isinstance(a, tuple) or a[0] != "ok":
                why = _one_line(a if isinstance(a, BaseException) or not isinstance(a, tuple)
                                else a[1], 160)
                raise ClusterError(f"the Dask worker {worker} cannot import fpl_verify ({why}): "
                                   "install fpl-verify on every worker machine and start "
                                   "`dask worker` from that environment")
            if a[1] != self.ident:
                raise ClusterError(f"version mismatch: the Dask worker {worker} runs {a[1]}, "
                                   f"this client {self.ident}: refused (install the same "
                                   "fpl-verify on every machine)")

    def map_unordered(self, fn: Callable, items: Sequence[tuple], *, timeout=None
                      ) -> Iterator[tuple[int, object]]:
        from ..solvers.workers import WorkerError, WorkerLost, WorkerTimeout

        d = self.distributed
        setup_fn = self.setup.fn if self.setup is not None else None
        run = uuid.uuid4().hex[:12]
        futures = [self.client.submit(dask_cell, self.ident, self.key, setup_fn, self.shipped,
                                      fn, tuple(a), key=f"fpl-verify-{run}-{k}", pure=False)
                   for k, a in enumerate(items)]
        self._futures.extend(futures)
        index = {f.key: k for k, f in enumerate(futures)}
        pending = set(futures)
        try:
            while pending:
                left = _seconds(timeout)
                try:
                    with self.client.as_current():  # wait() takes the current client
                        done, pending = d.wait(pending, timeout=None if left is None else
                                               max(0.0, left), return_when="FIRST_COMPLETED")
                except TimeoutError:
                    raise WorkerTimeout(f"no {self.what} on the Dask cluster answered within "
                                        f"{left:g} s") from None
                for f in sorted(done, key=lambda f: index[f.key]):
                    if f.status == "error":
                        exc = f.exception()
                        if isinstance(exc, d.KilledWorker):
                            last = getattr(exc, "last_worker", None)
                            where = getattr(last, "address", None) or last or "?"
                            raise WorkerLost(f"a {self.what} on the Dask cluster died running "
                                             f"a cell (the scheduler gave it up; last worker "
                                             f"{where})")
                        raise WorkerError(f"in a {self.what} on the Dask cluster: "
                                          f"{type(exc).__name__}: {_one_line(exc)}")
                    if f.status != "finished":
                        raise WorkerLost(f"a cell on the Dask cluster was {f.status} (the "
                                         "scheduler lost it)")
                    yield index[f.key], f.result()
                    f.release()
        finally:
            self._cancel(list(pending))

    def _cancel(self, futures) -> None:
        if futures:
            try:
                self.client.cancel(futures, force=True)
            except Exception:  # the scheduler may be gone: nothing left to cancel then
                pass

    def close(self) -> None:
        client = getattr(self, "client", None)
        if client is None:
            return
        self._cancel([f for f in self._futures if not f.done()])
        self._futures = []
        try:
            client.close(timeout=5)
        except Exception:
            pass
        self.client = None


class _Executor:
    """The context manager :func:`cells_executor` returns (closes on exit)."""

    def __init__(self, impl):
        self._impl = impl

    def __enter__(self):
        return self._impl

    def __exit__(self, *exc) -> None:
        self._impl.close()


def cells_executor(scheduler: str | None = None, workers: int | None = None, *,
                   setup: Setup | None = None, what: str = "worker",
                   connect_timeout: float | None = None) -> _Executor:
    """``with cells_executor(...) as ex: ex.map_unordered(fn, items, timeout=...)``:
    Dask at ``scheduler`` (an address from :func:`scheduler_address`; None: the
    :func:`current_scheduler`), else local processes. ``workers``: the local pool's
    size, or (with a scheduler) the size the caller partitions for (default: the
    cluster's workers). See the module doc."""
    if scheduler is None:
        scheduler = current_scheduler()
    if scheduler is None:
        return _Executor(LocalCells(workers, setup, what))
    return _Executor(DaskCells(scheduler, workers, setup, what,
                               CONNECT_TIMEOUT if connect_timeout is None else connect_timeout))


__all__ = ["CONNECT_TIMEOUT", "ENV", "ClusterError", "DaskCells", "LocalCells", "PolicyFile",
           "Setup", "VersionMismatch", "cells_executor", "current_scheduler", "identity",
           "scheduler_address", "ship", "unship", "using_scheduler"]
