"""The ahead-of-time build of the simulation kernel (fpl_verify/sim_aot.py): the same
answers as the JIT and the numpy reference; a stale entry is never found (the key changes
with the problem, the basis, the kernel's form and the generator's source) and a tampered
one is never used (deleted, the JIT used instead); its entry point, which checks nothing
itself, is never called with arguments of the wrong type; loading it imports no numba."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fpl_verify import sim_aot
from fpl_verify import simulate as sim
from fpl_verify.files import load_policy, policy_from_dict, problem_to_dict

ROOT = Path(__file__).resolve().parents[1]
PD = ROOT / "proofs" / "duffing_pd.policy.json"


def _policy(dynamics=None, basis="affine", theta=None):
    """The duffing PD policy, or a variant: other dynamics text, basis or theta."""
    pol = load_policy(PD)
    d = problem_to_dict(pol.problem)
    if dynamics:
        d["dynamics"] = dynamics
    spec = {"format": "fpl-verify/policy/1", "problem": d, "basis": basis,
            "theta": pol.theta.tolist() if theta is None else theta}
    p = policy_from_dict(spec)
    return p, p.problem


def _key(policy) -> str:
    k = policy.basis.size
    return sim_aot.digest(policy.problem, policy.basis, policy.problem.m * k > sim.SCALAR_TERMS)


def test_the_key_follows_everything_the_code_depends_on(monkeypatch):
    pol, _ = _policy()
    base = _key(pol)
    assert _key(pol) == base  # deterministic
    # theta is a run-time argument: the same kernel
    other_theta, _ = _policy(theta=[[0.5, -1.0, -3.0]])
    assert _key(other_theta) == base
    # the problem's text: a changed coefficient, even in the 17th digit
    changed, _ = _policy(dynamics={"x1": "x2", "x2": "x1 - x1^3/10.000000000000002 + u"})
    assert _key(changed) != base
    # the form of the kernel
    assert sim_aot.digest(pol.problem, pol.basis, True) != base
    # the generator's source
    monkeypatch.setattr(sim_aot, "_STATIC", ["another simulate.py"])
    assert _key(pol) != base


def test_the_key_follows_the_basis():
    pol, _ = _policy()
    quad, _ = _policy(basis={"degree": 2}, theta=[[0.0] * 6])
    linear, _ = _policy(basis="linear", theta=[[0.0] * 2])
    keys = {_key(pol), _key(quad), _key(linear)}
    assert len(keys) == 3


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One AOT build of the duffing kernel in a fresh cache directory (some seconds)."""
    if not (shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler: no ahead-of-time build here")
    base = tmp_path_factory.mktemp("kcache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FPL_VERIFY_CACHE", str(base))
        mp.setenv("FPL_VERIFY_SIM_AOT", "build")
        pol = load_policy(PD)
        k = sim._Kernel(pol.problem, pol.basis)
        assert k.ensure(), k.error
    if not k.aot:
        pytest.skip("the ahead-of-time build failed here: " +
                    " ".join(p.read_text() for p in base.glob("*.failed")))
    return base, pol, k


def _states(pol, count=400, seed=3):
    I = pol.problem.initial_set
    X = I.sample(np.random.default_rng(seed), count)
    return np.vstack([X, 1.9 * X])  # some leave I's neighbourhood, some fail


def test_aot_agrees_with_jit_and_numpy(built, monkeypatch):
    base, pol, aot = built
    monkeypatch.setenv("FPL_VERIFY_CACHE", "")  # the JIT, in memory
    jit = sim._Kernel(pol.problem, pol.basis)
    assert jit.ensure() and not jit.aot
    X = _states(pol)
    seen = set()
    for theta in (pol.theta, np.array([[0.3, 1.0, 0.5]])):  # stable, then unstable
        p = type(pol)(pol.problem, pol.basis, theta)
        grid = sim.resolve_grid(pol.problem, None, None)
        a, b = aot.run(p, X, *grid), jit.run(p, X, *grid)
        ref = sim._numpy_batch(p, X, *grid)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        assert np.array_equal(a[2], b[2])  # the same code and flags: the same bits
        assert np.array_equal(a[0], ref[0])
        seen |= set(np.unique(a[0]).tolist())
    assert seen >= {sim.REACHED, sim.LEFT_DOMAIN}


def test_the_entry_point_is_never_called_with_wrong_arguments(built):
    base, pol, aot = built
    fn = sim_aot.load(base, _key(pol))
    assert fn is not None
    B = 4
    good = dict(X0=np.zeros((B, 2)), status=np.empty(B, np.int8), stop=np.empty(B, np.int64),
                cost=np.empty(B), theta=np.zeros((1, 3)), cols=np.zeros((1, 3), np.int64))
    rest = [np.zeros(1), np.ones(1)] + [np.ones(2)] * 4 + [np.ones(1), np.ones(2), np.ones(2)] \
        + [0.01, 3, 0.05]

    def call(**over):
        a = good | over
        sim_aot.checked_call(fn, 2, 1, 3, a["X0"], 0, B, a["status"], a["stop"], a["cost"],
                             a["theta"], a["cols"], *rest)

    call()
    bad = [dict(X0=np.zeros((B, 2), np.float32)), dict(X0=np.zeros((B, 3))),
           dict(X0=np.asfortranarray(np.zeros((B, 2)))), dict(status=np.empty(B, np.int64)),
           dict(cost=np.empty(B - 1)), dict(theta=np.zeros((1, 2))),
           dict(cols=np.zeros((1, 3), np.int32))]
    ro = np.empty(B)
    ro.setflags(write=False)
    bad.append(dict(cost=ro))
    for over in bad:
        with pytest.raises(TypeError):
            call(**over)
    with pytest.raises(TypeError):
        sim_aot.checked_call(fn, 2, 1, 3, good["X0"], 0, B + 1, good["status"], good["stop"],
                             good["cost"], good["theta"], good["cols"], *rest)


def _fresh_copy(built, tmp_path):
    base, pol, _ = built
    for f in base.glob(sim_aot.PREFIX + "*"):
        shutil.copy(f, tmp_path / f.name)
    sim_aot._LOADED.clear()
    return pol, _key(pol)


def test_a_tampered_entry_is_deleted_and_the_jit_used(built, tmp_path, monkeypatch):
    pol, key = _fresh_copy(built, tmp_path)
    so, manifest = sim_aot._paths(tmp_path, key)
    data = bytearray(so.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte in the machine code
    so.write_bytes(bytes(data))
    monkeypatch.setenv("FPL_VERIFY_CACHE", str(tmp_path))
    monkeypatch.setenv("FPL_VERIFY_SIM_AOT", "load")
    assert sim_aot.load(tmp_path, key) is None
    assert not so.exists() and not manifest.exists()
    k = sim._Kernel(pol.problem, pol.basis)
    assert k.ensure() and not k.aot  # the JIT, and the same answers
    X = _states(pol, 64)
    grid = sim.resolve_grid(pol.problem, None, None)
    assert np.array_equal(k.run(pol, X, *grid)[0], sim._numpy_batch(pol, X, *grid)[0])


def test_an_entry_without_its_manifest_or_with_another_module_is_not_used(built, tmp_path):
    base, pol, _ = built
    pol, key = _fresh_copy(built, tmp_path)
    so, manifest = sim_aot._paths(tmp_path, key)
    manifest.unlink()
    assert sim_aot.load(tmp_path, key) is None  # (a build may be writing it: kept)
    # a manifest that matches a module of another key: refused, deleted
    other = "0" * 32
    oso, oman = sim_aot._paths(tmp_path, other)
    shutil.copy(so, oso)
    oman.write_text(sim_aot._file_digest(so) + "\n")
    so.write_bytes(b"not an extension module")
    manifest.write_text(sim_aot._file_digest(oso) + "\n")
    sim_aot._LOADED.clear()
    assert sim_aot.load(tmp_path, key) is None and not so.exists()


def test_a_changed_problem_builds_its_own_kernel(built, tmp_path, monkeypatch):
    """A stale entry is never found: a problem one digit apart gets a kernel of its own
    (built on the miss), which simulates the changed dynamics."""
    pol, key = _fresh_copy(built, tmp_path)
    monkeypatch.setenv("FPL_VERIFY_CACHE", str(tmp_path))
    monkeypatch.setenv("FPL_VERIFY_SIM_AOT", "load")
    changed, problem = _policy(dynamics={"x1": "x2", "x2": "x1 - x1^3/10 + u + 0.5"})
    assert _key(changed) != key
    k = sim._Kernel(problem, changed.basis)
    assert k.ensure() and not k.aot  # no entry for it, and load mode builds none
    X = _states(changed, 64)
    grid = sim.resolve_grid(problem, None, None)
    assert np.array_equal(k.run(changed, X, *grid)[0], sim._numpy_batch(changed, X, *grid)[0])


def test_loading_imports_no_numba(built):
    base, _, _ = built
    code = ("import sys; from fpl_verify import api, simulate; "
            f"p = api._as_policy({str(PD)!r})[0]; k = simulate.kernel_for(p.problem, p.basis); "
            "print(k.aot, 'numba' in sys.modules)")
    env = os.environ | {"FPL_VERIFY_CACHE": str(base), "FPL_VERIFY_SIM_AOT": "load"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120)
    assert out.stdout.split() == ["True", "False"], out.stderr


def test_the_mode(monkeypatch):
    monkeypatch.delenv("FPL_VERIFY_SIM_AOT", raising=False)
    assert sim_aot.mode() == "load"
    with sim_aot.default_mode("background"):
        assert sim_aot.mode() == "background"
        monkeypatch.setenv("FPL_VERIFY_SIM_AOT", "off")
        assert sim_aot.mode() == "off"  # the variable wins
    monkeypatch.delenv("FPL_VERIFY_SIM_AOT")
    assert sim_aot.mode() == "load"  # restored after the block


def test_off_uses_no_entry(built, monkeypatch):
    base, pol, _ = built
    monkeypatch.setenv("FPL_VERIFY_CACHE", str(base))
    monkeypatch.setenv("FPL_VERIFY_SIM_AOT", "off")
    k = sim._Kernel(pol.problem, pol.basis)
    assert k.ensure() and not k.aot


def test_a_failed_build_is_not_retried(tmp_path, monkeypatch):
    calls = []

    def broken(base, key, source, quiet=False):
        calls.append(key)
        raise RuntimeError("no pycc here")

    monkeypatch.setattr(sim_aot, "_build", broken)
    monkeypatch.setattr(shutil, "which", lambda name: "/usr/bin/cc")
    assert not sim_aot.build(tmp_path, "f" * 32, "")
    assert not sim_aot.build(tmp_path, "f" * 32, "")
    assert len(calls) == 1
    assert "no pycc" in next(tmp_path.glob("*.failed")).read_text()


def test_background_mode_uses_the_jit_now_and_starts_a_build(tmp_path, monkeypatch):
    """``fpl-verify falsify``'s mode: nothing waits for the build (the JIT answers now); a
    detached builder is started on the source it wrote, and builds only that source."""
    import subprocess

    started = []
    monkeypatch.setattr(subprocess, "Popen", lambda cmd, **kw: started.append((cmd, kw)))
    monkeypatch.setattr(shutil, "which", lambda name: "/usr/bin/cc")
    monkeypatch.setenv("FPL_VERIFY_CACHE", str(tmp_path))
    monkeypatch.setenv("FPL_VERIFY_SIM_AOT", "background")
    pol = load_policy(PD)
    k = sim._Kernel(pol.problem, pol.basis)
    assert k.ensure() and not k.aot
    (cmd, kw), = started
    key, sha = cmd[-2], cmd[-1]
    assert cmd[1:4] == ["-m", "fpl_verify.sim_aot", str(tmp_path)] and key == _key(pol)
    assert kw["start_new_session"] and kw["stdin"] == subprocess.DEVNULL
    src = sim_aot._source_path(tmp_path, key)
    assert src.read_text() == sim.kernel_module_source(pol.problem, pol.basis, cache=False)
    # the builder: the source with the digest it was given is built, then removed
    built = []
    monkeypatch.setattr(sim_aot, "build", lambda b, k, s, quiet: built.append(s) or True)
    assert sim_aot._background_main([str(tmp_path), key, sha]) == 0
    assert built == [sim.kernel_module_source(pol.problem, pol.basis, cache=False)]
    assert not src.exists()
    # a source changed after the parent wrote it is not built (and not removed)
    src.write_text("import os  # another module\n")
    built.clear()
    assert sim_aot._background_main([str(tmp_path), key, sha]) == 3 and not built
    assert src.exists()


@pytest.mark.slow
def test_the_loop_form_builds_ahead_of_time_too(tmp_path, monkeypatch):
    """Past SCALAR_TERMS policy terms the kernel is generated in its loop form (arrays
    allocated inside the kernel): its AOT build gives the numpy reference's outcomes."""
    if not (shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler: no ahead-of-time build here")
    monkeypatch.setattr(sim, "SCALAR_TERMS", 0)
    monkeypatch.setenv("FPL_VERIFY_CACHE", str(tmp_path))
    monkeypatch.setenv("FPL_VERIFY_SIM_AOT", "build")
    pol = load_policy(PD)
    k = sim._Kernel(pol.problem, pol.basis)
    assert k.ensure() and k.aot, k.error
    X = _states(pol, 256)
    grid = sim.resolve_grid(pol.problem, None, None)
    a, ref = k.run(pol, X, *grid), sim._numpy_batch(pol, X, *grid)
    assert np.array_equal(a[0], ref[0]) and np.array_equal(a[1], ref[1])
