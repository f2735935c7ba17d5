"""`hydra-db serve`: the HTTP API and the live dashboard over an exploration database."""

from __future__ import annotations

import argparse
import os
import sys

from ..errors import HydraInputError
from .common import add_db_arg, add_json_arg, emit

TOKEN_ENV = "HYDRA_SERVICE_TOKEN"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "serve", help="serve the JSON API and the dashboard (read-only unless --token is given)",
        description="Serve the exploration database over HTTP: a JSON API (OpenAPI at /docs) and a live dashboard "
                    "at /. Read-only by default; with --token the endpoints that change state (create, pause, resume "
                    "a run, enqueue a minimum) are mounted and need 'Authorization: Bearer TOKEN'.",
    )
    add_db_arg(p)
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    p.add_argument("--token", default=None,
                   help=f"enable the state-changing endpoints, guarded by this bearer token (at least 8 characters); "
                        f"also read from ${TOKEN_ENV} so it need not appear in the process list")
    p.add_argument("--threads", type=int, default=None,
                   help="endpoint threads = read connections (default $HYDRA_SERVICE_THREADS, else 40); every other "
                        "service setting is read from $HYDRA_SERVICE_<NAME> (service/settings.py)")
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"),
                   help="uvicorn's log level (default info)")
    add_json_arg(p)
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace):
    from hydra_db_service.settings import ServiceSettings

    if not 0 < args.port < 65536:
        raise HydraInputError(f"--port must be in 1..65535, got {args.port}")
    token = args.token if args.token is not None else (os.environ.get(TOKEN_ENV) or None)
    extra = {} if args.threads is None else {"threads": args.threads}
    return ServiceSettings(db_url=args.db, token=token, **extra)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from hydra_db_service import create_app

    settings = settings_from_args(args)
    app = create_app(settings)
    mode = "read-write (token required)" if settings.writable else "read-only"
    url = f"http://{args.host}:{args.port}/"
    lines = [f"hydra-db serve: {url} ({mode}; API docs at /docs)"]
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        lines.insert(0, f"hydra-db serve: binding {args.host}: the API is reachable from other machines")
    emit(args, {"url": url, "docs": url + "docs", "writable": settings.writable, "settings": repr(settings)}, lines)
    sys.stdout.flush()
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level)
    return 0
