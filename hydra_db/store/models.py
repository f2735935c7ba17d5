"""The database schema: SQLAlchemy 2 typed ORM models.

Conventions the rest of the package (and the HTTP service) rely on:

* Coordinates, eigenvalues, MEP images and energies are raw little-endian float64 bytes
  (``hydra_db.store.arrays.to_bytes``/``from_bytes``); the shape is in ``n_particles``/``dim`` (coordinates)
  or ``n_images`` (paths). No pickles anywhere.
* Coordinates are stored wrapped into the primary box (``potential.wrap``).
* Every MEP path row runs **from the minimum to the saddle** (a descent half is stored reversed), so a
  path row plus its edge is one half of a minimum-saddle-minimum connection.
* Lease and heartbeat times are float seconds since the epoch **on the database clock** (never a worker's).
  ``created_at`` columns are server-side timestamps.
* ``SCHEMA_VERSION`` is written to ``meta``; opening a database with another version is refused
  (``hydra_db.store.db``), an older one with the advice to run ``hydra-db db upgrade``.
* Every schema change ships as a migration (``hydra_db/store/migrations``): bump ``SCHEMA_VERSION`` here and
  add the script whose revision id is the new version.
* Harmonic data (``ln_prod_eig``, ``unstable_eig``) are NULL until computed.
* A column of a closed vocabulary (states, kinds, outcomes) holds a value of its Enum in
  ``hydra_db.vocabulary`` (``STORED_VOCABULARIES``), enforced by a CHECK constraint (:func:`one_of`).
  ``string_attempts.status`` is the engine's own status, kept as diagnostic text without a check, and
  ``runs.method`` is checked by ``HSMParams``.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, Optional

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    Float,
    ForeignKey,
    CheckConstraint,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    func,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from ..vocabulary import (STORED_VOCABULARIES, DescentState, ExploreOrder, MinimumState, RunState, TaskState,
                          WorkerState)

# 2: dedup_key on minima and saddles; 3: harmonic data (ln_prod_eig, unstable_eig); 4: CHECK constraints on the
# columns of a closed vocabulary
SCHEMA_VERSION = 4


def one_of(table: str, column: str) -> CheckConstraint:
    """The CHECK constraint ``ck_<table>_<column>``: the column holds a value of its vocabulary
    (hydra_db.vocabulary.STORED_VOCABULARIES), in the Enum's order."""
    values = ", ".join(f"'{v}'" for v in STORED_VOCABULARIES[(table, column)])
    return CheckConstraint(f"{column} IN ({values})", name=f"ck_{table}_{column}")


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON}


def _created_at() -> Mapped[dt.datetime]:
    return mapped_column(DateTime(timezone=True), server_default=func.now(), nullable=False)


class Meta(Base):
    """Key/value facts about the database itself; ``schema_version`` is checked on every open."""

    __tablename__ = "meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class Run(Base):
    """One exploration: a system, HSM parameters and a seed. Stop rules may change when a run is resumed."""

    __tablename__ = "runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    system_name: Mapped[str] = mapped_column(String(64))
    system_spec: Mapped[dict[str, Any]] = mapped_column(JSON)
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    method: Mapped[str] = mapped_column(String(16))
    seed: Mapped[int] = mapped_column(BigInteger)
    code_version: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[dt.datetime] = _created_at()
    state: Mapped[str] = mapped_column(String(16), default=RunState.RUNNING.value)
    explore_order: Mapped[str] = mapped_column(String(16), default=ExploreOrder.BFS.value)
    max_minima: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    max_energy: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    max_depth: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    # Half-widths of the dedup energy windows (see hydra_db.store.dedup.energy_window); fixed for the run
    # because the PostgreSQL bin locks depend on them.
    energy_window_min: Mapped[float] = mapped_column(Float)
    energy_window_sad: Mapped[float] = mapped_column(Float)
    # Number of minima whose climb tasks have been enqueued (the paper's n_min counter).
    n_opened: Mapped[int] = mapped_column(Integer, default=0)
    # A task that raised (or lost its lease) this many times is marked failed.
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)

    __table_args__ = (one_of("runs", "state"), one_of("runs", "explore_order"))


