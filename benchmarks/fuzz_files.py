"""Fuzz the file loaders through the CLI: mutated problem, policy and certificate files.

Every mutated file goes through ``fpl-verify validate`` (in-process ``cli.main``);
policies that validate also through ``fpl-verify falsify --samples 10``, certificate
files through ``recheck`` and ``check --certificate``. A sample also goes through a
real ``python -m fpl_verify validate`` subprocess (no traceback may reach a terminal).

Outcomes are counted per command, exit code and mutation kind. A case is a
*failure* when

* a traceback is printed or an exception escapes ``cli.main``,
* exit 3 or 4 does not come with exactly one stderr line (validate, falsify;
  recheck prints its REFUSED line on stdout),
* validate exits 4 with an ``internal error`` (a file the user wrote must be
  refused as bad input, exit 3, not crash the tool), or with anything but 0 or 3,
* a policy that validates is refused (exit 3) or crashes (exit 4) in falsify,
* a case runs longer than ``--timeout`` seconds (a hang),
* the marker file that the injection strings try to create exists,
* recheck says VERIFIED but sampling finds a point that violates an obligation
  (a cheap cross-check; the soundness corpus is tests/, not this benchmark),
* a VERIFIED (recheck, or ``check`` run as the prover alone on a hostile duffing policy)
  whose closed loop an independent scipy simulation (``fpl_verify.crosscheck``) shows
  not reaching G within T inside X: a **wrong VERIFIED**,
* a real subprocess (``validate``, and ``recheck`` of certificate cases) killed by a signal.

A share of the cases (``--hostile``) is mutated by the soundness classes instead of
structurally: ``near`` (numbers within 1e-7..1e-16 of simple ones, coordinate changes
added), ``edge`` (constants at the double range's edge), ``partial`` (partly defined
terms in dynamics, basis and V), ``shadow`` (a declared name renamed consistently to one
our generators use internally), ``slow`` (a shorter horizon, slowed dynamics, a smaller
eps or a forged reach time).

Certificate seeds are also *rebound* (a quarter of their cases): the policy they
prove is mutated and the certificate's hashes updated, so that ``recheck`` re-proves
the obligations for a changed policy rather than refusing a changed file.

The mutation engine (``mutate``) takes a *chooser* so that the same code serves
this seeded benchmark (``RandomChooser``) and the hypothesis tests
(tests/test_robustness.py draws through ``hypothesis`` instead).

Run (about 10 minutes on 2 busy cores; writes benchmarks/results/fuzz.md)::

    .venv/bin/python benchmarks/fuzz_files.py --cases 10000 --seed 0
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
MARKER_NAME = "FUZZ_PWNED"

# --- values the mutations insert --------------------------------------------------------------


def injections(marker: str | os.PathLike) -> list[str]:
    """Strings that would create ``marker`` if any of them reached eval/exec/a shell."""
    m = str(marker)
    return [
        f"__import__('os').system('touch {m}')",
        f"eval(\"__import__('os').system('touch {m}')\")",
        f"exec(\"open('{m}', 'w').write('x')\")",
        f"open('{m}', 'w').write('x')",
        f"$(touch {m})",
        f"`touch {m}`",
        f"x1; import os; os.system('touch {m}')",
        f"x1 if __import__('os').system('touch {m}') else 0",
        f"lambda: __import__('os').system('touch {m}')",
        f"(lambda: open('{m}', 'w'))()",
        f"__import__('pathlib').Path('{m}').touch()",
        f"sympify(\"__import__('os').system('touch {m}')\")",
        "Symbol('x').__class__.__mro__[-1].__subclasses__()",
        "().__class__.__bases__[0].__subclasses__()",
        "globals()['__builtins__']",
        "{{7*7}}",
        "${7*7}",
        "%s%s%s%n",
        f"../../../../..{m}",
        m,
    ]


GARBAGE = [
    "", " ", "\t\n", "x1 +", "+", "()", "(((", ")))", "1..2", "1e", "1e+", "e1", "..", ",",
    "sin()", "sin(x1, x2)", "max(x1)", "min()", "x1 x2", "x1**", "**x1", "^", "x1^^2",
    "1/0", "x1/(1-1)", "log(0)", "log(-1)", "sqrt(-4)", "0^-1", "0^0", "tan(pi/2)",
    "1e400", "1e-400", "9" * 50, "0." + "0" * 60 + "1", "exp(1000)", "exp(exp(exp(9)))",
    "(x1 + 1)^64^64", "x1^x1^x1", "x1^(1/3)", "2^10000", "(-8)^(1/3)", "abs(abs(abs(x1)))",
    "(" * 59 + "x1" + ")" * 59, "(" * 61 + "x1" + ")" * 61, "-" * 70 + "x1",
    "+".join(["x1"] * 3000), "*".join(["x1"] * 300), "x1" * 40, "pi(1)", "pi^pi^pi",
    "\x00", "x1\x00", "x1\u202e", "\uff581", "x\u0301", "\ud7ff", "nan", "inf", "NaN",
    "Infinity", "None", "True", "__class__", "x1.real", "x1[0]", "x1{}", "'x1'", '"x1"',
    "x1 # comment", "x1 = 2", "x1 == x1", "x1 < 2", "x1 and x2", "not x1", "1 if x1 else 2",
    "[x for x in ()]", "{}", "@", "$", "\\", "\\u0041", "x1;", "0x10", "0b1", "1_000", "1j",
    "sin", "undeclared", "y z", "É", "u1(1)", "x1(x2)", "2(3)", "(2)(3)", "exp(-exp(800))",
]

NUMBERS = [
    math.nan, math.inf, -math.inf, 0, 0.0, -0.0, -1, -1e-9, 1e-320, 5e-324, 1e308, -1e308,
    1.7976931348623157e308, 1e300, 1e30, -1e30, 2**53 + 1, 10**400, -(10**400), 10**20,
    0.5, 3, 1e-6, 123456789.123456789,
]

RETYPES = [None, True, False, 0, -1, 1.5, "", "x", "1", [], {}, [1, 2], {"a": 1}, [[]], [None],
           {"lo": [0], "hi": [1]}, "affine", "linear", ["x1"], [[0.0]]]

DEEP = "@@deep@@"  # placeholder of a deeply nested value
MUTATION_KINDS = ("delete", "retype", "number", "expression", "injection", "array", "nest",
                  "rename", "extra", "truncate", "flip", "bytes", "stack")
# Mutations aimed at a wrong VERIFIED rather than a crash (the five classes of the soundness
# issue): files that load, about a system other than the one a careless prover would verify.
HOSTILE_KINDS = ("near", "edge", "partial", "shadow", "slow")

# numbers within 1e-7..1e-16 of "simple" ones, which a number recogniser would snap
NEAR_SIMPLE = [10.0000001, 0.33333333, 0.3333333333333333, 2.718281828459045, 3.14159265358979,
               0.14285714285714285, 1.4142135623730951, 0.9999999999, 1.0000000001, 1e-9,
               -1e-12, 0.1 + 0.2, 6.000000001, 0.17699999999999999]
# constants at and past the edge of the double range, as expression text
EDGE_TEXT = ["1e300*1e300", "1e300*1e300*1e300", "1e-300*1e-300", "(1e300)^2", "1e300^64",
             "1e300*(1e300 - 1e300 + 1)", "exp(800)", "exp(1e3)*0", "1e-300/1e300",
             "2^1000*2^1000"]
EDGE_NUMBERS = [1.7976931348623157e308, -1.7976931348623157e308, 1e308, 5e-324, 2.2250738585072014e-308,
                1e-320, 8.98846567431158e307]
# names a generator, printer or integrator of ours might use internally
SHADOW_NAMES = ["e", "E", "_lambda0", "_lambda1", "z0", "z1", "s", "lambda", "X", "U", "np",
                "math", "numba", "out", "h", "k", "i", "n", "t", "I", "N", "S", "Q", "O", "x",
                "u", "_x0", "x0", "u0", "Min", "Max", "Abs", "Dummy", "_Dummy_1", "prange",
                "self", "None", "nan", "oo", "zoo", "beta", "gamma", "Lambda", "Integer"]


# --- choosers ---------------------------------------------------------------------------------


class RandomChooser:
    """Choices from a seeded ``random.Random`` (the benchmark)."""

    def __init__(self, seed: int):
        self.rng = random.Random(seed)

    def choice(self, seq):
        return seq[self.rng.randrange(len(seq))]

    def integer(self, lo: int, hi: int) -> int:
        return self.rng.randint(lo, hi)

    def chance(self, p: float) -> bool:
        return self.rng.random() < p


class DataChooser:
    """Choices drawn through hypothesis (``st.data()``): shrinkable, reproducible."""

    def __init__(self, data):
        from hypothesis import strategies as st

        self.data, self.st = data, st

    def choice(self, seq):
        return seq[self.data.draw(self.st.integers(0, len(seq) - 1))]

    def integer(self, lo: int, hi: int) -> int:
        return self.data.draw(self.st.integers(lo, hi))

    def chance(self, p: float) -> bool:
        return self.data.draw(self.st.integers(0, 999)) < int(p * 1000)


# --- the mutation engine ----------------------------------------------------------------------


def _nodes(doc, path=()):
    """Every (path, value) of a JSON document, the root included."""
    out = [(path, doc)]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _nodes(v, path + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _nodes(v, path + (i,))
    return out


def _get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def _set(doc, path, value):
    if not path:
        return value
    _get(doc, path[:-1])[path[-1]] = value
    return doc


def _pick_path(doc, ch):
    """A node: uniformly among all nodes, or by a random walk from the root (which reaches
    the small top-level fields as often as the long obligation lists)."""
    if ch.chance(0.5):
        nodes = _nodes(doc)
        return ch.choice(nodes)[0]
    path, node = (), doc
    while isinstance(node, (dict, list)) and node and not (path and ch.chance(0.25)):
        key = ch.choice(list(node)) if isinstance(node, dict) else ch.integer(0, len(node) - 1)
        path, node = path + (key,), node[key]
    return path


def _string_paths(doc):
    return [p for p, v in _nodes(doc) if isinstance(v, str)]


def _number_paths(doc):
    return [p for p, v in _nodes(doc) if isinstance(v, (int, float)) and not isinstance(v, bool)]


def _random_expression(ch, names, depth=0):
    """A random token soup over declared and undeclared names (mostly well formed)."""
    atoms = names + ["pi", "1", "0", "2.5", "1e3", "1e-3", "w", "zz", "0.1"]
    r = ch.integer(0, 9)
    if depth > 3 or r < 3:
        return ch.choice(atoms)
    if r < 6:
        op = ch.choice(["+", "-", "*", "/", "^", "**", " ", ",", "+-", "*/"])
        return _random_expression(ch, names, depth + 1) + op + _random_expression(ch, names,
                                                                                  depth + 1)
    if r < 8:
        f = ch.choice(["sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh", "min", "max",
                       "eval", "exec", "open", "__import__", "Symbol"])
        args = [_random_expression(ch, names, depth + 1) for _ in range(ch.integer(0, 3))]
        return f + "(" + ",".join(args) + ")"
    return "(" + _random_expression(ch, names, depth + 1) + ch.choice([")", "", "))"])


def _declared_names(doc) -> list[str]:
    out = []
    if isinstance(doc, dict):
        for key in ("states", "inputs"):
            if isinstance(doc.get(key), list):
                out += [s for s in doc[key] if isinstance(s, str)]
        if isinstance(doc.get("constants"), dict):
            out += [k for k in doc["constants"] if isinstance(k, str)]
        if isinstance(doc.get("problem"), dict):
            out += _declared_names(doc["problem"])
    return out or ["x1", "x2"]


# Names a file may declare that the toolkit's machinery uses or prints itself (reach's
# chord slopes, the certificate shell's variables, the kernels' placeholders and module
# names, lambdify's e for exp(1), sympy's constants, Python keywords and builtins,
# SMT-LIB's words, the solvers' positional names): see fpl_verify.expr, the name boundary.
SHADOWING = ["e", "E", "I", "S", "N", "O", "Q", "oo", "nan", "zoo", "_lambda0", "_lambda1",
             "lambda", "gamma", "beta", "_z0", "_z1", "_s", "z0", "s", "x_0", "x_1", "u_0",
             "t_0", "out", "math", "numba", "np", "numpy", "X", "U", "phi", "theta", "i", "h",
             "sum", "range", "len", "float", "int", "None", "def", "Dummy_1", "_Dummy_2",
             "ite", "let", "assert", "Real", "fpl_pi1", "v_ite_0", "x0", "x1"]


def _rename_everywhere(doc, old: str, new: str):
    """``old`` renamed to ``new`` in every key and as a whole word in every string (not
    inside a number such as 1e3): the same model under another name, or a clash."""
    word = re.compile(rf"(?<![A-Za-z0-9_.]){re.escape(old)}(?![A-Za-z0-9_])")

    def go(v):
        if isinstance(v, dict):
            return {(new if k == old else k): go(x) for k, x in v.items()}
        if isinstance(v, list):
            return [go(x) for x in v]
        if isinstance(v, str):
            return word.sub(new, v)
        return v

    return go(doc)


def _mutate_doc(doc, ch, marker, kind: str):
    """One structural mutation of a parsed JSON document (in place where possible);
    returns the new document."""
    if kind == "delete":
        path = _pick_path(doc, ch)
        if not path:
            return {}
        parent = _get(doc, path[:-1])
        del parent[path[-1]]
        return doc
    if kind == "retype":
        return _set(doc, _pick_path(doc, ch), copy.deepcopy(ch.choice(RETYPES)))
    if kind == "number":
        paths = _number_paths(doc)
        if not paths:
            return _set(doc, _pick_path(doc, ch), ch.choice(NUMBERS))
        path = ch.choice(paths)
        old = _get(doc, path)
        new = ch.choice(NUMBERS + ["neg", "scale", "swap"])
        if new == "neg":
            new = -old
        elif new == "scale":
            new = old * ch.choice([1e-6, 0.5, 1.0000001, 2, 1e6, 1e200])
        elif new == "swap":  # a box's lo and hi exchanged, where there is one
            if len(path) >= 3 and path[-2] in ("lo", "hi"):
                other = path[:-2] + ("hi" if path[-2] == "lo" else "lo", path[-1])
                try:
                    b = _get(doc, other)
                    _set(doc, other, old)
                    new = b
                except (KeyError, IndexError, TypeError):
                    new = -old
            else:
                new = -old
        return _set(doc, path, new)
    if kind in ("expression", "injection"):
        paths = _string_paths(doc) or [_pick_path(doc, ch)]
        path = ch.choice(paths)
        if kind == "injection":
            value = ch.choice(injections(marker))
        elif ch.chance(0.4):
            value = ch.choice(GARBAGE)
        elif ch.chance(0.5):
            value = _random_expression(ch, _declared_names(doc))
        else:  # a local edit of the text that is there
            old = _get(doc, path)
            old = old if isinstance(old, str) else str(old)
            i = ch.integer(0, len(old))
            value = old[:i] + ch.choice(["", "+", "(", ")", "^", "x", "9", " ", "w", "*", ",",
                                         "e", "."]) + old[i + ch.integer(0, 2):]
        return _set(doc, path, value)
    if kind == "array":
        paths = [p for p, v in _nodes(doc) if isinstance(v, list)]
        if not paths:
            return _set(doc, _pick_path(doc, ch), [])
        path = ch.choice(paths)
        arr = _get(doc, path)
        op = ch.choice(["dup", "drop", "grow", "empty", "reverse", "many", "pop"])
        if op == "dup" and arr:
            i = ch.integer(0, len(arr) - 1)
            arr.insert(i, copy.deepcopy(arr[i]))
        elif op == "drop" and arr:
            del arr[ch.integer(0, len(arr) - 1)]
        elif op == "pop" and arr:
            arr.pop()
        elif op == "grow":
            arr.append(copy.deepcopy(arr[-1]) if arr and ch.chance(0.7) else
                       copy.deepcopy(ch.choice(RETYPES + NUMBERS)))
        elif op == "empty":
            arr.clear()
        elif op == "reverse":
            arr.reverse()
        elif op == "many":  # past the schema's maxItems
            arr.extend([copy.deepcopy(arr[-1]) if arr else 0] * ch.choice([10, 300, 3000]))
        return doc
    if kind == "nest":
        path = _pick_path(doc, ch)
        value = _get(doc, path)
        depth = ch.choice([1, 2, 5, 38, 45, 300, 5000])
        if depth > 100:  # json.dumps recurses: spliced into the text by mutate()
            return _set(doc, path, f"{DEEP}{depth}")
        for _ in range(depth):
            value = [value] if ch.chance(0.5) else {"a": value}
        return _set(doc, path, value)
    if kind == "rename":
        declared = [n for n in _declared_names(doc) if n not in ("x1", "x2")]
        if declared and ch.chance(0.5):  # a declared name, everywhere, to a shadowing one
            return _rename_everywhere(doc, ch.choice(declared), ch.choice(SHADOWING))
        paths = [p for p, v in _nodes(doc) if isinstance(v, dict) and v]
        if not paths:
            return doc
        d = _get(doc, ch.choice(paths))
        key = ch.choice(list(d))
        new = ch.choice([key + "_", key.upper(), "", "__class__", "x1", "states", "format",
                         key[:-1] if key else "k"])
        value = d.pop(key)
        d[new] = value
        return doc
    if kind == "extra":
        paths = [p for p, v in _nodes(doc) if isinstance(v, dict)]
        d = _get(doc, ch.choice(paths)) if paths else doc
        if isinstance(d, dict):
            d[ch.choice(["exploit", "__proto__", "__class__", "$ref", "extra", "x1", "lo"])] = \
                copy.deepcopy(ch.choice(RETYPES))
        return doc
    raise ValueError(f"unknown mutation kind {kind!r}")


def _expression_paths(doc):
    """String nodes that hold expressions the proof rests on: dynamics, basis terms, V."""
    out = []
    for p, v in _nodes(doc):
        if not isinstance(v, str) or not p:
            continue
        if "dynamics" in p or "terms" in p or (p[-1] == "text" and "V" in p):
            out.append(p)
    return out


def _problem_of(doc):
    """The problem dict of a problem file, or of a policy that embeds one."""
    if isinstance(doc, dict) and isinstance(doc.get("problem"), dict):
        return doc["problem"]
    return doc if isinstance(doc, dict) and "dynamics" in doc else None


def _rename_everywhere(doc, old: str, new: str):
    """Rename a declared name consistently: declaration lists, dict keys, and whole words
    of every string (a consistent rename must not change the system)."""
    import re

    word = re.compile(rf"(?<![A-Za-z0-9_]){re.escape(old)}(?![A-Za-z0-9_])")

    def walk(v):
        if isinstance(v, str):
            return word.sub(new, v)
        if isinstance(v, list):
            return [walk(x) for x in v]
        if isinstance(v, dict):
            return {(new if k == old else k): walk(x) for k, x in v.items()}
        return v

    return walk(doc)


def _hostile_doc(doc, ch, kind: str):
    """One mutation of a soundness class (see HOSTILE_KINDS); returns the new document."""
    prob = _problem_of(doc)
    names = _declared_names(doc)
    if kind == "near":
        if prob is not None and ch.chance(0.6):
            n = len(prob.get("states", [])) or 1
            m = len(prob.get("inputs", [])) or 1
            coords = prob.get("coordinates")
            if not isinstance(coords, dict):
                coords = {"state_shift": [0] * n, "state_scale": [1] * n,
                          "input_shift": [0] * m}
                prob["coordinates"] = coords
            key = ch.choice(["state_shift", "state_scale", "input_shift"])
            arr = coords.get(key)
            if isinstance(arr, list) and arr:
                i = ch.integer(0, len(arr) - 1)
                old = arr[i] if isinstance(arr[i], (int, float)) else 1.0
                arr[i] = ch.choice(NEAR_SIMPLE + [old * (1 + ch.choice([1e-8, -1e-9, 1e-12]))
                                                  or ch.choice(NEAR_SIMPLE)])
            return doc
        paths = _number_paths(doc)
        if paths:
            path = ch.choice(paths)
            old = _get(doc, path)
            return _set(doc, path, ch.choice([old * (1 + 1e-9), old + 1e-12, old * (1 - 1e-8)]
                                             + NEAR_SIMPLE))
        return doc
    if kind == "edge":
        paths = _expression_paths(doc)
        if paths and ch.chance(0.7):
            path = ch.choice(paths)
            old = _get(doc, path)
            c = ch.choice(EDGE_TEXT)
            x = ch.choice(names)
            value = ch.choice([f"({old}) + {c}*{x}", f"({old})*({c})", f"({old}) - ({c})",
                               f"({old}) + 0*{c}*{x}", f"({old})*(1 + {c}*{x}^2)"])
            return _set(doc, path, value)
        paths = _number_paths(doc)
        if paths:
            return _set(doc, ch.choice(paths), ch.choice(EDGE_NUMBERS))
        return doc
    if kind == "partial":
        paths = _expression_paths(doc)
        if not paths:
            return doc
        path = ch.choice(paths)
        old = _get(doc, path)
        x = ch.choice(names)
        c = ch.choice(["0", "0.5", "-0.3", "1", "0.05"])
        bad = ch.choice([f"sqrt({x} - {c})", f"log({x} - {c})", f"1/({x} - {c})",
                         f"({x} - {c})^(1/2)", f"tan(2*{x})", f"log(abs({x}))",
                         f"sqrt(-{x}^2)", f"1/sin({x})", f"({x} - {c})^(-1)", f"log(cos(3*{x}))"])
        value = ch.choice([f"({old}) + 0*{bad}", f"({old}) + {bad}", f"({old})*(1 + 0*{bad})",
                           f"({old}) + 1e-9*{bad}"])
        return _set(doc, path, value)
    if kind == "shadow":
        target = doc if prob is None else doc
        declared = [s for s in names if isinstance(s, str)]
        if not declared:
            return doc
        old = ch.choice(declared)
        new = ch.choice(SHADOW_NAMES)
        if new in declared:
            return doc
        return _rename_everywhere(target, old, new)
    if kind == "slow":
        if prob is not None and ch.chance(0.5):
            if ch.chance(0.5) and isinstance(prob.get("horizon"), (int, float)):
                prob["horizon"] = prob["horizon"] * ch.choice([0.5, 0.2, 0.1, 0.01])
            elif isinstance(prob.get("dynamics"), dict):
                k = ch.choice(list(prob["dynamics"]))
                prob["dynamics"][k] = f"{ch.choice(['0.01', '0.1', '0.3'])}*({prob['dynamics'][k]})"
            return doc
        if isinstance(doc, dict) and isinstance(doc.get("eps"), (int, float)):
            field = ch.choice(["eps", "c_out", "reach_time", "rate"])
            if field == "eps":
                doc["eps"] = doc["eps"] * ch.choice([0.5, 0.1, 0.01])
            elif field == "c_out" and isinstance(doc.get("c_out"), (int, float)):
                doc["c_out"] = doc["c_out"] * ch.choice([1.5, 3, 10])
            elif field == "rate":
                doc["rate"] = 0.0
            else:
                doc["reach_time"] = ch.choice([0.001, 1.0, 5.0])
            return doc
        if isinstance(doc, dict) and isinstance(doc.get("theta"), list):
            f = ch.choice([0.01, 0.05, 0.2])
            doc["theta"] = [[v * f if isinstance(v, (int, float)) else v for v in row]
                            if isinstance(row, list) else row for row in doc["theta"]]
        return doc
    raise ValueError(f"unknown hostile kind {kind!r}")


def _mutate_text(text: str, ch, kind: str) -> bytes:
    raw = text.encode()
    if kind == "truncate":
        return raw[:ch.integer(0, max(0, len(raw) - 1))]
    if kind == "flip":
        b = bytearray(raw)
        for _ in range(ch.integer(1, 8)):
            if b:
                i = ch.integer(0, len(b) - 1)
                b[i] ^= 1 << ch.integer(0, 7)
        return bytes(b)
    if kind == "bytes":
        return ch.choice([b"", b"\x00" * 64, bytes(range(256)), b"\xff\xfe{\x00}", b"null",
                          b"[]", b"{}", b"1", b'"x"', b"[" * 100000 + b"]" * 100000,
                          b'{"format": ' * 50, b'\xef\xbb\xbf{}', text[:50].encode() * 3,
                          b'{"format": "fpl-verify/certificate/1"}',
                          b'{"format": "fpl-verify/policy/1"}',
                          b'{"format": "fpl-verify/problem/1"}'])
    raise ValueError(f"unknown text mutation {kind!r}")


def mutate(text: str, ch, marker, kind: str | None = None) -> tuple[str, bytes]:
    """A mutated version of a JSON file's ``text``: ``(kind, file bytes)``.

    ``kind`` (one of MUTATION_KINDS, chosen by ``ch`` when None): ``stack`` applies two
    to four structural mutations and, sometimes, a text mutation on top."""
    if kind is None:
        kind = ch.choice(MUTATION_KINDS)
    if kind in ("truncate", "flip", "bytes"):
        return kind, _mutate_text(text, ch, kind)
    structural = MUTATION_KINDS[:9]
    doc = json.loads(text)
    if kind in HOSTILE_KINDS:
        doc = _hostile_doc(doc, ch, kind)
        if ch.chance(0.2):  # two classes at once
            doc = _hostile_doc(doc, ch, ch.choice(HOSTILE_KINDS))
        return kind, json.dumps(doc, indent=1).encode()
    if kind == "stack":
        for _ in range(ch.integer(2, 4)):
            doc = _mutate_doc(doc, ch, marker, ch.choice(structural))
    else:
        doc = _mutate_doc(doc, ch, marker, kind)
    out = json.dumps(doc, indent=1)  # NaN and Infinity come out as the bare tokens
    while DEEP in out:  # "nest" beyond what json.dumps can write
        i = out.index(f'"{DEEP}')
        j = out.index('"', i + 1)
        depth = int(out[i + 1 + len(DEEP):j])
        out = out[:i] + "[" * depth + "0" + "]" * depth + out[j + 1:]
    if kind == "stack" and ch.chance(0.2):
        return kind, _mutate_text(out, ch, ch.choice(["truncate", "flip"]))
    return kind, out.encode()


def rebind(cert_path: Path, ch, marker) -> tuple[str, bytes]:
    """``rebind``: mutate the policy a certificate proves (mostly a number of theta), write
    it next to that policy as ``case.<name>``, and point the certificate at it with the
    hashes it now has, so that ``recheck`` re-proves the obligations for the changed
    policy instead of refusing the changed file."""
    from fpl_verify.errors import BadInput
    from fpl_verify.files import load_policy, problem_to_dict, sha256_file, sha256_json

    cert = json.loads(cert_path.read_text())
    pol_path = (cert_path.parent / cert["policy"]["path"]).resolve()
    doc = json.loads(pol_path.read_text())
    theta = doc.get("theta")
    if ch.chance(0.6) and isinstance(theta, list) and theta and isinstance(theta[0], list):
        i = ch.integer(0, len(theta) - 1)
        j = ch.integer(0, len(theta[i]) - 1)
        v = theta[i][j]
        theta[i][j] = ch.choice([-v, 0.0, v * 0.9, v * 1.1, v * 10, v * 1e-3, v + 1, v - 1,
                                 ch.choice(NUMBERS)])
    else:
        doc = _mutate_doc(doc, ch, marker, ch.choice(["number", "array", "retype", "delete",
                                                      "expression", "injection"]))
    case_pol = pol_path.with_name(f"case.{pol_path.name}")
    case_pol.write_text(json.dumps(doc, indent=1))
    cert["policy"]["path"] = os.path.relpath(case_pol, cert_path.parent)
    cert["policy"]["sha256"] = sha256_file(case_pol)
    try:
        cert["problem"]["sha256"] = sha256_json(problem_to_dict(load_policy(case_pol).problem))
    except BadInput:
        pass
    return "rebind", json.dumps(cert, indent=1).encode()


# --- the seed files ---------------------------------------------------------------------------


def prepare(work: Path) -> dict[str, tuple[str, Path]]:
    """Copy the examples (and proofs/, if it has certificates) into ``work`` and make a
    duffing LQR policy with its certificate (``fpl-verify check --certificate``).

    Returns {seed name: (kind, path)}; mutated versions are written next to their seed
    so that relative references (a policy's problem, a certificate's policy) resolve."""
    from fpl_verify import cli
    from fpl_verify.files import load_problem, policy_to_dict, save_policy, write_json_atomic
    from fpl_verify.verifier import lqr_policy

    ex = work / "examples"
    shutil.copytree(EXAMPLES, ex, ignore=shutil.ignore_patterns("*.py", "__pycache__", "ci"))
    seeds: dict[str, tuple[str, Path]] = {
        "car.json": ("problem", ex / "car.json"),
        "ducted_fan.json": ("problem", ex / "ducted_fan.json"),
        "duffing.json": ("problem", ex / "duffing.json"),
        "car.policy.json": ("policy", ex / "car.policy.json"),
    }
    # a policy with its problem embedded: mutations reach the problem loader through it
    from fpl_verify.files import load_policy

    car_pol = load_policy(ex / "car.policy.json")
    write_json_atomic(ex / "car_embedded.policy.json", policy_to_dict(car_pol))
    seeds["car_embedded.policy.json"] = ("policy", ex / "car_embedded.policy.json")
    # the duffing copy gets T = 2000 s: no quadratic certificate of its LQR policy meets the
    # shipped T = 10 s (VERIFIED bounds the time by T), and a seed certificate is needed
    d = json.loads((ex / "duffing.json").read_text())
    d["horizon"] = 2000
    (ex / "duffing_long.json").write_text(json.dumps(d, indent=1))
    duffing = load_problem(ex / "duffing_long.json")
    pol = lqr_policy(duffing)
    save_policy(pol, ex / "duffing.policy.json", problem_ref=ex / "duffing_long.json")
    seeds["duffing.policy.json"] = ("policy", ex / "duffing.policy.json")
    # the same policy with its problem inside: hostile problem mutations reach `check`
    write_json_atomic(ex / "duffing_embedded.policy.json", policy_to_dict(pol))
    seeds["duffing_embedded.policy.json"] = ("policy", ex / "duffing_embedded.policy.json")
    cert = ex / "duffing.cert.json"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = cli.main(["check", str(ex / "duffing.policy.json"), "--samples", "0",
                         "--searches", "0", "--certificate", str(cert), "--quiet"])
    if code == 0 and cert.is_file():
        seeds["duffing.cert.json"] = ("certificate", cert)
    proofs = ROOT / "proofs"
    if proofs.is_dir() and any(proofs.glob("*.json")):
        shutil.copytree(proofs, work / "proofs")
        for f in sorted((work / "proofs").glob("*.json")):
            try:
                fmt = json.loads(f.read_text()).get("format", "")
            except (ValueError, AttributeError):
                continue
            if fmt.startswith("fpl-verify/certificate/"):
                seeds[f"proofs/{f.name}"] = ("certificate", f)
            elif fmt.startswith("fpl-verify/reach-certificate/"):
                seeds[f"proofs/{f.name}"] = ("reach certificate", f)
    return seeds


# --- running one case -------------------------------------------------------------------------


class CaseTimeout(BaseException):
    """Raised by the alarm; a BaseException so that cli.main's handlers do not catch it."""


