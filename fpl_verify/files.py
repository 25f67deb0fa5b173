"""Problem, policy and result files: strict JSON, a shipped JSON Schema, atomic writes.

Reading is defensive: a size cap, no NaN/Infinity, no duplicate keys, bounded
nesting, schema validation, then the whitelist expression parser. Every refusal
is a :class:`BadInput` naming the file, the JSON path and the problem.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import re
import tempfile
from collections.abc import Mapping
from functools import cache
from importlib import resources
from pathlib import Path

import numpy as np
import sympy as sp

from . import __version__, schema_cache
from .basis import Basis, Policy, basis_from_spec
from .errors import BadInput
from .expr import check_name, parse, to_text
from .problem import (
    BasisSpec,
    Box,
    CoordinateChange,
    LearningSettings,
    MPCSettings,
    Problem,
)

PROBLEM_FORMAT = "fpl-verify/problem/1"
POLICY_FORMAT = "fpl-verify/policy/1"
MAX_FILE_BYTES = 50_000_000
MAX_JSON_DEPTH = 40


# --- strict JSON ----------------------------------------------------------------------


class _BadNumber:
    """A JSON number that is no finite double, kept (with its spelling) until the walk
    over the parsed value can name its JSON path."""

    def __init__(self, text: str, why: str):
        self.text, self.why = text, why


def _no_constants(name: str) -> _BadNumber:
    return _BadNumber(name, "is not allowed in a file (numbers must be finite)")


def _decimal(text: str) -> float | _BadNumber:
    """A JSON decimal by the number rule: the double nearest its spelling; a spelling
    beyond the double range (``1e999``, which ``json`` reads as inf) or a nonzero one
    that underflows to 0 (``1e-999``) is refused."""
    v = float(text)
    if math.isinf(v):
        return _BadNumber(text, "is beyond the double range (the largest double is "
                          "1.7976931348623157e308)")
    if v == 0 and any(ch in "123456789" for ch in text.lower().partition("e")[0]):
        return _BadNumber(text, "is nonzero but underflows to 0 as a double")
    return v


def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise BadInput(f"duplicate key {k!r}")
        out[k] = v
    return out


def _depth(obj, limit: int) -> None:
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if d > limit:
            raise BadInput(f"JSON is nested deeper than {limit} levels")
        if isinstance(o, dict):
            stack.extend((v, d + 1) for v in o.values())
        elif isinstance(o, list):
            stack.extend((v, d + 1) for v in o)


def loads_strict(text: str) -> object:
    """Parse JSON text strictly; raises BadInput (no path)."""
    if len(text) > MAX_FILE_BYTES:
        raise BadInput(f"file is larger than {MAX_FILE_BYTES} bytes")
    # Nesting is bounded before json recursion could overflow the stack.
    depth = max_depth = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            max_depth = max(max_depth, depth)
            if max_depth > MAX_JSON_DEPTH:
                raise BadInput(f"JSON is nested deeper than {MAX_JSON_DEPTH} levels")
        elif ch in "]}":
            depth -= 1
    try:
        obj = json.loads(text, parse_constant=_no_constants, parse_float=_decimal,
                         object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise BadInput(f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except (ValueError, RecursionError) as exc:
        raise BadInput(f"not valid JSON: {exc}") from None
    _check_floats(obj)
    return obj


def _check_floats(obj) -> None:
    """Every number is a finite double: no overflowing or underflowing literal, no NaN
    or Infinity token, no integer beyond the range of a double (``float(10**400)``
    would raise deep inside a loader). The error names the JSON path."""
    stack = [(obj, "$")]
    while stack:
        o, path = stack.pop()
        if isinstance(o, _BadNumber):
            raise BadInput(f"number {o.text[:40]} {o.why}", path=path)
        if isinstance(o, float) and not np.isfinite(o):
            raise BadInput("numbers must be finite (overflowing literal)", path=path)
        if isinstance(o, int) and not isinstance(o, bool):
            try:
                float(o)  # rounds to nearest, like any decimal spelling
            except OverflowError:
                raise BadInput(f"integer {str(o)[:20]}... is beyond the double range",
                               path=path) from None
        if isinstance(o, dict):
            stack.extend((v, _child(path, k)) for k, v in o.items())
        elif isinstance(o, list):
            stack.extend((v, f"{path}[{i}]") for i, v in enumerate(o))


_PLAIN_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _child(path: str, key: str) -> str:
    return f"{path}.{key}" if _PLAIN_KEY.match(key) else f"{path}[{json.dumps(key)[:60]}]"


def read_bytes_capped(path: str | os.PathLike, limit: int = MAX_FILE_BYTES) -> bytes:
    """A file's bytes, refusing more than ``limit`` (BadInput, also for unreadable files).

    Reads at most ``limit + 1`` bytes whatever the size the file system reports: files
    in /proc report 0 and can be endless (/proc/self/pagemap), devices never end."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(limit + 1)
    except OSError as exc:
        raise BadInput(f"cannot read file: {exc.strerror or exc}", file=str(path)) from None
    if len(raw) > limit:
        raise BadInput(f"file is larger than {limit} bytes", file=str(path))
    return raw


