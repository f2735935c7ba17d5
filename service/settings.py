"""Settings of the HTTP service: one frozen object, built by the caller and handed to ``create_app``.

Nothing here is read at import time. ``ServiceSettings.from_env()`` exists for deployments that configure
through the environment (``HYDRA_DB_URL``, ``HYDRA_SERVICE_TOKEN``, ...); the CLI and the tests build the object
directly.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Mapping

from hydra_db.errors import HydraInputError
from hydra_db.store.status import WINDOW_MIN, WORKER_STALE_S

# anyio's default thread limiter runs at most 40 sync endpoints at once; the read pool matches it.
DEFAULT_THREADS = 40


@dataclass(frozen=True)
class ServiceSettings:
    """Configuration of one service instance.

    ``db_url``: SQLAlchemy URL of the exploration database.
    ``token``: when set, the state-changing endpoints exist and require ``Authorization: Bearer <token>``;
    when None the service is read-only and those routes are not mounted at all.
    ``threads``: size of the thread pool running sync endpoints; the read engine's connection pool is made
    exactly this large, so a request never waits on a connection held by a request that waits on a thread.
    ``busy_timeout_ms``: SQLite readers wait this long for a lock (recovery after a killed writer takes one).
    ``status_window_min``: the throughput histogram in ``/status`` covers this many recent minutes.
    ``network_max_minima``: the dashboard's network view draws at most this many minima (the lowest in energy).
    ``page_size``: rows per short read transaction when streaming the graph.
    ``status_refresh_s``: ``/status`` serves counts a background thread re-reads this often (or slower when
    reading them takes long, see ``service.status_cache``); 0 reads them on every request.
    ``view_cache_s``: the network and disconnectivity views are recomputed at most this often (0: always).
    ``worker_stale_s``: a running worker whose last heartbeat is older than this is reported as not alive.
    """

    db_url: str
    token: str | None = None
    threads: int = DEFAULT_THREADS
    busy_timeout_ms: int = 5000
    status_window_min: int = WINDOW_MIN
    network_max_minima: int = 2000
    page_size: int = 2000
    status_refresh_s: float = 1.0
    view_cache_s: float = 5.0
    worker_stale_s: float = WORKER_STALE_S  # an idle worker heartbeats less often than its lease
    title: str = "hydra-db"

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> "ServiceSettings":
        if not isinstance(self.db_url, str) or "://" not in self.db_url:
            raise HydraInputError(f"db_url must be a SQLAlchemy URL such as sqlite:///hydra.db, got {self.db_url!r}")
        if self.token is not None and (not isinstance(self.token, str) or len(self.token) < 8):
            raise HydraInputError("token must be a string of at least 8 characters (or None for a read-only service)")
        for name, low, high in (("threads", 1, 1024), ("busy_timeout_ms", 0, 600_000), ("status_window_min", 1, 24 * 60),
                                ("network_max_minima", 1, 1_000_000), ("page_size", 10, 100_000)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise HydraInputError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
        if isinstance(self.status_refresh_s, bool) or not isinstance(self.status_refresh_s, (int, float)) \
                or not 0 <= self.status_refresh_s <= 3600:
            raise HydraInputError(f"status_refresh_s must be a number in [0, 3600], got {self.status_refresh_s!r}")
        if isinstance(self.view_cache_s, bool) or not isinstance(self.view_cache_s, (int, float)) \
                or not 0 <= self.view_cache_s <= 3600:
            raise HydraInputError(f"view_cache_s must be a number in [0, 3600], got {self.view_cache_s!r}")
        if isinstance(self.worker_stale_s, bool) or not isinstance(self.worker_stale_s, (int, float)) \
                or not 0 < self.worker_stale_s <= 86400:
            raise HydraInputError(f"worker_stale_s must be a number in (0, 86400], got {self.worker_stale_s!r}")
        return self

    @property
    def writable(self) -> bool:
        return self.token is not None

    def replace(self, **changes) -> "ServiceSettings":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> "ServiceSettings":
        env = os.environ if environ is None else environ
        if "HYDRA_DB_URL" not in env:
            raise HydraInputError("HYDRA_DB_URL must be set (a SQLAlchemy URL such as sqlite:///hydra.db)")
        ints = {}
        for name in ("threads", "busy_timeout_ms", "status_window_min", "network_max_minima", "page_size"):
            key = f"HYDRA_SERVICE_{name.upper()}"
            if key in env:
                try:
                    ints[name] = int(env[key])
                except ValueError:
                    raise HydraInputError(f"{key} must be an integer, got {env[key]!r}") from None
        return cls(db_url=env["HYDRA_DB_URL"], token=env.get("HYDRA_SERVICE_TOKEN") or None, **ints)

    def __repr__(self) -> str:  # never print the token
        shown = dataclasses.asdict(self) | {"token": None if self.token is None else "***"}
        return "ServiceSettings(" + ", ".join(f"{k}={v!r}" for k, v in shown.items()) + ")"

