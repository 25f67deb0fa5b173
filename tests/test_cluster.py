"""The cells of a proof on a local pool or on Dask distributed (fpl_verify/proving/cluster.py).

The same reach proof from the local pool and from a two-worker ``distributed.LocalCluster``
gives the same verdict, the same cover tree and the same recheck results; a cell raising or
a worker dying on the cluster is a solver failure (exit 4), never a verdict; a malformed
address is exit 3, an unreachable scheduler exit 4, both in one line."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from fpl_verify import reach
from fpl_verify.basis import Basis, Policy
from fpl_verify.cli import main
from fpl_verify.errors import BadInput, SolverFailure
from fpl_verify.problem import Box
from fpl_verify.proving import cluster

ROOT = Path(__file__).resolve().parents[1]
THETA = np.array([[0.0, -2.75, -2.75]])  # as in test_reach: saturates near I's corners
# a small I near the saturated corner, a wide G and enclosures limited to 0.18 wide: the
# parts of I split further inside, unevenly (the tree is deeper than the 8 parts that 2
# workers cut I into), in a few seconds
SMALL_I = Box((0.6, 0.6), (1.0, 1.0))
WIDE_G = Box((-0.8, -0.8), (0.8, 0.8))
SETTINGS = reach.ReachSettings(max_width=0.03)


def _raise_in_cell(*args):
    raise ValueError("a cell raised on purpose")


def _die_in_cell(*args):
    os.kill(os.getpid(), signal.SIGKILL)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def dask_cluster():
    """Two worker processes of one thread each; a cell given up at the first worker
    that dies running it (the scheduler's default retries it on 3 more workers)."""
    import dask
    from distributed import LocalCluster

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                         dashboard_address=":0")
        try:
            yield c
        finally:
            try:
                c.close()
            except KeyError:
                # distributed's close can race its own worker-status watcher (seen in CI:
                # KeyError for a worker address already removed); the tests are done by then
                pass


@pytest.fixture
def small_policy(duffing_problem):
    pr = dataclasses.replace(duffing_problem, initial_set=SMALL_I, goal_set=WIDE_G)
    return Policy(pr, Basis.affine(pr), THETA)


def test_the_local_pool_and_a_dask_cluster_give_the_same_proof(dask_cluster, small_policy):
    local = reach.prove(small_policy, settings=SETTINGS, workers=2, max_seconds=300)
    lines: list[str] = []
    remote = reach.prove(small_policy, settings=SETTINGS, max_seconds=300,
                         scheduler=dask_cluster.scheduler_address, progress=lines.append)
    assert local.verdict == remote.verdict == reach.VERIFIED, (local.reason, remote.reason)
    assert "Dask scheduler" in lines[0] and "2 workers" in lines[0], lines[0]
    assert len(local.cover.leaves) > 8  # the parts split further: a tree worth comparing
    assert remote.cover.tree == local.cover.tree
    assert [(p.lo, p.hi, p.status, p.time, p.steps) for p in remote.cover.leaves] == \
        [(p.lo, p.hi, p.status, p.time, p.steps) for p in local.cover.leaves]
    assert remote.reach_time == local.reach_time
    # the recheck of that cover, on the cluster: the same verdict and recomputed time
    verdict, reason, t = reach.recheck_cover(small_policy, remote.cover.tree, SETTINGS, 4,
                                             scheduler=dask_cluster.scheduler_address)
    assert (verdict, t) == (reach.VERIFIED, local.reach_time), reason
    # a cover too coarse for these settings: NOT VERIFIED, alike from both, same reason
    coarse = [0, "L", "L"]
    here = reach.recheck_cover(small_policy, coarse, SETTINGS, 4, workers=2)
    there = reach.recheck_cover(small_policy, coarse, SETTINGS, 4,
                                scheduler=dask_cluster.scheduler_address)
    assert here == there and here[0] == reach.NOT_VERIFIED, (here, there)


def test_a_cell_raising_on_a_worker_is_a_solver_failure(dask_cluster, small_policy,
                                                        monkeypatch):
    monkeypatch.setattr(reach, "_worker_cover", _raise_in_cell)
    with pytest.raises(SolverFailure) as e:
        reach.prove(small_policy, settings=SETTINGS, max_seconds=60,
                    scheduler=dask_cluster.scheduler_address)
    assert "ValueError: a cell raised on purpose" in str(e.value)
    assert "\n" not in str(e.value)
    monkeypatch.setattr(reach, "_recheck_leaves", _raise_in_cell)
    with pytest.raises(SolverFailure, match="re-check failed"):
        reach.recheck_cover(small_policy, [0, "L", "L"], SETTINGS, 4,
                            scheduler=dask_cluster.scheduler_address)


