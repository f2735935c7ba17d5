"""`hydra-db init | explore | worker | status | export`: persistent exploration in a database."""

from __future__ import annotations

import argparse
import math
import sys

from ..errors import HydraInputError, HydraRuntimeError
from ..vocabulary import ExploreOrder
from .common import add_db_arg, add_hsm_args, add_json_arg, add_system_args, emit, params_from_args, system_from_args

NEW_RUN_MAX_MINIMA = 50  # a first `explore` without --max-minima stops after this many minima


def _limit_int(text: str) -> int | None:
    if text.lower() in ("none", "inf", "unlimited"):
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0 or 'none', got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0 or 'none', got {text!r}")
    return value


def _limit_float(text: str) -> float | None:
    if text.lower() in ("none", "inf", "unlimited"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'none', got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number or 'none', got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def _add_run_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", type=_positive_int, default=None, metavar="ID",
                   help="run id, needed when the database holds several runs")


def _add_db_retry_arg(p: argparse.ArgumentParser) -> None:
    from ..store.outage import DEFAULT_DB_RETRY_S

    p.add_argument("--db-retry-s", type=float, default=DEFAULT_DB_RETRY_S, metavar="SECONDS", dest="db_retry_s",
                   help=f"ride out a database outage (restart, dropped link, full disk) for this long, reconnecting "
                        f"with backoff (default {DEFAULT_DB_RETRY_S:g} s)")


def _add_batch_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch-seconds", type=float, default=None, metavar="SECONDS", dest="batch_s",
                   help="claim short tasks in batches of about this much computation (default 0.2 s on SQLite, 2 s "
                        "on PostgreSQL, at most a quarter of the lease; 0: one task at a time); larger batches cut "
                        "database round trips, e.g. to a PostgreSQL server across a network")


def register(subparsers) -> None:
    p = subparsers.add_parser("init", help="create the hydra-db schema in a database")
    add_db_arg(p)
    add_system_args(p, default=None)
    add_json_arg(p)
    p.set_defaults(func=cmd_init)

    p = subparsers.add_parser("explore", help="explore a system into the database with K local workers (resumes)",
                              description="Seed a run (descend the system's start), then run K worker processes until a "
                                          "stop rule holds. Running it again resumes the run.")
    add_db_arg(p)
    add_system_args(p)
    add_hsm_args(p)
    _add_run_arg(p)
    p.add_argument("--workers", type=_positive_int, default=None, metavar="K", help="worker processes (default: number of cores)")
    p.add_argument("--max-minima", type=_limit_int, default=argparse.SUPPRESS, metavar="M",
                   help=f"explore at most M minima (the paper's n_min_max; 'none' = no limit; new runs: {NEW_RUN_MAX_MINIMA})")
    p.add_argument("--max-energy", type=_limit_float, default=argparse.SUPPRESS, metavar="E",
                   help="do not explore minima above energy E ('none' = no limit)")
    p.add_argument("--max-depth", type=_limit_int, default=argparse.SUPPRESS, metavar="D",
                   help="do not explore minima more than D saddles away from the first one")
    p.add_argument("--order", choices=[o.value for o in ExploreOrder], default=argparse.SUPPRESS,
                   help="which minimum to explore next: bfs (the paper's; default) or lowest energy first")
    p.add_argument("--seed", type=int, default=None, help="run seed (new runs: 0); every string's seed derives from it")
    p.add_argument("--lease", type=float, default=None, metavar="SECONDS", help="task lease (default 120 s)")
    _add_batch_arg(p)
    _add_db_retry_arg(p)
    p.add_argument("--quiet", action="store_true",
                   help="no progress bar (there is none anyway when stdout is not a terminal)")
    add_json_arg(p)
    p.set_defaults(func=cmd_explore)

    p = subparsers.add_parser("worker", help="one queue worker on an existing run (other machines, job arrays)")
    add_db_arg(p)
    add_system_args(p, default=None)
    add_hsm_args(p)
    _add_run_arg(p)
    p.add_argument("--lease", type=float, default=None, metavar="SECONDS", help="task lease (default 120 s)")
    _add_batch_arg(p)
    p.add_argument("--max-tasks", type=_positive_int, default=None, help="stop after this many tasks")
    p.add_argument("--wait", action="store_true", help="keep polling when the run is finished (for new work)")
    _add_db_retry_arg(p)
    add_json_arg(p)
    p.set_defaults(func=cmd_worker)

    p = subparsers.add_parser("status", help="runs and their progress")
    add_db_arg(p)
    add_system_args(p, default=None)
    _add_run_arg(p)
    add_json_arg(p)
    p.set_defaults(func=cmd_status)

    p = subparsers.add_parser("export", help="write the network of minima, saddles and MEPs")
    add_db_arg(p)
    add_system_args(p, default=None)
    _add_run_arg(p)
    p.add_argument("--format", choices=("json", "graphml", "gexf", "csv", "pathsample"), default="json",
                   help="json: networkx node-link data (edges='edges'); csv writes <stem>_nodes.csv and <stem>_edges.csv; "
                        "pathsample writes min.data, ts.data, points.min, points.ts into the directory -o DIR")
    p.add_argument("-o", "--output", required=True, metavar="FILE|DIR",
                   help="the file to write (csv: the stem of the two files; pathsample: a directory)")
    add_json_arg(p)
    p.set_defaults(func=cmd_export)