class Minimum(Base):
    __tablename__ = "minima"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    energy: Mapped[float] = mapped_column(Float)
    coords: Mapped[bytes] = mapped_column(LargeBinary)
    n_particles: Mapped[int] = mapped_column(Integer)
    dim: Mapped[int] = mapped_column(Integer)
    # Schedule-independent key from the rounded coordinates; seeds the minimum's strings.
    content_key: Mapped[int] = mapped_column(BigInteger)
    contact_hash: Mapped[str] = mapped_column(String(64))
    n_rattlers: Mapped[int] = mapped_column(Integer, default=0)
    rattlers: Mapped[Optional[bytes]] = mapped_column(LargeBinary, nullable=True)  # uint8 per particle, 1 = rattler
    # one coordinate of the key particle (dedup.dedup_key), NULL when it is a rattler: narrows the dedup candidates
    dedup_key: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    eigenvalues: Mapped[Optional[bytes]] = mapped_column(LargeBinary, nullable=True)  # lowest, ascending
    n_negative: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    n_zero: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    grad_max: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    # sum of ln(lambda) over the positive non-zero Hessian modes (harmonic rates, issue 13); NULL until computed
    ln_prod_eig: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    depth: Mapped[int] = mapped_column(Integer, default=0)  # saddle hops from the run's first minimum
    explore_state: Mapped[str] = mapped_column(String(16), default=MinimumState.NEW.value)
    climbs_left: Mapped[int] = mapped_column(Integer, default=0)
    opened_seq: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)  # order in which it was opened
    found_by_saddle_id: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    created_at: Mapped[dt.datetime] = _created_at()

    __table_args__ = (
        # the dedup candidates: an energy range, filtered on dedup_key inside the index (dedup.py), so only the
        # few rows near the key are read. On SQLite a covering index, so the range is one sequential index walk
        # with no table lookup (2.2 -> 1.2 us per row measured at 10^5 minima), at the price of a second copy of
        # the coordinates; PostgreSQL keeps a plain index (its index tuples are limited to ~2.7 kB, which the
        # coordinates of ~170 disks already exceed)
        Index("ix_minima_run_energy", "run_id", "energy", "dedup_key").ddl_if(dialect="postgresql"),
        Index("ix_minima_run_energy_cover", "run_id", "energy", "dedup_key", "id", "coords", "rattlers")
        .ddl_if(dialect="sqlite"),
        Index("ix_minima_open_bfs", "run_id", "explore_state", "depth", "id"),
        Index("ix_minima_open_energy", "run_id", "explore_state", "energy", "id"),
        Index("ix_minima_run_hash", "run_id", "contact_hash"),
        Index("ix_minima_run_id", "run_id", "id"),
        one_of("minima", "explore_state"),
    )


class Saddle(Base):
    __tablename__ = "saddles"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    energy: Mapped[float] = mapped_column(Float)
    coords: Mapped[bytes] = mapped_column(LargeBinary)
    n_particles: Mapped[int] = mapped_column(Integer)
    dim: Mapped[int] = mapped_column(Integer)
    contact_hash: Mapped[str] = mapped_column(String(64))
    n_rattlers: Mapped[int] = mapped_column(Integer, default=0)
    rattlers: Mapped[Optional[bytes]] = mapped_column(LargeBinary, nullable=True)  # uint8 per particle, 1 = rattler
    dedup_key: Mapped[Optional[float]] = mapped_column(Float, nullable=True)  # see Minimum
    eigenvalues: Mapped[Optional[bytes]] = mapped_column(LargeBinary, nullable=True)
    n_negative: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    n_zero: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    grad_max: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    unstable_mode: Mapped[Optional[bytes]] = mapped_column(LargeBinary, nullable=True)  # over all ndof
    ln_prod_eig: Mapped[Optional[float]] = mapped_column(Float, nullable=True)  # see Minimum; without the unstable mode
    unstable_eig: Mapped[Optional[float]] = mapped_column(Float, nullable=True)  # the negative eigenvalue
    found_from_minimum_id: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    descent_state: Mapped[str] = mapped_column(String(16), default=DescentState.PENDING.value)
    descent_minimum_id: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    created_at: Mapped[dt.datetime] = _created_at()

    __table_args__ = (
        Index("ix_saddles_run_energy", "run_id", "energy", "dedup_key").ddl_if(dialect="postgresql"),  # see Minimum
        Index("ix_saddles_run_energy_cover", "run_id", "energy", "dedup_key", "id", "coords", "rattlers")
        .ddl_if(dialect="sqlite"),
        Index("ix_saddles_run_hash", "run_id", "contact_hash"),
        Index("ix_saddles_run_id", "run_id", "id"),
        one_of("saddles", "descent_state"),
    )