@pytest.fixture
def duffing_files(tmp_path):
    (tmp_path / "examples").mkdir()
    shutil.copy(ROOT / "examples" / "duffing.json", tmp_path / "examples")
    shutil.copytree(ROOT / "proofs", tmp_path / "proofs")
    return tmp_path / "proofs"


def _check(policy, *extra):
    return main(["check", str(policy), "--method", "reach", "--reach-engine", "codac",
                 "--samples", "0", "--searches", "0", "--confirm", "-1", "--quiet", *extra])


def test_a_raising_or_dying_worker_is_exit_4_in_one_line_and_no_verdict(
        dask_cluster, duffing_files, monkeypatch, capsys):
    policy = duffing_files / "duffing.policy.json"
    for hook, text in ((_raise_in_cell, "a cell raised on purpose"), (_die_in_cell, "died")):
        monkeypatch.setattr(reach, "_worker_cover", hook)
        capsys.readouterr()
        code = _check(policy, "--scheduler", dask_cluster.scheduler_address,
                      "--reach-seconds", "60")
        cap = capsys.readouterr()
        assert code == 4, (cap.out, cap.err)
        assert len(cap.err.strip().splitlines()) == 1 and text in cap.err, cap.err
        assert "VERIFIED" not in cap.out
    dask_cluster.wait_for_workers(2, timeout=60)  # the nanny restarted the killed one


def test_ctrl_c_cancels_the_futures(dask_cluster, small_policy):
    from distributed import Client

    def interrupt(line):
        if "part 1/" in line:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        reach.prove(small_policy, settings=SETTINGS, max_seconds=60, progress=interrupt,
                    scheduler=dask_cluster.scheduler_address)
    with Client(dask_cluster.scheduler_address, set_as_default=False) as c:
        for _ in range(100):  # the cancellation reaches the scheduler asynchronously
            left = c.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks))
            if left == 0:
                break
            time.sleep(0.1)
    assert left == 0


def test_a_client_of_another_version_is_refused(dask_cluster, small_policy, monkeypatch):
    monkeypatch.setattr(cluster, "identity", lambda: "fpl_verify 0.0.0, code 0000")
    with pytest.raises(cluster.ClusterError, match="version mismatch.*refused"):
        reach.prove(small_policy, settings=SETTINGS, max_seconds=60,
                    scheduler=dask_cluster.scheduler_address)


def test_a_policy_rebuilt_to_another_sha_is_refused(small_policy):
    shipped = cluster.ship(small_policy)
    assert isinstance(shipped, cluster.PolicyFile)
    back = cluster.unship(shipped)
    assert back.raw_expressions() == small_policy.raw_expressions()
    with pytest.raises(cluster.VersionMismatch, match="sha256"):
        cluster.unship(dataclasses.replace(shipped, sha256="0" * 64))
    data = json.loads(json.dumps(shipped.data))
    data["theta"][0][1] = -2.5  # another policy under the same sha
    with pytest.raises(cluster.VersionMismatch):
        cluster.unship(cluster.PolicyFile(data, shipped.sha256))


@pytest.mark.parametrize("address", ["foo", "tcp://", "tcp://host", "tcp://host:0",
                                     "tcp://host:99999", "http://host:8786", "tcp://a b:1",
                                     "tcp://host:8786/x"])
def test_a_malformed_address_is_exit_3_in_one_line(duffing_files, capsys, address):
    policy = duffing_files / "duffing.policy.json"
    capsys.readouterr()
    assert _check(policy, "--scheduler", address) == 3
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--scheduler" in err and "tcp://" in err, err
    assert main(["recheck", str(duffing_files / "duffing.reach.json"), "--scheduler",
                 address]) == 3
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_the_environment_variable_is_read_and_checked(monkeypatch, duffing_files, capsys):
    monkeypatch.setenv(cluster.ENV, "tcp://10.1.2.3:8786")
    assert cluster.scheduler_address(None) == "tcp://10.1.2.3:8786"
    assert cluster.scheduler_address("tcp://[::1]:8786") == "tcp://[::1]:8786"  # option first
    monkeypatch.setenv(cluster.ENV, "")
    assert cluster.scheduler_address(None) is None
    monkeypatch.setenv(cluster.ENV, "nonsense")
    with pytest.raises(BadInput, match=cluster.ENV):
        cluster.scheduler_address(None)
    capsys.readouterr()
    assert _check(duffing_files / "duffing.policy.json") == 3
    assert cluster.ENV in capsys.readouterr().err


