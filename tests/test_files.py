"""Problem and policy files: round trips, and hostile files refused with exit 3 in one line."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest

from fpl_verify import cli
from fpl_verify.basis import Basis, Policy
from fpl_verify.errors import BadInput
from fpl_verify.files import (
    load_policy,
    policy_to_dict,
    problem_from_dict,
    problem_to_dict,
    save_policy,
    sha256_file,
)


def _car_dict(examples_dir):
    return json.loads((examples_dir / "car.json").read_text())


def test_problem_round_trip(car_problem, fan_problem, tmp_path):
    for p in (car_problem, fan_problem):
        d = problem_to_dict(p)
        q = problem_from_dict(json.loads(json.dumps(d)))
        rng = np.random.default_rng(0)
        X, U = p.initial_set.sample(rng, 30), p.input_box.sample(rng, 30)
        np.testing.assert_allclose(p.rhs(X, U), q.rhs(X, U), rtol=1e-13)
        assert q.goal_set == p.goal_set and q.mpc == p.mpc and q.coordinates == p.coordinates


def test_policy_round_trip_with_reference(car_problem, examples_dir, tmp_path):
    pol = Policy(car_problem, Basis.affine(car_problem), np.arange(10.0).reshape(2, 5) / 10)
    target = tmp_path / "p.json"
    problem_copy = tmp_path / "car.json"
    problem_copy.write_bytes((examples_dir / "car.json").read_bytes())
    save_policy(pol, target, problem_ref=problem_copy)
    d = json.loads(target.read_text())
    assert d["problem"] == {"path": "car.json", "sha256": sha256_file(problem_copy)}
    back = load_policy(target)
    np.testing.assert_array_equal(back.theta, pol.theta)
    # the problem file changes: the policy is refused, naming the hash
    problem_copy.write_text(problem_copy.read_text().replace('"horizon": 10,', '"horizon": 11,'))
    with pytest.raises(BadInput, match="has changed"):
        load_policy(target)


def test_embedded_policy(fan_problem, tmp_path):
    basis = Basis.default(fan_problem)
    pol = Policy(fan_problem, basis, np.ones((2, basis.size)))
    f = tmp_path / "fan.policy.json"
    f.write_text(json.dumps(policy_to_dict(pol)))
    back = load_policy(f)
    X = fan_problem.initial_set.sample(np.random.default_rng(1), 10)
    np.testing.assert_allclose(back(X), pol(X))


MARKER_NAME = "PWNED"


def _hostile_files(examples_dir, tmp_path):
    """(name, file text or bytes, kind) for at least 20 hostile inputs."""
    base = _car_dict(examples_dir)
    marker = tmp_path / MARKER_NAME
    inject = f"__import__('os').system('touch {marker}')"
    out = []

    def variant(name, mutate):
        d = copy.deepcopy(base)
        mutate(d)
        out.append((name, json.dumps(d), "problem"))

    variant("injection in dynamics", lambda d: d["dynamics"].__setitem__("y", inject))
    variant("injection in a constant", lambda d: d["constants"].__setitem__("v0", inject))
    variant("eval call", lambda d: d["dynamics"].__setitem__("v", "eval(u1)"))
    variant("exec in bound", lambda d: d["domain"].__setitem__("lo", ["exec('1')", -5, -3, -6]))
    variant("lambda", lambda d: d["dynamics"].__setitem__("v", "lambda x: x"))
    variant("attribute access", lambda d: d["dynamics"].__setitem__("v", "u1.__class__"))
    variant("state name is code", lambda d: d.__setitem__("states", ["os.system", "v", "a", "b"]))
    variant("deep expression", lambda d: d["dynamics"].__setitem__("v", "(" * 5000 + "u1" + ")" * 5000))
    variant("huge expression", lambda d: d["dynamics"].__setitem__("v", "+".join(["u1"] * 15000)))
    variant("giant power", lambda d: d["dynamics"].__setitem__("v", "((9^64)^64)^64"))
    variant("unknown symbol", lambda d: d["dynamics"].__setitem__("a", "(v0 + w) * b / L"))
    variant("missing equation", lambda d: d["dynamics"].pop("b"))
    variant("wrong type states", lambda d: d.__setitem__("states", "y v a b"))
    variant("wrong type horizon", lambda d: d.__setitem__("horizon", "10"))
    variant("wrong shape box", lambda d: d["goal_set"].__setitem__("lo", [-0.1, -0.1]))
    variant("empty box", lambda d: d["initial_set"].__setitem__("lo", [3, -2, -1, -1]))
    variant("I outside X", lambda d: d["initial_set"].__setitem__("hi", [40, 2, 1, 1]))
    variant("negative weight", lambda d: d["mpc"].__setitem__("stage_weights", [1, -1, 9, 9, 1, 1]))
    variant("absurd horizon", lambda d: d["mpc"].__setitem__("horizon", 10**9))
    variant("extra key", lambda d: d.__setitem__("exploit", {"__class__": 1}))
    variant("wrong format", lambda d: d.__setitem__("format", "fpl-verify/problem/999"))
    text = json.dumps(base)
    out.append(("NaN literal", text.replace('"horizon": 10', '"horizon": NaN'), "problem"))
    out.append(("Infinity literal", text.replace('"step": 0.2', '"step": Infinity'), "problem"))
    out.append(("overflowing literal", text.replace('"step": 0.2', '"step": 1e999'), "problem"))
    out.append(("huge integer", text.replace('"horizon": 10', '"horizon": ' + "9" * 5000), "problem"))
    out.append(("duplicate key", text.replace('"name": "car"', '"name": "car", "name": "x"'), "problem"))
    out.append(("deep JSON", "[" * 100000 + "]" * 100000, "problem"))
    out.append(("not JSON", "{'format': 1,", "problem"))
    out.append(("binary", bytes(range(256)) * 4, "problem"))
    out.append(("empty file", "", "problem"))
    out.append(("top-level array", "[1, 2, 3]", "problem"))
    # policies
    policy = {
        "format": "fpl-verify/policy/1",
        "problem": base,
        "basis": "affine",
        "theta": [[0, -1, -1, -1, -1], [0, -1, -1, -1, -1]],
    }

    def pvariant(name, mutate):
        d = copy.deepcopy(policy)
        mutate(d)
        out.append((name, json.dumps(d), "policy"))

    pvariant("theta wrong shape", lambda d: d.__setitem__("theta", [[1, 2, 3]]))
    pvariant("theta strings", lambda d: d.__setitem__("theta", [["1"] * 5] * 2))
    pvariant("basis term injection", lambda d: d.__setitem__("basis", {"terms": [inject]}))
    pvariant("basis unknown symbol", lambda d: d.__setitem__("basis", {"terms": ["u1"]}))
    pvariant("basis degree huge", lambda d: d.__setitem__("basis", {"terms": ["y"], "degree": 99}))
    pvariant("problem path traversal",
             lambda d: d.__setitem__("problem", {"path": "/etc/passwd", "sha256": "0" * 64}))
    pvariant("problem missing", lambda d: d.__setitem__("problem", {"path": "nope.json",
                                                                     "sha256": "0" * 64}))
    pvariant("embedded problem broken", lambda d: d["problem"]["dynamics"].__setitem__("y", "y +"))
    ptext = json.dumps(policy)
    out.append(("theta NaN", ptext.replace("[0, -1, -1, -1, -1]", "[NaN, -1, -1, -1, -1]", 1),
                "policy"))
    return out


def test_hostile_files_are_refused_in_one_line(examples_dir, tmp_path, capsys):
    cases = _hostile_files(examples_dir, tmp_path)
    assert len(cases) >= 20
    commands = [["validate"]]
    if "falsify" in cli.build_parser().format_help():
        commands.append(["falsify", "--samples", "10"])
    for i, (name, content, kind) in enumerate(cases):
        f = tmp_path / f"hostile{i}.json"
        if isinstance(content, bytes):
            f.write_bytes(content)
        else:
            f.write_text(content)
        for command in commands:
            if command[0] == "falsify" and kind != "policy":
                continue
            code = cli.main(command + [str(f)])
            captured = capsys.readouterr()
            lines = [ln for ln in captured.err.splitlines() if ln.strip()]
            assert code == 3, (name, code, captured.err[-500:])
            assert len(lines) == 1, (name, captured.err[-500:])
            assert "Traceback" not in captured.err
            assert str(f) in lines[0], (name, lines[0])  # names the file
            assert captured.out == "", name  # nothing ran
    assert not (tmp_path / MARKER_NAME).exists()


def test_error_names_json_path(examples_dir, tmp_path, capsys):
    d = _car_dict(examples_dir)
    d["dynamics"]["a"] = "(v0 + v) * b / Lx"
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(d))
    assert cli.main(["validate", str(f)]) == 3
    err = capsys.readouterr().err
    assert "$.dynamics.a" in err and "unknown symbol 'Lx'" in err


def test_cli_subprocess_bad_input_no_traceback(tmp_path):
    f = tmp_path / "x.json"
    f.write_text('{"format": "fpl-verify/problem/1", "name": 3}')
    r = subprocess.run([sys.executable, "-m", "fpl_verify", "validate", str(f)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 3
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_validate_examples(examples_dir, capsys):
    for name in ("car.json", "ducted_fan.json", "duffing.json"):
        assert cli.main(["validate", str(examples_dir / name)]) == 0
    out = capsys.readouterr().out
    assert "valid problem: ducted_fan, 5 states, 2 inputs" in out


# --- numbers beyond the double range (soundness issue 10, class 3) -------------------------
# json reads 1e999 as inf and 1e-999 as 0: every such number is refused, exit 3, in one
# line naming the file and the JSON path.

_MARK = 271828.25  # a number that appears nowhere else in the seeds


def _with_number(d, where, text):
    """The JSON text of ``d`` with the number at ``where`` (a key path) spelled ``text``."""
    d = copy.deepcopy(d)
    node = d
    for k in where[:-1]:
        node = node[k]
    node[where[-1]] = _MARK
    return json.dumps(d).replace(repr(_MARK), text)


BAD_NUMBERS = ["1e999", "-1e999", "1e-999", "-2.5e-400", "NaN", "Infinity", "-Infinity",
               "1" + "0" * 400, "17976931348623159e292"]


@pytest.mark.parametrize("text", BAD_NUMBERS)
def test_numbers_beyond_the_double_range_named_by_path(examples_dir, tmp_path, capsys, text):
    base = json.loads((examples_dir / "duffing.json").read_text())
    base["coordinates"] = {"state_shift": [0, 0], "state_scale": [1, 1], "input_shift": [0]}
    policy = {"format": "fpl-verify/policy/1", "problem": base, "basis": "affine",
              "theta": [[0, -2, -3]]}
    cases = [
        (base, ("domain", "hi", 0), "$.domain.hi[0]"),
        (base, ("coordinates", "state_shift", 1), "$.coordinates.state_shift[1]"),
        (base, ("coordinates", "state_scale", 0), "$.coordinates.state_scale[0]"),
        (base, ("coordinates", "input_shift", 0), "$.coordinates.input_shift[0]"),
        (base, ("mpc", "stage_weights", 2), "$.mpc.stage_weights[2]"),
        (base, ("horizon",), "$.horizon"),
        (policy, ("theta", 0, 1), "$.theta[0][1]"),
        (policy, ("problem", "goal_set", "lo", 1), "$.problem.goal_set.lo[1]"),
    ]
    for i, (d, where, path) in enumerate(cases):
        f = tmp_path / f"n{i}.json"
        f.write_text(_with_number(d, where, text))
        assert cli.main(["validate", str(f)]) == 3, (text, path)
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and "Traceback" not in err, err
        assert str(f) in lines[0] and path in lines[0], (text, path, lines[0])


def test_certificate_numbers_beyond_the_range(tmp_path, capsys):
    import sympy as sp

    from fpl_verify.certificate import Certificate
    from fpl_verify.problem import Box

    x1, x2 = sp.symbols("x1 x2", real=True)
    cert = Certificate.quadratic((x1, x2), np.eye(2), (0.0, 0.0), Box((-1.0, -1.0), (1.0, 1.0)),
                                 0.01, 0.5, 0.001)
    d = cert.to_dict()
    for where, path in ((("c_in",), "$.c_in"), (("V", "P", 0, 1), "$.V.P[0][1]"),
                        (("box", "lo", 1), "$.box.lo[1]"), (("eps",), "$.eps"),
                        (("V", "center", 0), "$.V.center[0]")):
        for text in ("1e999", "-1e-999", "NaN"):
            f = tmp_path / "c.json"
            f.write_text(_with_number(d, where, text))
            assert cli.main(["recheck", str(f)]) == 3
            out = capsys.readouterr().out
            assert str(f) in out and path in out and "REFUSED" in out, (path, text, out)


@pytest.mark.parametrize("expr, fragment", [
    ("1e309*x1", "out of range"), ("x1 + 17976931348623159e292", "beyond the double range"),
    ("0.000000000000000000000000000001e-300*x1", "underflows to 0"),
    ("1e300*1e300*x1", "out of range"), ("x1/1e-300/1e-300", "out of range"),
])
def test_expression_constants_beyond_the_range(examples_dir, tmp_path, capsys, expr, fragment):
    d = json.loads((examples_dir / "duffing.json").read_text())
    d["dynamics"]["x2"] = expr
    f = tmp_path / "e.json"
    f.write_text(json.dumps(d))
    assert cli.main(["validate", str(f)]) == 3
    err = capsys.readouterr().err
    assert str(f) in err and "$.dynamics.x2" in err and fragment in err, err