# -- helpers ---------------------------------------------------------------------------------------
def _system_given(args) -> bool:
    return bool(getattr(args, "system", None) or getattr(args, "system_file", None))


def _system_and_params(args, run):
    """The system and parameters to use: the run's own unless flags are given (then they must match)."""
    from ..params import HSMParams
    from ..systems import system_from_spec

    if run is None:
        system = system_from_args(args)
        return system, params_from_args(args, potential=system.potential)
    system = system_from_args(args) if _system_given(args) else system_from_spec(run.system_spec)
    params = params_from_args(args, base=HSMParams.from_dict(run.params))
    return system, params


def no_run_yet() -> HydraRuntimeError:
    return HydraRuntimeError("--db: the database has no run yet; start one with `hydra-db explore`")


def _open_run(args, write: bool):
    from ..store import open_db
    from ..store.runs import select_run

    db = open_db(args.db, create=False, write=write)
    run = db.read(select_run, args.run)
    if run is None:
        db.dispose()
        raise no_run_yet()
    if _system_given(args):
        from ..store.runs import check_compatible

        check_compatible(run, system_from_args(args), _params_of(run))
    return db, run


def _existing_run(args):
    """The run `explore` resumes; None when the database does not exist yet (explore creates it only after
    the system and parameters are validated)."""
    from ..store import DatabaseNotCreated, open_db
    from ..store.runs import select_run

    try:
        db = open_db(args.db, create=False, write=True)
    except DatabaseNotCreated:
        if args.run is not None:
            raise HydraInputError(f"--run: no run {args.run}: the database does not exist yet") from None
        return None
    try:
        return db.read(select_run, args.run)
    finally:
        db.dispose()


def _params_of(run):
    from ..params import HSMParams

    return HSMParams.from_dict(run.params)


# -- commands --------------------------------------------------------------------------------------
def cmd_init(args) -> int:
    from ..store import SCHEMA_VERSION, open_db

    if _system_given(args):
        system_from_args(args)  # validate early; the run itself is created by `explore`
    db = open_db(args.db, create=True, write=True)
    db.dispose()
    url = db.url.render_as_string(hide_password=True)
    emit(args, {"schema_version": SCHEMA_VERSION, "url": url}, [f"hydra-db schema version {SCHEMA_VERSION} ready at {url}"])
    return 0


def cmd_explore(args) -> int:
    from ..explore import explore
    from ..store.outage import check_db_retry_s
    from ..store.runs import KEEP
    from ..worker import DEFAULT_LEASE_S, check_batch_s

    # everything is validated before explore() creates the database
    check_batch_s(args.batch_s, DEFAULT_LEASE_S if args.lease is None else args.lease)
    check_db_retry_s(args.db_retry_s)
    run = _existing_run(args)
    system, params = _system_and_params(args, run)
    params.validate()
    stop = {name: getattr(args, name, KEEP) for name in ("max_minima", "max_energy", "max_depth", "order")}
    if run is None and stop["max_minima"] is KEEP:
        stop["max_minima"] = NEW_RUN_MAX_MINIMA
    result = explore(args.db, system, params, workers=args.workers, run_id=args.run, seed=args.seed,
                     lease_s=DEFAULT_LEASE_S if args.lease is None else args.lease, progress=not args.quiet,
                     batch_s=args.batch_s, db_retry_s=args.db_retry_s, **stop)
    st = result.status
    state = "finished" if result.finished else "stopped (run `explore` again to resume)"
    emit(args, {"run_id": result.run_id, "finished": result.finished, "wall_s": result.wall_s, "workers": result.workers,
                "status": st},
         [f"run {result.run_id}: {state}; {st['minima']['total']} minima ({st['minima']['explored']} explored), "
          f"{st['saddles']} saddles, {st['edges']} edges; {st['tasks']['failed']} failed tasks; {result.wall_s:.1f} s"])
    return 0


