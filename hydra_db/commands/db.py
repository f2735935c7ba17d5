"""`hydra-db db upgrade | current | backup | harmonic`: schema upgrades in place, the schema version, online
backups, and the backfill of harmonic data."""

from __future__ import annotations

import argparse

from .common import add_db_arg, add_json_arg, emit


def register(subparsers) -> None:
    group = subparsers.add_parser("db", help="database maintenance: upgrade the schema, show its version, back up",
                                  description="Maintenance of a hydra-db database.")
    sub = group.add_subparsers(dest="db_command", metavar="ACTION", required=True)

    p = sub.add_parser("upgrade", help="bring the database's schema to this hydra-db's version, in place",
                       description="Migrate the schema in place (Alembic), keeping every row; the exploration resumes "
                                   "with `explore`. One transaction: it completes or changes nothing. Stop the "
                                   "workers first; back an SQLite file up with `hydra-db db backup`.")
    add_db_arg(p)
    add_json_arg(p)
    p.set_defaults(func=cmd_upgrade, command="db upgrade")

    p = sub.add_parser("current", help="the database's schema version and revision, against this hydra-db's")
    add_db_arg(p)
    add_json_arg(p)
    p.set_defaults(func=cmd_current, command="db current")

    p = sub.add_parser("backup", help="consistent snapshot of a live SQLite database (workers keep running)",
                       description="Copy a live SQLite database with SQLite's online backup API: a consistent "
                                   "snapshot taken while workers commit, written to a temporary file and renamed "
                                   "into place when complete. PostgreSQL: use pg_dump (see README).")
    add_db_arg(p)
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="the snapshot (an SQLite file)")
    p.add_argument("--force", action="store_true", help="replace FILE if it exists")
    add_json_arg(p)
    p.set_defaults(func=cmd_backup, command="db backup")

    p = sub.add_parser("harmonic", help="fill in the harmonic data (for `hydra-db kinetics`) of states stored without",
                       description="Recompute ln_prod_eig, unstable_eig and n_zero of every minimum and saddle stored "
                                   "without them, from the stored coordinates with the run's own system, by the "
                                   "verification the workers run. Safe while workers run; states that already have "
                                   "them are left alone.")
    add_db_arg(p)
    p.add_argument("--run", type=int, default=None, metavar="ID", help="run id (default: the database's only run)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_harmonic, command="db harmonic")


def cmd_upgrade(args: argparse.Namespace) -> int:
    from ..store.maintenance import upgrade_database

    before, after = upgrade_database(args.db)
    emit(args, {"from_version": before, "to_version": after, "changed": before != after},
         [f"schema version {after}: already up to date, nothing changed" if before == after else
          f"schema upgraded from version {before} to {after}; every row kept (resume with `hydra-db explore`)"])
    return 0


def cmd_current(args: argparse.Namespace) -> int:
    from ..store.maintenance import describe_database

    info = describe_database(args.db)
    if args.json:
        emit(args, info)
        return 0
    revision = info["revision"] or f"none (from before migrations; baseline {info['baseline_revision']})"
    print(f"{info['database']}: schema version {info['schema_version']}, revision {revision}; this hydra-db: "
          f"version {info['code_schema_version']}, head {info['code_head']}; {info['state']}")
    return 0


def cmd_backup(args: argparse.Namespace) -> int:
    from ..store.maintenance import backup_database

    info = backup_database(args.db, args.output, force=args.force)
    if args.json:
        emit(args, info)
        return 0
    print(f"snapshot of schema version {info['schema_version']} written to {info['output']} "
          f"({info['bytes'] / 1e6:.1f} MB, {info['seconds']:.1f} s)")
    return 0


def cmd_harmonic(args: argparse.Namespace) -> int:
    from ..errors import HydraInputError
    from ..store import open_db
    from ..store.harmonic import fill_harmonic
    from ..store.runs import select_run

    db = open_db(args.db, create=False, write=True)
    try:
        run = db.read(select_run, args.run)
        if run is None:
            raise HydraInputError("--db: the database has no run yet; start one with `hydra-db explore`")
        report = fill_harmonic(db, run.id)
    finally:
        db.dispose()
    if args.json:
        emit(args, report)
        return 0
    print(f"run {run.id}: harmonic data filled in for {report['minima_filled']} minima and {report['saddles_filled']} "
          "saddles")
    for kind in ("minima", "saddles"):
        if report[f"{kind}_failed"]:
            print(f"  {kind} {report[f'{kind}_failed'][:20]}: the verification did not give harmonic data (index or "
                  "zero modes not the expected ones); they stay without")
    return 0