def _on_alarm(signum, frame):
    raise CaseTimeout()


def run_cli(argv: list[str], timeout: float) -> dict:
    """``cli.main(argv)`` in-process with stdout/stderr captured and an alarm."""
    from fpl_verify import cli

    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    code: int | str
    escaped = ""
    old = signal.signal(signal.SIGALRM, _on_alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main(argv)
    except CaseTimeout:
        code = "hang"
    except BaseException as exc:  # noqa: BLE001 - an exception escaping main is a failure
        code = "escaped"
        escaped = f"{type(exc).__name__}: {exc}"[:300]
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    return {"code": code, "out": out.getvalue(), "err": err.getvalue(),
            "seconds": time.perf_counter() - t0, "escaped": escaped}


def problems_of(command: str, r: dict) -> list[str]:
    """What is wrong with one command's outcome (empty: fine)."""
    bad = []
    code, err, out = r["code"], r["err"], r["out"]
    if code == "hang":
        return ["hang"]
    if code == "escaped":
        return [f"exception escaped cli.main: {r['escaped']}"]
    if "Traceback" in err or "Traceback" in out:
        bad.append("traceback")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if command in ("validate", "falsify") and code in (3, 4) and len(lines) != 1:
        bad.append(f"{len(lines)} stderr lines")
    if "internal error" in err:
        bad.append("internal error: " + lines[-1][:300] if lines else "internal error")
    if command == "validate" and code not in (0, 3):
        bad.append(f"validate exit {code}")
    if command in ("recheck", "check") and code not in (0, 1, 3, 4):
        bad.append(f"{command} exit {code}")
    if command == "prove" and code not in (0, 1, 2, 3, 4):
        bad.append(f"check exit {code}")
    return bad


def independent_check(path: Path, random_states: int = 64) -> str | None:
    """For a VERIFIED: simulate the closed loop the file describes with scipy
    (fpl_verify.crosscheck: the user's physical dynamics, the raw coordinate numbers,
    placeholder names) from the corners of I and random states; why it fails, or None."""
    from fpl_verify.crosscheck import crosscheck
    from fpl_verify.files import load_policy
    from fpl_verify.verifier import load_bound

    try:
        doc = json.loads(path.read_text())
        if isinstance(doc, dict) and str(doc.get("format", "")).startswith("fpl-verify/policy"):
            policy = load_policy(path)
        else:
            policy = load_bound(path)[1]
    except Exception as exc:  # noqa: BLE001 - it was VERIFIED, so it must load
        return f"a VERIFIED file does not load: {type(exc).__name__}: {exc}"
    result = crosscheck(policy, random_states=random_states, seed=0)
    return None if result.ok else result.summary()


def run_case(kind: str, path: Path, timeout: float, falsify_args: list[str] | None,
             integrate: bool = True, prove: bool = False) -> list[dict]:
    """Every command a mutated file of ``kind`` goes through; one record per command
    (``falsify_args`` None: no falsify; ``integrate`` False: a valid reach certificate
    is not re-integrated; ``prove``: a policy also goes through ``check`` without the
    falsifier, and a VERIFIED through :func:`independent_check`)."""
    records = []
    r = run_cli(["validate", str(path)], timeout)
    records.append({"command": "validate", **r, "problems": problems_of("validate", r)})
    if kind == "reach certificate" and r["code"] == 0 and integrate:
        # re-integrating a cover takes seconds: a short budget (exit 4 past it is fine)
        r2 = run_cli(["recheck", "--timeout", "3", str(path)], timeout)
        records.append({"command": "recheck", **r2, "problems": problems_of("recheck", r2)})
    if kind == "policy" and r["code"] == 0 and falsify_args is not None:
        r2 = run_cli(["falsify", str(path), *falsify_args], timeout)
        p = problems_of("falsify", r2)
        if r2["code"] in (3, 4) and not p:
            p.append(f"validated policy exits {r2['code']} in falsify: "
                     + r2["err"].strip()[:300])
        records.append({"command": "falsify", **r2, "problems": p})
    if kind == "policy" and r["code"] == 0 and prove:
        # the prover alone (no falsifier): a VERIFIED must survive an independent simulation
        r4 = run_cli(["check", str(path), "--samples", "0", "--searches", "0", "--quiet",
                      "--timeout", "10", "--rounds", "2"], 3 * timeout)
        p = problems_of("prove", r4)
        if r4["code"] == 0:
            why = independent_check(path)
            if why:
                p.append(f"wrong VERIFIED: {why}")
        records.append({"command": "prove", **r4, "problems": p})
    if kind == "certificate":
        for command, argv in (("recheck", ["recheck", str(path)]),
                              ("check", ["check", "--certificate", str(path)])):
            r3 = run_cli(argv, timeout)
            p = problems_of(command, r3)
            if command == "recheck" and r3["code"] == 0:
                try:
                    why = spot_check(path)
                except Exception as exc:  # noqa: BLE001 - recheck loaded it: so must this
                    why = f"spot check failed: {type(exc).__name__}: {exc}"
                if why:
                    p.append(f"VERIFIED but {why}")
                why = independent_check(path)
                if why:
                    p.append(f"wrong VERIFIED: {why}")
            records.append({"command": command, **r3, "problems": p})
    return records


def spot_check(cert_path: Path, samples: int = 20000) -> str | None:
    """For a certificate recheck called VERIFIED: sample the four obligations in floating
    point (a cheap soundness cross-check); the first violation found, or None.

    Tolerances are relative (1e-9): a sampled point on a level set may round either way."""
    import numpy as np

    from fpl_verify.verifier import derivative_fn, load_bound

    cert, policy = load_bound(cert_path)
    problem = policy.problem
    rng = np.random.default_rng(0)
    B, I, G = cert.box, problem.initial_set, problem.goal_set
    tol = 1e-9 * max(1.0, cert.c_out)
    XI = np.vstack([I.sample(rng, 2000), np.array(I.corners()[:256], float)])
    if np.any(cert.value(XI) > cert.c_out + tol):
        return "start: a sampled x in I has V > c_out"
    X = rng.uniform(B.lower, B.upper, size=(samples, B.dim))
    faces = X.copy()
    axis = rng.integers(0, B.dim, samples)
    side = rng.integers(0, 2, samples).astype(bool)
    faces[np.arange(samples), axis] = np.where(side, B.upper[axis], B.lower[axis])
    if np.any(cert.value(faces) <= cert.c_out - tol):
        return "wall: a sampled x on a face of B has V <= c_out"
    V = cert.value(X)
    inner = X[V <= cert.c_in - tol]
    if len(inner) and not np.all((inner >= G.lower) & (inner <= G.upper)):
        return "goal: a sampled x in B with V <= c_in lies outside G"
    ring = X[(V >= cert.c_in) & (V <= cert.c_out)]
    if len(ring):
        dV = derivative_fn(policy, cert.V)(ring)
        if np.any(dV > -cert.eps + 1e-9 * max(1.0, cert.eps)):
            return "decrease: a sampled x has grad V . f > -eps"
    return None


def run_subprocess(path: Path, timeout: float, command: str = "validate") -> dict:
    """``python -m fpl_verify COMMAND FILE`` in a real process: a signal (a crash of a
    native solver) shows here as a negative return code instead of killing the fuzzer."""
    env = dict(os.environ, FPL_VERIFY_DEBUG="0")
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, "-m", "fpl_verify", command, str(path)],
                           capture_output=True, text=True, timeout=timeout + 30, env=env,
                           cwd=ROOT)
        r = {"code": p.returncode, "out": p.stdout, "err": p.stderr, "escaped": ""}
    except subprocess.TimeoutExpired:
        r = {"code": "hang", "out": "", "err": "", "escaped": ""}
    r["seconds"] = time.perf_counter() - t0
    bad = problems_of(command, r)
    if isinstance(r["code"], int) and r["code"] < 0:
        bad.append(f"killed by signal {-r['code']}")
    return {"command": f"{command} (subprocess)", **r, "problems": bad}