def test_an_unreachable_scheduler_is_exit_4_after_a_bounded_wait(duffing_files, monkeypatch,
                                                                 capsys):
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT", 1.0)
    address = f"tcp://127.0.0.1:{_free_port()}"  # nobody listens there
    t0 = time.monotonic()
    capsys.readouterr()
    code = _check(duffing_files / "duffing.policy.json", "--scheduler", address)
    cap = capsys.readouterr()
    assert code == 4, (cap.out, cap.err)
    assert len(cap.err.strip().splitlines()) == 1 and "cannot reach" in cap.err, cap.err
    assert time.monotonic() - t0 < 60  # bounded (1 s to connect, plus the CLI's own work)
    assert main(["recheck", str(duffing_files / "duffing.reach.json"), "--scheduler",
                 address, "--confirm", "-1"]) == 4
    out = capsys.readouterr().out
    assert "SOLVER FAILURE" in out and "cannot reach" in out, out


def test_the_local_executor_runs_cells_and_reports_their_failures():
    from fpl_verify.solvers.workers import WorkerError

    with cluster.cells_executor(workers=2, what="test worker") as ex:
        assert ex.size == 2
        got = dict(ex.map_unordered(pow, [(2, k) for k in range(6)], timeout=60))
    assert got == {k: 2 ** k for k in range(6)}
    with cluster.cells_executor(workers=2) as ex:
        with pytest.raises(WorkerError, match="a cell raised on purpose"):
            list(ex.map_unordered(_raise_in_cell, [(1,), (2,)], timeout=60))


def test_distributed_is_imported_only_for_a_scheduler():
    import subprocess
    import sys

    code = ("import sys; from fpl_verify.proving import cluster; from fpl_verify import reach\n"
            "with cluster.cells_executor(workers=1) as ex: list(ex.map_unordered(abs, [(-1,)]))\n"
            "print('distributed' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.stdout.strip() == "False", out.stderr


def test_workers_without_fpl_verify_are_refused_with_the_reason():
    """A worker started without the package (python -S: no .pth files, so the editable
    install is invisible; run from a folder without the clone)."""
    import subprocess
    import sys

    from distributed import LocalCluster

    site = Path(np.__file__).resolve().parents[1]  # the venv's site-packages
    with LocalCluster(n_workers=0, processes=True, dashboard_address=":0") as c:
        worker = subprocess.Popen(
            [sys.executable, "-S", "-m", "distributed.cli.dask_worker", c.scheduler_address,
             "--no-nanny", "--nthreads", "1", "--no-dashboard"], cwd="/",
            env=dict(os.environ, PYTHONPATH=str(site)), stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        try:
            with pytest.raises(cluster.ClusterError) as e:
                with cluster.cells_executor(c.scheduler_address, connect_timeout=120):
                    pass
        finally:
            worker.kill()
            worker.wait()
    assert "cannot import fpl_verify" in str(e.value) and "No module named" in str(e.value)
    assert "install fpl-verify" in str(e.value)


def test_check_and_recheck_take_the_scheduler_to_the_prover(dask_cluster, duffing_problem,
                                                            tmp_path, capsys):
    """End to end: `check --scheduler` writes a certificate, `recheck --scheduler` (and the
    environment variable) re-proves it there; the progress names the scheduler."""
    from fpl_verify.files import problem_to_dict, save_policy

    d = problem_to_dict(duffing_problem)
    d["initial_set"] = {"lo": [0.3, 0.3], "hi": [0.8, 0.8]}
    (tmp_path / "small.json").write_text(json.dumps(d))
    from fpl_verify.files import load_problem

    pr = load_problem(tmp_path / "small.json")
    policy = tmp_path / "small.policy.json"
    save_policy(Policy(pr, Basis.affine(pr), THETA), policy, problem_ref=tmp_path / "small.json")
    cert = tmp_path / "small.reach.json"
    address = dask_cluster.scheduler_address
    capsys.readouterr()
    code = main(["check", str(policy), "--method", "reach", "--reach-engine", "codac",
                 "--samples", "0", "--searches", "0", "--confirm", "-1", "--scheduler", address,
                 "--certificate", str(cert)])
    cap = capsys.readouterr()
    assert code == 0 and "VERIFIED" in cap.out, (cap.out, cap.err)
    assert f"on the Dask scheduler {address}" in cap.err, cap.err
    assert main(["recheck", str(cert), "--scheduler", address, "--confirm", "-1"]) == 0
    assert "VERIFIED" in capsys.readouterr().out
    assert cluster.current_scheduler() is None  # the option held for those commands only


def test_recheck_reads_the_scheduler_from_the_environment(dask_cluster, duffing_files,
                                                          monkeypatch, capsys):
    """The environment variable reaches the prover (here: a cell that raises there, so the
    recheck is a solver failure from the cluster, which a local run would not give)."""
    monkeypatch.setenv(cluster.ENV, dask_cluster.scheduler_address)
    monkeypatch.setattr(reach, "_recheck_leaves", _raise_in_cell)
    capsys.readouterr()
    assert main(["recheck", str(duffing_files / "duffing.reach.json"), "--confirm", "-1"]) == 4
    out = capsys.readouterr().out
    assert "SOLVER FAILURE" in out and "on the Dask cluster" in out, out
