"""`hydra-db bench`: run the benchmark suite (benchmarks/ of a source checkout) and write its results."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from ..errors import HydraInputError
from .common import add_json_arg, emit


def benchmarks_root() -> Path:
    """The checkout that holds benchmarks/ next to hydra_db/ (the suite is not installed with the package)."""
    root = Path(__file__).resolve().parents[2]
    if not (root / "benchmarks" / "__main__.py").exists():
        raise HydraInputError(f"bench: no benchmarks/ directory beside the hydra_db package ({root}); "
                              "run `hydra-db bench` from a source checkout (pip install -e .)")
    return root


def run(args: argparse.Namespace) -> int:
    cmd = [sys.executable, "-m", "benchmarks"]
    if args.quick:
        cmd.append("--quick")
    for flag in ("only", "skip"):
        if getattr(args, flag):
            cmd += [f"--{flag}", *getattr(args, flag)]
    if args.out:
        cmd += ["--out", str(Path(args.out).resolve())]
    root = benchmarks_root()
    # with --json the suite's own report goes to stderr, so stdout holds the one JSON document
    code = subprocess.run(cmd, cwd=str(root), stdout=sys.stderr if args.json else None).returncode
    out = Path(args.out).resolve() if args.out else root / "benchmarks" / "results"
    emit(args, {"returncode": code, "results": str(out), "summary": str(out / "SUMMARY.md")})
    return code


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="run the benchmarks (run time vs error, kernels, skips, pele, workers, ...)",
                              description="Run the benchmark suite: the same as `python -m benchmarks` in the checkout. "
                                          "Results (JSON, PNG, SUMMARY.md) go to benchmarks/results/ unless --out.")
    p.add_argument("--quick", action="store_true", help="CI-sized runs (a minute or two)")
    p.add_argument("--only", nargs="+", metavar="NAME", default=None,
                   help="only these: kernels sweep skips pele workers engine store service")
    p.add_argument("--skip", nargs="+", metavar="NAME", default=None, help="leave these out")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory (default benchmarks/results)")
    add_json_arg(p)
    p.set_defaults(func=run)
