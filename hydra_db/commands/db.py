"""`hydra-db db upgrade | current | backup`: schema upgrades in place, the schema version, online backups."""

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
