"""The `hydra-db` command. Each subcommand lives in its own module under hydra_db.commands."""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import HydraInputError

# Modules under hydra_db.commands; each defines register(subparsers) and sets `func` on its parser.
COMMAND_MODULES = ("climb", "store", "db", "analyze", "plot", "serve", "bench", "kinetics")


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
        return 2
    from .blas import one_blas_thread

    # every command, a single-process `climb` too: it usually shares the machine (other commands, job-array
    # tasks on one node), and BLAS threads fighting over cores made a N = 256 climb 10x slower (hydra_db.blas)
    one_blas_thread()
    try:
        return int(args.func(args) or 0)
    except HydraInputError as exc:
        print(f"hydra-db {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hydra-db {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
