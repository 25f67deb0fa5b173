"""The console entry (fpl_verify.cli.entry): ``falsify`` ends without the interpreter's
teardown (os._exit after flushing), and must lose no output and no exit code doing so,
whether its output goes to a pipe or a file; other commands exit normally."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from fpl_verify import cli

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, stdout=subprocess.PIPE):
    return subprocess.run([sys.executable, "-m", "fpl_verify", *args], cwd=ROOT, text=True,
                          stdout=stdout, stderr=subprocess.PIPE, env=os.environ.copy(),
                          timeout=600)


def test_falsify_output_and_exit_code_survive_the_fast_exit(tmp_path):
    r = _run("falsify", "proofs/duffing_pd.policy.json", "--samples", "50", "--searches", "1",
             "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["found"] is False
    # a counterexample: exit 1, every line printed, also into a file
    out = tmp_path / "out.txt"
    with open(out, "w") as f:
        r = _run("falsify", "examples/car_flipped.policy.json", "--samples", "10", "--searches",
                 "0", "--quiet", stdout=f)
    assert r.returncode == 1, r.stderr
    text = out.read_text()
    assert text.startswith("FALSIFIED") and "\nreplay: fpl-verify simulate " in text
    assert text.endswith("\n") and "simulations" in text.splitlines()[-1]


def test_bad_input_keeps_its_exit_code():
    r = _run("falsify", "no/such/file.json", "--quiet")
    assert r.returncode == 3 and "fpl-verify falsify:" in r.stderr


def test_other_commands_exit_normally(monkeypatch):
    assert "falsify" in cli.FAST_EXIT and "recheck" not in cli.FAST_EXIT
    r = _run("validate", "proofs/duffing_pd.cert.json")
    assert r.returncode == 0 and "valid" in r.stdout
    # main() from Python returns (no exit of the calling process)
    assert cli.main(["validate", str(ROOT / "proofs" / "duffing_pd.cert.json")]) == 0