def read_json(path: str | os.PathLike) -> object:
    p = Path(path)
    try:
        if p.stat().st_size > MAX_FILE_BYTES:
            raise BadInput(f"file is larger than {MAX_FILE_BYTES} bytes", file=str(path))
    except OSError as exc:
        raise BadInput(f"cannot read file: {exc.strerror}", file=str(path)) from None
    raw = read_bytes_capped(p)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise BadInput("file is not UTF-8 text", file=str(path)) from None
    try:
        return loads_strict(text)
    except BadInput as exc:
        raise exc.located(file=str(path)) from None


def write_json_atomic(path: str | os.PathLike, obj: object) -> None:
    """Write JSON to a temporary file in the same directory, fsync, then rename."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(obj, fh, indent=1, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def sha256_file(path: str | os.PathLike) -> str:
    """Hash of a file's bytes (at most MAX_FILE_BYTES of them, else BadInput)."""
    return hashlib.sha256(read_bytes_capped(path)).hexdigest()


def sha256_json(obj: object) -> str:
    """Hash of a JSON value in canonical form (sorted keys, no spaces)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


# --- schema -----------------------------------------------------------------------


@cache
def _schema_text(kind: str) -> str:
    return resources.files("fpl_verify").joinpath(f"schema/{kind}.schema.json").read_text()


@cache
def _validator(kind: str):
    import jsonschema

    schema = json.loads(_schema_text(kind))
    cls = jsonschema.validators.validator_for(schema)
    return cls(schema)


def validate_schema(obj: object, kind: str, file: str | None = None) -> None:
    """Validate against the shipped schema; the first error (by path) is reported. A
    document that passed before (the same value, schema and jsonschema) is not validated
    again (:mod:`fpl_verify.schema_cache`: the next process skips importing jsonschema)."""
    if schema_cache.passed(obj, kind, _schema_text(kind)):
        return
    errors = sorted(_validator(kind).iter_errors(obj), key=lambda e: list(map(str, e.path)))
    if not errors:
        schema_cache.record(obj, kind, _schema_text(kind))
    if errors:
        e = min(errors, key=lambda e: (len(e.path), list(map(str, e.path))))
        best = _deepest(e)
        msg = best.message
        shown = repr(best.instance)
        if len(shown) > 60:  # keep the line short: elide the offending value, keep the reason
            msg = msg.replace(shown, shown[:40] + "...")
        if len(msg) > 200:
            msg = msg[:200] + "..."
        raise BadInput(f"schema: {msg}", file=file, path=best.json_path)


def _deepest(error):
    """For oneOf/anyOf failures, the most specific sub-error reads better."""
    if error.context:
        return _deepest(max(error.context, key=lambda e: len(e.path)))
    return error


# --- problems ---------------------------------------------------------------------


def _scalar(value, symbols, path: str) -> float:
    try:
        e = parse(value, symbols)
    except BadInput as exc:
        raise exc.located(path_prefix=path) from None
    if e.free_symbols:
        raise BadInput("must be a constant expression", path=path)
    # the number rule: the double nearest the value (exactly rounded for a rational)
    try:
        v = int(e.p) / int(e.q) if e.is_Rational else float(e.evalf(60))
    except OverflowError:
        raise BadInput("is beyond the double range", path=path) from None
    except (TypeError, ValueError):
        raise BadInput("is not a real constant", path=path) from None
    if not np.isfinite(v):
        raise BadInput("is not finite (beyond the double range)", path=path)
    return v


def _vector(values, symbols, path: str) -> tuple[float, ...]:
    return tuple(_scalar(v, symbols, f"{path}[{i}]") for i, v in enumerate(values))


def _box(d, symbols, path: str) -> Box:
    try:
        return Box(_vector(d["lo"], symbols, f"{path}.lo"), _vector(d["hi"], symbols, f"{path}.hi"))
    except BadInput as exc:
        raise exc if exc.path else exc.located(path_prefix=path) from None


def problem_from_dict(d: Mapping, file: str | None = None) -> Problem:
    """Build a Problem from a parsed problem file; every failure names its JSON path."""
    try:
        return _problem_from_dict(d, file)
    except BadInput as exc:
        raise exc.located(file=file) from None


def _problem_from_dict(d: Mapping, file: str | None) -> Problem:
    validate_schema(d, "problem", file)
    symbols: dict[str, sp.Expr] = {}
    states, inputs = [], []
    for key, out in (("states", states), ("inputs", inputs)):
        for i, name in enumerate(d[key]):
            try:
                check_name(name, key[:-1])
            except BadInput as exc:
                raise exc.located(path_prefix=f"$.{key}[{i}]") from None
            if name in symbols:
                raise BadInput(f"name {name!r} is declared twice", path=f"$.{key}[{i}]")
            symbols[name] = sp.Symbol(name, real=True)
            out.append(symbols[name])
    constants_symbols = {}
    constants = []
    for name, text in d.get("constants", {}).items():
        path = f"$.constants.{name}"
        try:
            check_name(name, "constant")
        except BadInput as exc:
            raise exc.located(path_prefix=path) from None
        if name in symbols or name in constants_symbols:
            raise BadInput(f"constant {name!r} clashes with a declared name", path=path)
        try:
            value = parse(text, constants_symbols)
        except BadInput as exc:
            raise exc.located(path_prefix=path) from None
        constants_symbols[name] = value
        constants.append((name, value))
    all_symbols = symbols | constants_symbols
    dyn = d["dynamics"]
    names = [s.name for s in states]
    missing = [n for n in names if n not in dyn]
    extra = [k for k in dyn if k not in names]
    if missing:
        raise BadInput(f"no equation for state(s) {missing}", path="$.dynamics")
    if extra:
        raise BadInput(f"equation(s) for undeclared state(s) {extra}", path="$.dynamics")
    dynamics = []
    for name in names:
        try:
            dynamics.append(parse(dyn[name], all_symbols))
        except BadInput as exc:
            raise exc.located(path_prefix=f"$.dynamics.{name}") from None
    mpc = d["mpc"]
    basis = None
    if "basis" in d:
        spec = d["basis"]
        state_syms = {s.name: s for s in states} | constants_symbols
        if isinstance(spec, str):
            basis = BasisSpec(tuple(states), 1, spec == "affine")
        else:
            terms = []
            for i, t in enumerate(spec.get("terms", names)):
                try:
                    terms.append(parse(t, state_syms))
                except BadInput as exc:
                    raise exc.located(path_prefix=f"$.basis.terms[{i}]") from None
            basis = BasisSpec(tuple(terms), spec.get("degree", 1), spec.get("constant", True))
    learning = d.get("learning", {})
    coordinates = None
    if "coordinates" in d:
        c = d["coordinates"]
        coordinates = CoordinateChange(
            _vector(c["state_shift"], constants_symbols, "$.coordinates.state_shift"),
            _vector(c["state_scale"], constants_symbols, "$.coordinates.state_scale"),
            _vector(c["input_shift"], constants_symbols, "$.coordinates.input_shift"),
        )
    eq = d.get("equilibrium", {})
    return Problem(
        name=d["name"],
        states=tuple(states),
        inputs=tuple(inputs),
        dynamics=tuple(dynamics),
        domain=_box(d["domain"], constants_symbols, "$.domain"),
        input_box=_box(d["input_box"], constants_symbols, "$.input_box"),
        initial_set=_box(d["initial_set"], constants_symbols, "$.initial_set"),
        goal_set=_box(d["goal_set"], constants_symbols, "$.goal_set"),
        horizon=float(d["horizon"]),
        mpc=MPCSettings(
            tuple(mpc["stage_weights"]),
            tuple(mpc["terminal_weights"]),
            float(mpc["step"]),
            mpc["horizon"],
            mpc.get("integrator", "rk4"),
        ),
        coordinates=coordinates,
        basis=basis,
        learning=LearningSettings(
            lam=float(learning.get("lambda", 0.5)),
            theta_bound=float(learning.get("theta_bound", 100.0)),
            min_radius=float(learning.get("min_radius", 1e-4)),
        ),
        equilibrium_state=_vector(eq["state"], constants_symbols, "$.equilibrium.state")
        if "state" in eq
        else None,
        equilibrium_input=_vector(eq["input"], constants_symbols, "$.equilibrium.input")
        if "input" in eq
        else None,
        description=d.get("description", ""),
        constants=tuple(constants),
    )


def load_problem(path: str | os.PathLike) -> Problem:
    obj = read_json(path)
    if not isinstance(obj, dict):
        raise BadInput("expected a JSON object", file=str(path), path="$")
    return problem_from_dict(obj, str(path))


def _box_dict(b: Box) -> dict:
    return {"lo": list(b.lo), "hi": list(b.hi)}


def problem_to_dict(p: Problem) -> dict:
    """The file form of a problem (constants are written as already substituted)."""
    d = {
        "format": PROBLEM_FORMAT,
        "name": p.name,
        "description": p.description,
        "states": [s.name for s in p.states],
        "inputs": [s.name for s in p.inputs],
        "dynamics": {s.name: to_text(e) for s, e in zip(p.states, p.dynamics)},
        "domain": _box_dict(p.domain),
        "input_box": _box_dict(p.input_box),
        "initial_set": _box_dict(p.initial_set),
        "goal_set": _box_dict(p.goal_set),
        "horizon": p.horizon,
        "equilibrium": {"state": list(p.equilibrium_state), "input": list(p.equilibrium_input)},
        "mpc": {
            "stage_weights": list(p.mpc.stage_weights),
            "terminal_weights": list(p.mpc.terminal_weights),
            "step": p.mpc.step,
            "horizon": p.mpc.horizon,
            "integrator": p.mpc.integrator,
        },
        "learning": {
            "lambda": p.learning.lam,
            "theta_bound": p.learning.theta_bound,
            "min_radius": p.learning.min_radius,
        },
    }
    if p.coordinates is not None:
        c = p.coordinates
        d["coordinates"] = {
            "state_shift": list(c.state_shift),
            "state_scale": list(c.state_scale),
            "input_shift": list(c.input_shift),
        }
    if p.basis is not None:
        d["basis"] = {
            "terms": [to_text(t) for t in p.basis.terms],
            "degree": p.basis.degree,
            "constant": p.basis.constant,
        }
    return d


# --- policies ---------------------------------------------------------------------


def basis_to_spec(b: Basis, problem: Problem) -> dict | str:
    if b.degree == 1 and tuple(b.terms) == tuple(problem.states):
        return "affine" if b.constant else "linear"
    return {"terms": [to_text(t) for t in b.terms], "degree": b.degree, "constant": b.constant}


def policy_from_dict(d: Mapping, file: str | None = None, base_dir: Path | None = None) -> Policy:
    try:
        return _policy_from_dict(d, file, base_dir)
    except BadInput as exc:
        raise exc.located(file=exc.file or file) from None


def _policy_from_dict(d: Mapping, file: str | None, base_dir: Path | None) -> Policy:
    validate_schema(d, "policy", file)
    ref = d["problem"]
    if "path" in ref:
        ppath = Path(ref["path"])
        if not ppath.is_absolute():
            ppath = (base_dir or Path(".")) / ppath
        if not ppath.is_file():
            raise BadInput(f"problem file {ref['path']!r} not found", path="$.problem.path")
        digest = sha256_file(ppath)
        if digest != ref["sha256"]:
            raise BadInput(
                f"problem file {ref['path']!r} has changed (sha256 {digest[:12]}..., "
                f"the policy expects {ref['sha256'][:12]}...)",
                path="$.problem.sha256",
            )
        problem = load_problem(ppath)
    else:
        try:
            problem = problem_from_dict(ref, None)
        except BadInput as exc:
            raise BadInput(exc.problem, path=(exc.path or "$").replace("$", "$.problem", 1)) from None

    def term(t, i):
        syms = {s.name: s for s in problem.states} | dict(problem.constants)
        try:
            return parse(t, syms)
        except BadInput as exc:
            raise exc.located(path_prefix=f"$.basis.terms[{i}]") from None

    basis = basis_from_spec(problem, d["basis"], term)
    try:
        theta = np.array(d["theta"], dtype=float)
    except (ValueError, TypeError, OverflowError):  # ragged rows
        raise BadInput("theta must be a matrix: one row of numbers per input, all of the "
                       "same length", path="$.theta") from None
    return Policy(problem, basis, theta, d.get("provenance", {}), d.get("learning"))


def load_policy(path: str | os.PathLike) -> Policy:
    obj = read_json(path)
    if not isinstance(obj, dict):
        raise BadInput("expected a JSON object", file=str(path), path="$")
    return policy_from_dict(obj, str(path), Path(path).resolve().parent)


def provenance(**extra) -> dict:
    now = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
    return {"tool": f"fpl-verify {__version__}", "date": now} | extra


def policy_to_dict(policy: Policy, problem_ref: str | os.PathLike | None = None,
                   relative_to: Path | None = None) -> dict:
    """File form; ``problem_ref`` is a problem file path to reference (with its sha256),
    else the problem is embedded."""
    if problem_ref is not None:
        ref_path = Path(problem_ref)
        shown = os.path.relpath(ref_path.resolve(), (relative_to or Path.cwd()).resolve())
        problem = {"path": shown, "sha256": sha256_file(ref_path)}
    else:
        problem = problem_to_dict(policy.problem)
    d = {
        "format": POLICY_FORMAT,
        "problem": problem,
        "basis": basis_to_spec(policy.basis, policy.problem),
        "theta": [[float(v) for v in row] for row in policy.theta],
        "provenance": dict(policy.provenance) or provenance(),
    }
    if policy.learning is not None:
        d["learning"] = policy.learning
    return d


def save_policy(policy: Policy, path: str | os.PathLike,
                problem_ref: str | os.PathLike | None = None) -> None:
    write_json_atomic(path, policy_to_dict(policy, problem_ref, Path(path).resolve().parent))


def load_any(path: str | os.PathLike) -> tuple[str, object]:
    """Load a problem or policy file by its ``format`` field: ('problem'|'policy', obj)."""
    obj = read_json(path)
    if not isinstance(obj, dict):
        raise BadInput("expected a JSON object", file=str(path), path="$")
    fmt = obj.get("format")
    if fmt == PROBLEM_FORMAT:
        return "problem", problem_from_dict(obj, str(path))
    if fmt == POLICY_FORMAT:
        return "policy", policy_from_dict(obj, str(path), Path(path).resolve().parent)
    if isinstance(fmt, str) and fmt.startswith("fpl-verify/certificate/"):
        return "certificate", obj
    if isinstance(fmt, str) and fmt.startswith("fpl-verify/reach-certificate/"):
        return "reach certificate", obj
    if isinstance(fmt, str) and fmt.startswith("fpl-verify/composite/"):
        return "composite certificate", obj
    raise BadInput(f"unknown format {str(fmt)[:60]!r}", file=str(path), path="$.format")
