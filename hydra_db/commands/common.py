"""Options shared by several subcommands: the system, the HSM parameters, the database URL and ``--json``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from typing import Any, Iterable

from ..errors import EXIT_USAGE, HydraInputError
from ..params import EXTENSIONS, INTERPOLATIONS, METHODS, HSMParams

DEFAULT_DB_URL = "sqlite:///hydra.db"
DB_URL_ENV = "HYDRA_DB_URL"  # read by every command that takes --db, by the service and by docker/compose.yaml


def add_system_args(parser: argparse.ArgumentParser, default: str | None = "paper24") -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--system", default=None, help=f"named system: paper24, paper2d, muller-brown, disks, spheres (default {default})")
    group.add_argument("--system-file", default=None, metavar="FILE", help="JSON system file (see README)")
    parser.add_argument("--n", type=int, default=None, help="disks, spheres: number of particles")
    parser.add_argument("--phi", type=float, default=None, help="disks, spheres: packing fraction (area in 2-D, volume in 3-D)")
    parser.add_argument("--size-ratio", type=float, default=None, help="disks, spheres: large/small radius ratio (default 1.4)")
    parser.add_argument("--alpha", type=float, default=None, help="disks, spheres: contact exponent (2 harmonic, 2.5 Hertzian)")
    parser.add_argument("--boundary", choices=("periodic", "walls"), default=None, help="disks, spheres: box boundary")
    parser.add_argument("--system-seed", type=int, default=None, help="disks, spheres: seed of the random packing")
    parser.set_defaults(_default_system=default)


def system_from_args(args: argparse.Namespace):
    from ..systems import get_system, system_from_file

    if getattr(args, "system_file", None):
        return system_from_file(args.system_file)
    name = args.system or args._default_system
    if name is None:
        raise HydraInputError("give --system NAME or --system-file FILE")
    options = {
        key: getattr(args, attr)
        for key, attr in (("n", "n"), ("phi", "phi"), ("size_ratio", "size_ratio"), ("alpha", "alpha"),
                          ("boundary", "boundary"), ("seed", "system_seed"))
        if getattr(args, attr, None) is not None
    }
    return get_system(name, **options)


# CLI flag -> HSMParams field. Flags left unset keep the parameter file's or Table 1's value.
_HSM_FLAGS = (
    ("--method", "method", str, METHODS),
    ("--n-strings", "n_strings", int, None),
    ("--extend", "extend", str, EXTENSIONS),
    ("--dist-ext", "dist_ext", float, None),
    ("--n-images", "n_images", int, None),
    ("--dt", "dt", float, None),
    ("--tol-diff", "tol_diff", float, None),
    ("--nu", "nu", float, None),
    ("--n-step-max", "n_step_max", int, None),
    ("--tol", "tol", float, None),
    ("--tol-min", "tol_min", float, None),
    ("--tol-sad", "tol_sad", float, None),
    ("--interp", "interp", str, INTERPOLATIONS),
    ("--refine-tol", "refine_tol", float, None),
    ("--mep-images", "mep_images", int, None),
)


def _hsm_help(dest: str) -> str:
    """A flag's help: the HSMParams field's ``metadata["help"]`` and its Table 1 default."""
    spec = next(f for f in dataclasses.fields(HSMParams) if f.name == dest)
    if spec.default is None:  # a derived default (tol_min from tol, ...): the help says which
        return spec.metadata["help"]
    return f"{spec.metadata['help']} (default {spec.default:g})" if isinstance(spec.default, float) \
        else f"{spec.metadata['help']} (default {spec.default})"


def add_hsm_args(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("HSM parameters (defaults: the paper's Table 1, method fast)")
    group.add_argument("--params", default=None, metavar="FILE", help="JSON parameter file (as written by `hydra-db tune`)")
    group.add_argument("--system-units", action="store_true",
                       help="read Table 1 in the system's own units: dist_ext, tol, tol_min, tol_sad and tol_diff scaled "
                            "by the system's mean contact distance over paper24's (0.229), dt by that ratio squared "
                            "over epsilon (HSMParams.for_system); flags given on top stay as given")
    for flag, dest, typ, choices in _HSM_FLAGS:
        group.add_argument(flag, dest=f"hsm_{dest}", type=typ, choices=choices, default=None,
                           metavar=dest.upper() if choices is None else None, help=_hsm_help(dest))


def params_from_args(args: argparse.Namespace, base: HSMParams | None = None, potential=None) -> HSMParams:
    """HSM parameters: ``--params FILE`` (else ``base``, else Table 1 -- in ``potential``'s units with
    ``--system-units``) with the flags given on top."""
    if getattr(args, "params", None):
        if getattr(args, "system_units", False):
            raise HydraInputError("--system-units and --params exclude each other: a parameter file holds its own values")
        base = HSMParams.from_file(args.params)
    elif base is None:
        if getattr(args, "system_units", False):
            if potential is None:
                raise HydraInputError("--system-units needs a system to take the units from")
            base = HSMParams.for_system(potential)
        else:
            base = HSMParams()
    changes = {dest: getattr(args, f"hsm_{dest}") for _, dest, _, _ in _HSM_FLAGS if getattr(args, f"hsm_{dest}", None) is not None}
    if "tol" in changes:
        # a new tol also moves tol_min/tol_sad unless they were given explicitly
        changes.setdefault("tol_min", changes["tol"])
        changes.setdefault("tol_sad", changes["tol"])
    if "n_images" in changes and "mep_images" not in changes and base.mep_images == base.n_images:
        changes["mep_images"] = changes["n_images"]
    return dataclasses.replace(base, **changes)


def default_db_url() -> str:
    """``$HYDRA_DB_URL`` when set (and not blank), else DEFAULT_DB_URL."""
    return os.environ.get(DB_URL_ENV, "").strip() or DEFAULT_DB_URL


def add_db_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", default=default_db_url(), metavar="URL",
                        help=f"SQLAlchemy URL, e.g. sqlite:///hydra.db or postgresql+psycopg://user@host/db "
                             f"(default ${DB_URL_ENV}, else {DEFAULT_DB_URL})")


def add_json_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true",
                        help="print one machine-readable JSON document on stdout instead of the text report")


def emit(args: argparse.Namespace, data: Any, lines: Iterable[str] = ()) -> None:
    """The command's report: ``data`` as JSON on stdout with ``--json``, else the text ``lines``."""
    if getattr(args, "json", False):
        json.dump(data, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
    else:
        for line in lines:
            print(line)


def group_usage(parser: argparse.ArgumentParser) -> int:
    """A command group called without its subcommand: its help on stderr, and the usage-error status."""
    parser.print_help(sys.stderr)
    return EXIT_USAGE
