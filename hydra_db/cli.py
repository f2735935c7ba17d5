"""The `hydra-db` command. Each subcommand lives in its own module under hydra_db.commands.

Exit statuses (hydra_db.errors; README "Exit codes"): 0 ok, 1 runtime failure, 2 usage error, 75 temporarily
unavailable, 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from .errors import EXIT_FAILURE, EXIT_TEMPFAIL, EXIT_USAGE

# Modules under hydra_db.commands; each defines register(subparsers) and sets `func` on its parser.
COMMAND_MODULES = ("climb", "store", "listing", "db", "analyze", "plot", "serve", "bench", "kinetics")
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="hydra-db", description="Hydra String Method explorations kept in a database")
    parser.add_argument("--version", action="version", version=f"hydra-db {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"hydra_db.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"hydra_db.commands.{name}":
                continue  # that command group is not part of this build
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    from .blas import one_blas_thread

    # every command, a single-process `climb` too: it usually shares the machine (other commands, job-array
    # tasks on one node), and BLAS threads fighting over cores made a N = 256 climb 10x slower (hydra_db.blas)
    one_blas_thread()
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"hydra-db {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # stdout closed early (`| head`): stop quietly, as the shell's tools do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_FAILURE
    except Exception as exc:
        status = exit_status(exc)
        if status is None:
            raise  # a bug: the traceback is the report
        print(f"hydra-db {args.command}: error: {_message(exc)}", file=sys.stderr)
        return status


def exit_status(exc: BaseException) -> int | None:
    """The exit status an exception means: its class's ``exit_status`` (hydra_db.errors); a database error
    that the store's outage rules call transient is 75, any other database error 1; None for anything else."""
    status = getattr(type(exc), "exit_status", None)
    if status is not None:
        return int(status)
    from sqlalchemy.exc import DBAPIError

    if isinstance(exc, DBAPIError):
        from .store.outage import is_outage

        return EXIT_TEMPFAIL if is_outage(exc) else EXIT_FAILURE
    return None


def _message(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None)
    if orig is None:
        return str(exc)
    text = str(orig).strip()  # the driver's message, without SQLAlchemy's dump of the statement
    return text.splitlines()[0] if text else type(orig).__name__


if __name__ == "__main__":
    sys.exit(main())
