"""The ``fpl-verify`` command line: one module per sub-command in ``commands/``.

Every sub-command returns an exit code (see :mod:`fpl_verify.errors`). Errors
of the toolkit become one line on stderr; no traceback reaches the user unless
``FPL_VERIFY_DEBUG=1`` is set.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from . import __version__
from .errors import EXIT_BAD_INPUT, EXIT_SOLVER_ERROR, FplError

# Sub-commands, in the order --help lists them. Each module defines HELP,
# configure(parser) and run(args) -> int, and imports heavy modules lazily.
COMMANDS = [
    "validate",
    "simulate",
    "falsify",
    "demonstrate",
    "learn",
    "check",
    "recheck",
    "export_smt2",
    "export_c",
    "drive",
    "plot",
]


class Parser(argparse.ArgumentParser):
    """argparse, except that an option taking one value takes the next word even when it
    starts with '-': ``--x0 -0.3,0`` and ``--lyapunov -x1+2*x2^2`` mean what they say
    (plain argparse takes '-0.3,0' for an option and stops). A word starting with '--'
    is still an option, and so is a short option of this parser ('-o', '-h')."""

    def add_argument(self, *args, **kwargs):
        action = super().add_argument(*args, **kwargs)
        if action.option_strings and action.nargs is None:  # exactly one value
            self.__dict__.setdefault("_one_value", set()).update(action.option_strings)
        return action

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        one = getattr(self, "_one_value", set())
        shorts = {o for o in self._option_string_actions if not o.startswith("--")}
        out, i = [], 0
        while i < len(args):
            word = args[i]
            if word == "--":
                out += args[i:]
                break
            nxt = args[i + 1] if i + 1 < len(args) else None
            if (word in one and nxt is not None and nxt.startswith("-") and nxt != "-"
                    and not nxt.startswith("--") and nxt[:2] not in shorts):
                # '--opt=value', '-ovalue': argparse takes either as that option's value
                out.append(f"{word}={nxt}" if word.startswith("--") else word + nxt)
                i += 2
                continue
            out.append(word)
            i += 1
        return super().parse_known_args(out, namespace)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="fpl-verify",
        description="Learn simple feedback policies from an MPC demonstrator and prove them "
        "correct. Exit codes: 0 ok/verified, 1 counterexample, 2 inconclusive, "
        "3 bad input, 4 solver or internal error.",
    )
    parser.add_argument("--version", action="version", version=f"fpl-verify {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"fpl_verify.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"fpl_verify.commands.{name}":
                continue  # not built yet
            raise
        p = sub.add_parser(name.replace("_", "-"), help=module.HELP, description=module.HELP)
        module.configure(p)
        p.set_defaults(_module=module)
    return parser



# Commands that start no process of their own (the falsifier's detached kernel build
# aside) and write no file: the console entry ends them without the interpreter's teardown,
# which finalises every module of numpy, sympy, scipy and casadi (about 0.2 s CPU here).
FAST_EXIT = frozenset({"falsify"})
_ran: list[str] = []  # the command main() ran last (for entry)


def entry() -> None:
    """The console script (``fpl-verify``, ``python -m fpl_verify``): :func:`main`, then
    exit. A command of FAST_EXIT that left no child process alive exits at once after
    flushing its output (``os._exit``); every other one exits normally. ``main()`` called
    from Python always returns."""
    code = main()
    if _ran and _ran[-1] in FAST_EXIT and not _children_alive():
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except (OSError, ValueError):  # a closed pipe: the normal exit reports it
            sys.exit(code)
        os._exit(code)
    sys.exit(code)


def _children_alive() -> bool:
    mp = sys.modules.get("multiprocessing")
    return bool(mp is not None and mp.active_children())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: usage errors are bad input
        code = exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
        return EXIT_BAD_INPUT if code == 2 else code
    if not getattr(args, "_module", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    _ran[:] = [args.command]
    debug = os.environ.get("FPL_VERIFY_DEBUG") == "1"
    try:
        if not hasattr(args, "scheduler") and "fpl_verify.proving.cluster" not in sys.modules:
            # no --scheduler, and no caller's using_scheduler block to undo (its module is
            # not even imported): the command runs as is, without importing the cluster
            return int(args._module.run(args))
        # --scheduler (check, recheck) or FPL_VERIFY_SCHEDULER: where the provers' cells
        # run (fpl_verify.proving.cluster); a malformed address is bad input, here
        from .proving.cluster import scheduler_address, using_scheduler

        with using_scheduler(scheduler_address(getattr(args, "scheduler", None))
                             if hasattr(args, "scheduler") else None):
            return int(args._module.run(args))
    except FplError as exc:
        if debug:
            raise
        print(f"fpl-verify {args.command}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"fpl-verify {args.command}: interrupted", file=sys.stderr)
        return 130
    except RecursionError:
        if debug:
            raise
        print(f"fpl-verify {args.command}: input is nested too deeply", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MemoryError:
        print(f"fpl-verify {args.command}: out of memory", file=sys.stderr)
        return EXIT_SOLVER_ERROR
    except Exception as exc:  # an internal error: one line, exit 4
        if debug:
            raise
        where = ""
        tb = exc.__traceback__
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        if tb is not None:
            where = f" ({os.path.basename(tb.tb_frame.f_code.co_filename)}:{tb.tb_lineno})"
        print(
            f"fpl-verify {args.command}: internal error: {type(exc).__name__}: {exc}{where}"
            " (set FPL_VERIFY_DEBUG=1 for a traceback)",
            file=sys.stderr,
        )
        return EXIT_SOLVER_ERROR


if __name__ == "__main__":
    entry()
