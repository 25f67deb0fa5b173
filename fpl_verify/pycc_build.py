"""Ahead-of-time compiled kernels: numba's pycc with the JIT's flags, and loading the result.

Shared by the interval kernel's runtime (:mod:`fpl_verify.interval_kernel`) and the
simulation kernels (:mod:`fpl_verify.sim_aot`); each decides what to compile, where the
entry lives, and how it is keyed and checked.
"""

from __future__ import annotations

from pathlib import Path


def compile_extension(outdir: Path, name: str, exports: dict) -> None:
    """Compile extension module ``name`` into ``outdir`` exporting ``exports`` (function
    name -> (Python function, numba signature)), with the flags the JIT kernels use
    (error_model "numpy", the GIL released: callers run them on several threads)."""
    import warnings

    with warnings.catch_warnings():  # pycc is "pending deprecation" (numba 0.57 on)
        warnings.simplefilter("ignore")
        import numba.pycc.compiler as pycc_compiler
        from numba.core.compiler import Flags
        from numba.pycc import CC

    class _Flags(Flags):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.release_gil = True
            self.error_model = "numpy"

    cc = CC(name)
    cc.output_dir = str(outdir)
    for fn_name, (fn, signature) in exports.items():
        cc.export(fn_name, signature)(fn)
    plain = pycc_compiler.Flags
    pycc_compiler.Flags = _Flags
    try:
        cc.compile()
    finally:
        pycc_compiler.Flags = plain


def import_extension(path: Path):
    """The extension module at ``path`` (its name is the file name up to the first dot)."""
    import importlib.machinery
    import importlib.util

    name = path.name.split(".")[0]
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    spec = importlib.util.spec_from_file_location(name, path, loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module
