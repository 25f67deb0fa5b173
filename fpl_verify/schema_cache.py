"""Which JSON documents have passed their schema: a marker per document, so that a process
reading a file it has read before skips importing jsonschema (about 0.07 s).

A marker is an empty file in ``$FPL_VERIFY_CACHE/schema-ok/`` named by the SHA-256 of the
document's exact value (a canonical JSON text over the exact Python types: ``1``, ``1.0``
and ``true`` differ, floats round-trip), the schema's text, and the installed versions of
jsonschema and the libraries it validates with. Validation is a pure function of those,
so a marker can only skip work: a changed document, schema or library has another name
and is validated again. A document holding anything but dict (str keys), list, str, int,
float, bool and None (a tuple, a numpy number, a placeholder for a bad number) is never
cached. Without a cache directory nothing is cached. Only successes are recorded.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from .cache_dir import kernel_cache_dir

_LIBS = ("jsonschema", "jsonschema_specifications", "referencing", "rpds_py")
_VERSIONS: list[str] = []


def _versions() -> str:
    """The dist-info names (name and version) of the validating libraries, read once."""
    if not _VERSIONS:
        import importlib.util

        spec = importlib.util.find_spec("jsonschema")
        names: list[str] = []
        if spec is not None and spec.origin:
            site = Path(spec.origin).resolve().parent.parent
            try:
                names = sorted(p.name for p in site.iterdir() if p.name.endswith(".dist-info")
                               and p.name.split("-")[0].lower() in _LIBS)
            except OSError:
                names = []
        _VERSIONS.append("\n".join(names) if names else "")
    return _VERSIONS[0]


def _canonical(obj) -> str | None:
    """A JSON text determined by the exact value and types of ``obj`` (each value tagged
    with its type: ``1``, ``1.0`` and ``true`` stay apart; floats print as repr, which
    round-trips), or None if ``obj`` holds anything else."""

    def tag(v):
        t = type(v)
        if v is None or t is bool or t is int or t is float or t is str:
            return [t.__name__, v]
        if t is list:
            return ["l", [tag(x) for x in v]]
        if t is dict and all(type(k) is str for k in v):
            return ["d", [[k, tag(x)] for k, x in sorted(v.items())]]
        raise TypeError

    try:
        return json.dumps(tag(obj), separators=(",", ":"), allow_nan=True)
    except (TypeError, ValueError, RecursionError):
        return None


def _marker(obj, kind: str, schema_text: str) -> Path | None:
    text = _canonical(obj)
    if text is None:
        return None
    base = kernel_cache_dir()
    if base is None:
        return None
    h = hashlib.sha256()
    for part in ("fpl-verify schema-ok 1", kind, schema_text, _versions(), text):
        h.update(part.encode())
        h.update(b"\0")
    return base / "schema-ok" / h.hexdigest()


def passed(obj, kind: str, schema_text: str) -> bool:
    """True if this exact document passed this schema before (under these libraries)."""
    m = _marker(obj, kind, schema_text)
    return m is not None and m.is_file()


def record(obj, kind: str, schema_text: str) -> None:
    """Remember that ``obj`` passed (best effort: an unwritable cache records nothing)."""
    m = _marker(obj, kind, schema_text)
    if m is None:
        return
    try:
        m.parent.mkdir(exist_ok=True)
        tmp = m.with_name(f".{m.name}.{os.getpid()}.tmp")
        tmp.write_bytes(b"")
        os.replace(tmp, m)
    except OSError:
        pass
