"""Settings of the HTTP service: one frozen pydantic-settings object, built by the caller and handed to
``create_app``.

Nothing is read at import time. Building ``ServiceSettings(...)`` reads every setting not passed as an
argument from the environment: ``HYDRA_DB_URL`` for ``db_url`` (the variable every ``--db`` command reads)
and ``HYDRA_SERVICE_<NAME>`` for the others (``HYDRA_SERVICE_TOKEN``, ``HYDRA_SERVICE_THREADS``,
``HYDRA_SERVICE_STATUS_REFRESH_S``, ...), floats included. ``ServiceSettings.from_env(mapping)`` reads a given
mapping first. A bad value, from an argument or the environment, is a ``HydraInputError`` naming the setting,
its variable, the value and what is allowed.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

from pydantic import AliasChoices, Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from hydra_db.errors import HydraInputError
from hydra_db.store.status import WINDOW_MIN, WORKER_STALE_S

# anyio's default thread limiter runs at most 40 sync endpoints at once; the read pool matches it.
DEFAULT_THREADS = 40
ENV_PREFIX = "HYDRA_SERVICE_"
DB_URL_ENV = "HYDRA_DB_URL"


class ServiceSettings(BaseSettings):
    """Configuration of one service instance (each field's description says what it does)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, case_sensitive=False, frozen=True, extra="forbid",
                                      validate_by_name=True, validate_by_alias=True)

    db_url: str = Field(validation_alias=AliasChoices(DB_URL_ENV),
                        description="SQLAlchemy URL of the exploration database")
    token: str | None = Field(None, description="when set, the state-changing endpoints exist and require "
                                                "'Authorization: Bearer <token>'; None: read-only, those routes are "
                                                "not mounted at all")
    threads: int = Field(DEFAULT_THREADS, ge=1, le=1024,
                         description="threads running sync endpoints; the read engine's pool is exactly this large, so "
                                     "a request never waits on a connection held by a request waiting on a thread")
    busy_timeout_ms: int = Field(5000, ge=0, le=600_000, description="SQLite readers wait this long for a lock "
                                                                    "(recovery after a killed writer takes one)")
    status_window_min: int = Field(WINDOW_MIN, ge=1, le=24 * 60,
                                   description="the throughput histogram in /status covers this many recent minutes")
    network_max_minima: int = Field(2000, ge=1, le=1_000_000,
                                    description="the dashboard's network view draws at most this many minima")
    page_size: int = Field(2000, ge=10, le=100_000, description="rows per short read transaction when streaming")
    status_refresh_s: float = Field(1.0, ge=0, le=3600, allow_inf_nan=False,
                                    description="/status serves counts a background thread re-reads this often (or "
                                                "slower when reading them takes long, service.status_cache); 0 reads "
                                                "them on every request")
    view_cache_s: float = Field(5.0, ge=0, le=3600, allow_inf_nan=False,
                                description="the network and disconnectivity views are recomputed at most this often "
                                            "(0: always)")
    # the workers' default lease; an idle worker heartbeats less often
    worker_stale_s: float = Field(WORKER_STALE_S, gt=0, le=86400, allow_inf_nan=False,
                                  description="a running worker whose last heartbeat is older than this is reported "
                                              "as not alive")
    title: str = Field("hydra-db", min_length=1, max_length=200, description="title of the dashboard and the API docs")

    def __init__(self, **values: Any) -> None:
        try:
            super().__init__(**values)
        except ValidationError as exc:
            raise HydraInputError(_explain(exc)) from None

    @field_validator("db_url")
    @classmethod
    def _url(cls, value: str) -> str:
        if "://" not in value:
            raise ValueError("must be a SQLAlchemy URL such as sqlite:///hydra.db")
        return value

    @field_validator("token")
    @classmethod
    def _token(cls, value: str | None) -> str | None:
        if value is not None and len(value) < 8:
            raise ValueError("must be a string of at least 8 characters (or unset for a read-only service)")
        return value

    @field_validator("threads", "busy_timeout_ms", "status_window_min", "network_max_minima", "page_size",
                     "status_refresh_s", "view_cache_s", "worker_stale_s", mode="before")
    @classmethod
    def _no_bool(cls, value: Any) -> Any:
        if isinstance(value, bool):  # True is an int to Python, not a count or a duration
            raise ValueError("must be a number, not a boolean")
        return value

    @property
    def writable(self) -> bool:
        return self.token is not None

    def replace(self, **changes: Any) -> "ServiceSettings":
        """A copy with ``changes``, validated like a new one."""
        return type(self)(**{**self.model_dump(), **changes})

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> "ServiceSettings":
        """The settings from the variables named in the module doc, in ``environ`` (default ``os.environ``);
        one that ``environ`` lacks falls back to ``os.environ``, then to its default."""
        env = os.environ if environ is None else environ
        if not env.get(DB_URL_ENV):
            raise HydraInputError(f"{DB_URL_ENV} must be set (a SQLAlchemy URL such as sqlite:///hydra.db)")
        values = {name: env[env_name(name)] for name in cls.model_fields if env_name(name) in env}
        return cls(**values)

    def __repr__(self) -> str:  # never print the token
        shown = self.model_dump() | {"token": None if self.token is None else "***"}
        return "ServiceSettings(" + ", ".join(f"{k}={v!r}" for k, v in shown.items()) + ")"

    __str__ = __repr__


def env_name(field: str) -> str:
    """The environment variable of a setting."""
    return DB_URL_ENV if field == "db_url" else ENV_PREFIX + field.upper()


def _explain(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        field = str(err["loc"][0]) if err["loc"] else "settings"
        name = "db_url" if field == DB_URL_ENV else field
        where = f"{name} (${env_name(name)})" if name in ServiceSettings.model_fields else name
        got = "missing" if err["type"] == "missing" else f"got {err.get('input')!r}"
        message = err["msg"].removeprefix("Value error, ")
        parts.append(f"{where}: {message}; {got}")
    return "; ".join(parts)