class Path(Base):
    """Half of an MEP: images from ``minimum`` to ``saddle``. At most one per (saddle, minimum)."""

    __tablename__ = "paths"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    minimum_id: Mapped[int] = mapped_column(ForeignKey("minima.id", ondelete="CASCADE"))
    saddle_id: Mapped[int] = mapped_column(ForeignKey("saddles.id", ondelete="CASCADE"))
    half: Mapped[str] = mapped_column(String(16))
    images: Mapped[bytes] = mapped_column(LargeBinary)  # (n_images, ndof) float64, minimum first
    energies: Mapped[bytes] = mapped_column(LargeBinary)  # (n_images,) float64
    n_images: Mapped[int] = mapped_column(Integer)

    __table_args__ = (
        UniqueConstraint("saddle_id", "minimum_id", name="uq_paths_saddle_minimum"),
        Index("ix_paths_run_id", "run_id", "id"),
        Index("ix_paths_minimum", "minimum_id"),
        one_of("paths", "half"),
    )


class Edge(Base):
    """A minimum connected to a saddle; ``barrier = E_saddle - E_minimum``."""

    __tablename__ = "edges"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    minimum_id: Mapped[int] = mapped_column(ForeignKey("minima.id", ondelete="CASCADE"))
    saddle_id: Mapped[int] = mapped_column(ForeignKey("saddles.id", ondelete="CASCADE"))
    barrier: Mapped[float] = mapped_column(Float)

    __table_args__ = (
        UniqueConstraint("saddle_id", "minimum_id", name="uq_edges_saddle_minimum"),
        Index("ix_edges_minimum", "minimum_id"),
        Index("ix_edges_run_id", "run_id", "id"),
    )


class StringAttempt(Base):
    """One launched string (one climb task's result). Unique per (minimum, string_index): a climb task
    whose result is committed twice would violate it."""

    __tablename__ = "string_attempts"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    minimum_id: Mapped[int] = mapped_column(ForeignKey("minima.id", ondelete="CASCADE"))
    string_index: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(BigInteger)
    outcome: Mapped[str] = mapped_column(String(32))  # vocabulary.AttemptOutcome
    saddle_id: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)  # new or duplicate saddle
    status: Mapped[str] = mapped_column(String(64), default="")  # the engine's own status string
    message: Mapped[str] = mapped_column(Text, default="")
    n_cuts: Mapped[int] = mapped_column(Integer, default=0)
    steps: Mapped[int] = mapped_column(Integer, default=0)
    grad_calls: Mapped[int] = mapped_column(BigInteger, default=0)
    wall_s: Mapped[float] = mapped_column(Float, default=0.0)
    worker_id: Mapped[Optional[str]] = mapped_column(String(64), nullable=True)
    created_at: Mapped[dt.datetime] = _created_at()

    __table_args__ = (
        UniqueConstraint("minimum_id", "string_index", name="uq_attempts_minimum_string"),
        Index("ix_attempts_run_id", "run_id", "id"),
        Index("ix_attempts_run_outcome", "run_id", "outcome"),
        one_of("string_attempts", "outcome"),
    )


class Task(Base):
    """A unit of queued work. ``task_key`` (``climb:<minimum>:<string>`` / ``descend:<saddle>``) is unique
    per run so re-enqueueing is a no-op."""

    __tablename__ = "tasks"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(16))
    task_key: Mapped[str] = mapped_column(String(96))
    minimum_id: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)  # climb: its minimum; descend: origin
    saddle_id: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)  # descend: the saddle
    string_index: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    seed: Mapped[int] = mapped_column(BigInteger, default=0)
    state: Mapped[str] = mapped_column(String(16), default=TaskState.TODO.value)
    priority: Mapped[int] = mapped_column(Integer, default=0)  # lower first, then id
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    lease_token: Mapped[int] = mapped_column(BigInteger, default=0)
    lease_expires_at: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    worker_id: Mapped[Optional[str]] = mapped_column(String(64), nullable=True)
    last_error: Mapped[Optional[str]] = mapped_column(Text, nullable=True)
    finished_at: Mapped[Optional[float]] = mapped_column(Float, nullable=True)
    created_at: Mapped[dt.datetime] = _created_at()

    __table_args__ = (
        UniqueConstraint("run_id", "task_key", name="uq_tasks_run_key"),
        Index("ix_tasks_claim", "run_id", "state", "priority", "id"),
        Index("ix_tasks_lease", "run_id", "state", "lease_expires_at"),
        Index("ix_tasks_worker", "worker_id", "state"),
        one_of("tasks", "kind"),
        one_of("tasks", "state"),
    )


class Worker(Base):
    __tablename__ = "workers"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    run_id: Mapped[Optional[int]] = mapped_column(Integer, nullable=True)
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[float] = mapped_column(Float)  # database clock, epoch seconds
    last_heartbeat: Mapped[float] = mapped_column(Float)
    state: Mapped[str] = mapped_column(String(16), default=WorkerState.RUNNING.value)
    tasks_done: Mapped[int] = mapped_column(Integer, default=0)

    __table_args__ = (Index("ix_workers_run_state", "run_id", "state"), one_of("workers", "state"))
