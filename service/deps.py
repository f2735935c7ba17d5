"""Dependencies of the routes: the read session, the run, the system's potential, the token check.

Everything hangs off ``request.app.state`` (built by ``create_app``); nothing is module-level.
"""

from __future__ import annotations

import hmac
import threading
import time
from collections import OrderedDict
from typing import Annotated, Any, Callable, TypeVar

from fastapi import Depends, HTTPException, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import event
from sqlalchemy.orm import Session

from hydra_db.errors import HydraInputError
from hydra_db.store.db import Database
from hydra_db.store.models import Run

from .settings import ServiceSettings

T = TypeVar("T")


def open_database(settings: ServiceSettings) -> Database:
    """The store's Database with a read pool as large as the endpoint thread pool.

    A SQLAlchemy pool smaller than the thread pool can deadlock: every thread holds a request, none can
    get a connection. SQLite readers get the service's own ``busy_timeout`` (a request should fail fast
    with 503 rather than hang a minute) and ``query_only``, so a bug in a read path cannot write.
    """
    db = Database(settings.db_url, create=False, write=settings.writable, pool_size=settings.threads)
    if db.is_sqlite:
        busy_ms = settings.busy_timeout_ms

        @event.listens_for(db.reader, "connect")
        def _reader_pragmas(dbapi_conn, _record):
            cur = dbapi_conn.cursor()
            cur.execute(f"PRAGMA busy_timeout = {int(busy_ms)}")
            cur.execute("PRAGMA query_only = ON")
            cur.close()

    return db


class PotentialCache:
    """Potentials built from run specs, kept for the few runs a service shows (building one is cheap but not free)."""

    def __init__(self, size: int = 8) -> None:
        self._size = size
        self._items: OrderedDict[int, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, run: Run):
        from hydra_db.systems import system_from_spec

        with self._lock:
            if run.id in self._items:
                self._items.move_to_end(run.id)
                return self._items[run.id]
        system = system_from_spec(run.system_spec)
        with self._lock:
            self._items[run.id] = system.potential
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return system.potential


class TTLCache:
    """Results of the heavier dashboard views (network, disconnectivity) for ``ttl_s`` seconds: any number of
    open dashboards cost one computation per view and interval. Thread-safe, at most ``size`` entries."""

    def __init__(self, ttl_s: float, size: int = 64) -> None:
        self.ttl_s = ttl_s
        self._size = size
        self._items: OrderedDict[Any, tuple[float, Any]] = OrderedDict()
        self._lock = threading.Lock()

    def get_or_compute(self, key, compute: Callable[[], T]) -> T:
        if self.ttl_s <= 0:
            return compute()
        now = time.monotonic()
        with self._lock:
            hit = self._items.get(key)
            if hit is not None and now - hit[0] < self.ttl_s:
                return hit[1]
        value = compute()
        with self._lock:
            self._items[key] = (time.monotonic(), value)
            self._items.move_to_end(key)
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return value


class Reader:
    """Runs a read function in one short transaction on the reader engine, inside the calling thread.

    Endpoints do *all* their database work in one such call. A session held across the dependency and the
    endpoint would keep its connection while the request waits for a thread of the pool; with every thread
    waiting for a connection, that deadlocks (a test drives 96 requests through 3 threads to show it does not).
    """

    def __init__(self, request: Request) -> None:
        self.db: Database = request.app.state.db
        self._potentials: PotentialCache = request.app.state.potentials
        self.views: TTLCache = request.app.state.views

    def __call__(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        return self.db.read(fn, *args, **kwargs)

    def potential(self, run: Run):
        try:
            return self._potentials.get(run)
        except HydraInputError as exc:
            raise HTTPException(status_code=409, detail=f"run {run.id}: its stored system spec cannot be rebuilt: {exc}") from None


ReadDep = Annotated[Reader, Depends(Reader)]
RunId = Annotated[int, Path(ge=1, le=2**62, description="run id")]


def load_run(session: Session, run_id: int) -> Run:
    row = session.get(Run, run_id)
    if row is None:
        raise HTTPException(status_code=404, detail=f"run {run_id} not found")
    return row


def load_row(session: Session, model, ident: int, run: Run, what: str):
    row = session.get(model, ident)
    if row is None or row.run_id != run.id:
        raise HTTPException(status_code=404, detail=f"{what} {ident} not found in run {run.id}")
    return row


def get_settings(request: Request) -> ServiceSettings:
    return request.app.state.settings


SettingsDep = Annotated[ServiceSettings, Depends(get_settings)]

_bearer = HTTPBearer(auto_error=False, description="the token given to `hydra-db serve --token`")


def require_token(request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
    """401 without a bearer token, 403 with a wrong one. Constant-time comparison."""
    expected: str | None = request.app.state.settings.token
    if expected is None:  # the write routes are not mounted then; this is a second lock on the door
        raise HTTPException(status_code=403, detail="this service is read-only (started without --token)")
    if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials:
        raise HTTPException(status_code=401, detail="missing bearer token (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})
    if not hmac.compare_digest(credentials.credentials.encode(), expected.encode()):
        raise HTTPException(status_code=403, detail="wrong token")


__all__ = ["open_database", "Reader", "ReadDep", "RunId", "load_run", "load_row", "SettingsDep", "require_token",
           "PotentialCache"]