# --- the benchmark ----------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=10_000, help="mutated files (default 10^4)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--subprocess", type=int, default=100,
                    help="of which this many also through a real subprocess (default 100)")
    ap.add_argument("--timeout", type=float, default=20.0, help="seconds per command (hang)")
    ap.add_argument("--falsify-limit", type=int, default=5000,
                    help="at most this many validated policies through falsify (default 5000; "
                         "a changed plant recompiles the simulator, ~3 s)")
    ap.add_argument("--hostile", type=float, default=0.4,
                    help="fraction of cases mutated by a soundness class (near, edge, partial, "
                         "shadow, slow) instead of a structural mutation (default 0.4)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fuzz.md"))
    ap.add_argument("--keep", action="store_true", help="keep the work directory")
    args = ap.parse_args(argv)

    os.environ.pop("FPL_VERIFY_DEBUG", None)
    work = Path(tempfile.mkdtemp(prefix="fpl-fuzz-"))
    marker = work / MARKER_NAME
    t_start = time.perf_counter()
    seeds = prepare(work)
    names = sorted(seeds)
    texts = {n: seeds[n][1].read_text() for n in names}
    ch = RandomChooser(args.seed)
    sub_every = max(1, args.cases // max(1, args.subprocess)) if args.subprocess else 0
    falsify_args = ["--samples", "10", "--quiet"]

    counts: Counter = Counter()  # (command, exit code)
    by_kind: dict[str, Counter] = defaultdict(Counter)  # mutation kind -> validate exit
    by_seed: dict[str, Counter] = defaultdict(Counter)
    recheck_kind: dict[str, Counter] = defaultdict(Counter)  # mutation kind -> recheck exit
    failures: list[dict] = []
    seconds: Counter = Counter()
    falsified = 0
    files = 0
    for i in range(args.cases):
        name = ch.choice(names)
        kind_of_file, seed_path = seeds[name]
        hostile = ch.chance(args.hostile)
        if kind_of_file == "certificate" and ch.chance(0.25):
            mkind, data = rebind(seed_path, ch, marker)
        else:
            mkind, data = mutate(texts[name], ch, marker,
                                 ch.choice(HOSTILE_KINDS) if hostile else None)
        case = seed_path.with_name(f"case.{seed_path.name}")
        case.write_bytes(data)
        files += 1
        fa = falsify_args if falsified < args.falsify_limit else None
        # the prover runs on hostile policies of the fast plant (duffing: about a second)
        prove = hostile and name.startswith("duffing")
        records = run_case(kind_of_file, case, args.timeout, fa,
                           integrate=kind_of_file != "reach certificate" or ch.chance(0.05),
                           prove=prove)
        falsified += sum(r["command"] == "falsify" for r in records)
        if sub_every and i % sub_every == 0:
            records.append(run_subprocess(case, args.timeout))
            if kind_of_file == "certificate":
                records.append(run_subprocess(case, args.timeout, "recheck"))
        for r in records:
            counts[(r["command"], r["code"])] += 1
            seconds[r["command"]] += r.get("seconds", 0.0)
            if r["command"] in ("recheck", "prove"):
                recheck_kind[(r["command"], mkind)][r["code"]] += 1
            if r["command"] == "validate":
                by_kind[mkind][r["code"]] += 1
                by_seed[name][r["code"]] += 1
            if r["problems"]:
                keep = work / "failures" / f"{i:05d}.{seed_path.name}"
                keep.parent.mkdir(exist_ok=True)
                shutil.copy(case, keep)
                failures.append({"case": i, "seed": name, "mutation": mkind,
                                 "command": r["command"], "code": r["code"],
                                 "problems": r["problems"], "file": str(keep),
                                 "err": r["err"][-400:]})
        if marker.exists():
            failures.append({"case": i, "seed": name, "mutation": mkind, "command": "-",
                             "code": "-", "problems": ["marker file created"], "file": "",
                             "err": ""})
            marker.unlink()
        if (i + 1) % 500 == 0:
            print(f"{i + 1}/{args.cases} cases, {len(failures)} failures, "
                  f"{time.perf_counter() - t_start:.0f}s", file=sys.stderr, flush=True)
    total = time.perf_counter() - t_start
    tracebacks = sum(any(p == "traceback" or p.startswith("exception escaped")
                         for p in f["problems"]) for f in failures)
    hangs = sum("hang" in f["problems"] for f in failures)
    wrong = sum(any(p.startswith("wrong VERIFIED") for p in f["problems"]) for f in failures)
    signals = sum(any(p.startswith("killed by signal") for p in f["problems"]) for f in failures)
    write_report(Path(args.out), args, files, counts, by_kind, by_seed, recheck_kind, failures,
                 seconds, total, (tracebacks, hangs, wrong, signals), names, seeds)
    print(f"{files} files, {sum(counts.values())} command runs, {len(failures)} failures "
          f"({tracebacks} tracebacks, {hangs} hangs, {wrong} wrong VERIFIED, {signals} signals) "
          f"in {total:.0f}s; report: {args.out}")
    for f in failures[:30]:
        print(f"  case {f['case']} {f['seed']} {f['mutation']} {f['command']} -> {f['code']}: "
              f"{'; '.join(f['problems'])} [{f['file']}]")
    if not args.keep and not failures:
        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"work directory kept: {work}")
    return 1 if failures else 0