def cmd_worker(args) -> int:
    from ..worker import DEFAULT_LEASE_S, run_worker

    from ..store.runs import check_compatible
    from ..systems import system_from_spec

    db, run = _open_run(args, write=True)
    db.dispose()
    # HSM flags are optional for a worker; given ones must agree with the run's parameters
    system = system_from_args(args) if _system_given(args) else system_from_spec(run.system_spec)
    check_compatible(run, system, params_from_args(args, base=_params_of(run)))
    summary = run_worker(args.db, run.id, lease_s=DEFAULT_LEASE_S if args.lease is None else args.lease, max_tasks=args.max_tasks,
                         batch_s=args.batch_s, db_retry_s=args.db_retry_s,
                         exit_when_done=not args.wait)
    emit(args, {"run_id": run.id, "worker_id": summary.worker_id, "done": summary.done,
                "failed_attempts": summary.failed_attempts, "abandoned": summary.abandoned,
                "stopped_by": summary.stopped_by},
         [f"worker {summary.worker_id}: {summary.done} tasks done, {summary.failed_attempts} failed attempts, "
          f"{summary.abandoned} abandoned (lease lost), stopped: {summary.stopped_by}"])
    return 0


def cmd_status(args) -> int:
    from ..store import open_db
    from ..store.read import list_runs
    from ..store.status import run_status

    db = open_db(args.db, create=False, write=False)
    try:
        runs = list_runs(db)
        if args.run is not None and all(r["id"] != args.run for r in runs):
            raise HydraInputError(f"--run: no run {args.run} in this database (runs: {[r['id'] for r in runs]})")
        chosen = [r for r in runs if args.run is None or r["id"] == args.run]
        statuses = [run_status(db, r["id"]) for r in chosen]
    finally:
        db.dispose()
    if args.json:  # the service's /runs/{run}/status schema (store.status.StatusOut), one object per run
        emit(args, [st.model_dump(mode="json") for st in statuses])
        return 0
    if not statuses:
        print("no runs yet")
    for r, st in zip(chosen, statuses):
        m, t = st.minima, st.tasks
        limits = ", ".join(f"{k}={r[k]}" for k in ("max_minima", "max_energy", "max_depth") if r[k] is not None) or "none"
        print(f"run {r['id']}: {r['system_name']} method={r['method']} seed={r['seed']} order={r['order']} "
              f"state={st.state} stop rules: {limits}")
        print(f"  minima {m.total} (explored {m.explored}, in progress {m.in_progress}, unexplored {m.unexplored}); "
              f"saddles {st.saddles}; edges {st.edges}; lowest energy {st.lowest_energy}")
        print(f"  tasks todo {t['todo']} running {t['running']} done {t['done']} failed {t['failed']}; "
              f"strings {dict(sorted(st.strings.outcomes.items()))}; workers alive {st.workers_alive}")
    return 0


def cmd_export(args) -> int:
    from ..store.export import export_graph

    db, run = _open_run(args, write=False)
    try:
        if args.format == "pathsample":
            from ..store.harmonic import export_pathsample

            info = export_pathsample(db, run.id, args.output)
            print(f"run {run.id}: wrote {info['minima']} minima and {info['transition_states']} transition states "
                  f"({info['ndof']} coordinates each) to {', '.join(info['files'])}", file=sys.stderr)
            return 0
        info = export_graph(db, run.id, args.format, args.output)
    finally:
        db.dispose()
    if args.json:
        emit(args, {"run_id": run.id, "format": args.format, **info})
    else:
        print(f"run {run.id}: wrote {info['nodes']} nodes and {info['edges']} edges to {', '.join(info['files'])}",
              file=sys.stderr)
    return 0
