"""The on-disk cache directory of generated kernels and other derived files (a module of
its own, free of heavy imports: the file readers use it too, see schema_cache)."""

from __future__ import annotations

import os
from pathlib import Path


def kernel_cache_dir() -> Path | None:
    """Where generated kernel modules (and numba's cached machine code, in their
    __pycache__) live: $FPL_VERIFY_CACHE, else $XDG_CACHE_HOME/fpl-verify/kernels, else
    ~/.cache/fpl-verify/kernels; None (compile in memory) if it cannot be created, or
    if FPL_VERIFY_CACHE is set to an empty string."""
    env = os.environ.get("FPL_VERIFY_CACHE")
    if env is not None:
        if not env:
            return None
        base = Path(env)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = (Path(xdg) if xdg else Path.home() / ".cache") / "fpl-verify" / "kernels"
    try:
        base.mkdir(parents=True, exist_ok=True)
        probe = base / f".probe-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError:
        return None
    return base