def write_report(out: Path, args, files, counts, by_kind, by_seed, recheck_kind, failures,
                 seconds, total, tallies, names, seeds) -> None:
    tracebacks, hangs, wrong, signals = tallies
    cmd = (f".venv/bin/python benchmarks/fuzz_files.py --cases {args.cases} --seed {args.seed} "
           f"--subprocess {args.subprocess} --timeout {args.timeout:g} "
           f"--falsify-limit {args.falsify_limit} --hostile {args.hostile:g}")
    codes = sorted({c for _, c in counts}, key=str)
    commands = ["validate", "falsify", "prove", "recheck", "check", "validate (subprocess)",
                "recheck (subprocess)"]
    lines = [
        "# Fuzzing the file loaders through the CLI",
        "",
        f"Command: `{cmd}`",
        "",
        f"Load average at the end: {', '.join(f'{v:.1f}' for v in os.getloadavg())} "
        f"(2 cores, shared with other runs). Wall time {total:.0f} s.",
        "",
        f"**{files} mutated files**, {sum(counts.values())} command runs, "
        f"**{len(failures)} failures**: {tracebacks} tracebacks, {hangs} hangs "
        f"(a hang: a command over {args.timeout:g} s), **{wrong} wrong VERIFIED** (a VERIFIED "
        f"whose closed loop an independent scipy simulation shows failing), {signals} signals "
        "(a process killed by a signal).",
        "",
        "Seed files (mutated versions are written next to them): "
        + ", ".join(f"`{n}` ({seeds[n][0]})" for n in names) + ".",
        "",
        "Commands: `validate FILE` (every file), `falsify FILE --samples 10 --quiet` "
        f"(policies that validate, the first {args.falsify_limit}), `recheck FILE` and "
        "`check --certificate FILE` (certificate files), `python -m fpl_verify validate "
        f"FILE` in a subprocess (every {max(1, args.cases // max(1, args.subprocess))}th file).",
        "",
        "## Outcomes per command and exit code",
        "",
        "| command | " + " | ".join(f"exit {c}" for c in codes) + " | seconds |",
        "|---|" + "---|" * (len(codes) + 1),
    ]
    for c in commands:
        row = [str(counts.get((c, code), 0)) for code in codes]
        if any(v != "0" for v in row):
            lines.append(f"| {c} | " + " | ".join(row) + f" | {seconds.get(c, 0.0):.0f} |")
    lines += ["", "Exit codes: 0 ok/verified, 1 counterexample, 2 inconclusive, 3 bad input "
              "(refused), 4 solver failure.", "",
              "## validate outcomes per mutation kind", "",
              "| mutation | files | accepted (exit 0) | refused (exit 3) | other |",
              "|---|---|---|---|---|"]
    for k in MUTATION_KINDS + HOSTILE_KINDS + ("rebind",):
        c = by_kind.get(k, Counter())
        n = sum(c.values())
        if n:
            other = n - c.get(0, 0) - c.get(3, 0)
            lines.append(f"| {k} | {n} | {c.get(0, 0)} | {c.get(3, 0)} | {other} |")
    lines += ["", "## validate outcomes per seed file", "",
              "| seed | files | accepted | refused | other |", "|---|---|---|---|---|"]
    for n in names:
        c = by_seed.get(n, Counter())
        t = sum(c.values())
        lines.append(f"| `{n}` | {t} | {c.get(0, 0)} | {c.get(3, 0)} | "
                     f"{t - c.get(0, 0) - c.get(3, 0)} |")
    lines += ["", "## recheck and prove outcomes per mutation kind", "",
              "`recheck`: certificate files. `prove`: hostile duffing policies through `check "
              "--samples 0 --searches 0` (the prover alone).", "",
              "| command | mutation | files | VERIFIED (0) | NOT VERIFIED (1) | inconclusive (2) "
              "| refused (3) | solver failure (4) |", "|---|---|---|---|---|---|---|---|"]
    for command in ("recheck", "prove"):
        for k in MUTATION_KINDS + HOSTILE_KINDS + ("rebind",):
            c = recheck_kind.get((command, k), Counter())
            if sum(c.values()):
                lines.append(f"| {command} | {k} | {sum(c.values())} | {c.get(0, 0)} | "
                             f"{c.get(1, 0)} | {c.get(2, 0)} | {c.get(3, 0)} | {c.get(4, 0)} |")
    lines += ["", "Every recheck VERIFIED was also spot-checked by sampling the four obligations "
              "in floating point (20000 points of B, 2000 of I and its corners), and every "
              "VERIFIED (recheck or prove) by an independent scipy simulation of the closed loop "
              "(`fpl_verify.crosscheck`: the corners of I and 64 random states).",
              "", "## Failures", ""]
    if not failures:
        lines.append("None.")
    for f in failures[:100]:
        lines.append(f"- case {f['case']} (`{f['seed']}`, {f['mutation']}), {f['command']} "
                     f"-> {f['code']}: {'; '.join(f['problems'])}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
