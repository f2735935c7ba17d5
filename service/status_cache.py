"""Run status served from a snapshot that a background thread keeps fresh.

Exact counts are scans: SQLite counts ~10^7 index entries a second on this kind of machine, so the status
of a run with 10^5 minima and 10^6 tasks costs a few hundred milliseconds however the queries are written.
A dashboard polls it every few seconds, and every open browser tab would pay that again while the workers
wait for CPU. So the counts are taken by one thread, for the runs somebody asked about in the last
``IDLE_AFTER_S``, every ``refresh_s`` seconds or four times the last computation's duration, whichever is
longer (the refresher never takes more than about a fifth of a core). Each request returns the latest
snapshot with its age (``age_s``); only the first request for a run computes synchronously.

``refresh_s = 0`` disables the cache: every request reads the counts itself (tests that check a write
shows up at once use that).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

from hydra_db.store import status as store_status

from .deps import load_run
from .schemas import StatusOut

log = logging.getLogger("hydra_db.service")

IDLE_AFTER_S = 120.0  # stop refreshing a run nobody has asked about for this long
SLOWDOWN = 4.0  # wait at least this many times the last computation between two refreshes


@dataclass
class _Entry:
    snapshot: StatusOut
    computed_at: float  # time.monotonic() when the counts were read
    compute_s: float
    requested_at: float


class StatusCache:
    def __init__(self, db, settings) -> None:
        self._db = db
        self._settings = settings
        self._entries: dict[int, _Entry] = {}
        self._lock = threading.Lock()
        self._compute_locks: dict[int, threading.Lock] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- requests --------------------------------------------------------------------------------
    def peek(self, run_id: int) -> StatusOut | None:
        """The snapshot if one exists, without touching the database (safe on the event loop)."""
        if self._settings.status_refresh_s <= 0:
            return None
        with self._lock:
            entry = self._entries.get(run_id)
            if entry is None:
                return None
            entry.requested_at = time.monotonic()
        return entry.snapshot.model_copy(update={"age_s": max(0.0, time.monotonic() - entry.computed_at),
                                                 "compute_ms": entry.compute_s * 1000})

    def get(self, run_id: int) -> StatusOut:
        now = time.monotonic()
        if self._settings.status_refresh_s <= 0:
            snapshot, took = self._compute(run_id)
            return snapshot.model_copy(update={"age_s": 0.0, "compute_ms": took * 1000})
        with self._lock:
            entry = self._entries.get(run_id)
            if entry is not None:
                entry.requested_at = now
        if entry is None:
            entry = self._refresh(run_id, requested_at=now)
            self._ensure_thread()
        return entry.snapshot.model_copy(update={"age_s": max(0.0, time.monotonic() - entry.computed_at),
                                                 "compute_ms": entry.compute_s * 1000})

    def invalidate(self, run_id: int) -> None:
        """Forget the snapshot (after this service changed the run): the next request reads afresh."""
        with self._lock:
            self._entries.pop(run_id, None)

    def _compute(self, run_id: int) -> tuple[StatusOut, float]:
        t0 = time.perf_counter()
        s = self._settings
        snapshot = self._db.read(lambda session: store_status.status(session, load_run(session, run_id),
                                                                window_min=s.status_window_min,
                                                                worker_stale_s=s.worker_stale_s))
        return snapshot, time.perf_counter() - t0

    def _refresh(self, run_id: int, requested_at: float | None = None) -> _Entry:
        with self._lock:
            compute_lock = self._compute_locks.setdefault(run_id, threading.Lock())
        with compute_lock:  # one computation per run at a time; a second caller takes its result
            with self._lock:
                entry = self._entries.get(run_id)
            if entry is not None and requested_at is not None:
                return entry
            snapshot, took = self._compute(run_id)
            with self._lock:
                previous = self._entries.get(run_id)
                entry = _Entry(snapshot=snapshot, computed_at=time.monotonic(), compute_s=took,
                               requested_at=requested_at if requested_at is not None else
                               (previous.requested_at if previous else time.monotonic()))
                self._entries[run_id] = entry
            return entry

    # -- the refresher ---------------------------------------------------------------------------
    def _ensure_thread(self) -> None:
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return
            self._stop.clear()
            self._thread = threading.Thread(target=self._loop, name="hydra-status-refresh", daemon=True)
            self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                now = time.monotonic()
                due = [(rid, e) for rid, e in self._entries.items() if now - e.requested_at <= IDLE_AFTER_S]
                idle = [rid for rid, e in self._entries.items() if now - e.requested_at > IDLE_AFTER_S]
                for rid in idle:  # forgotten: the next request computes afresh
                    del self._entries[rid]
            wait = self._settings.status_refresh_s
            for rid, entry in due:
                if self._stop.is_set():
                    return
                if time.monotonic() - entry.computed_at < max(self._settings.status_refresh_s, SLOWDOWN * entry.compute_s):
                    wait = min(wait, max(0.05, entry.computed_at + max(self._settings.status_refresh_s, SLOWDOWN * entry.compute_s) - time.monotonic()))
                    continue
                try:
                    fresh = self._refresh(rid)
                    wait = min(wait, max(self._settings.status_refresh_s, SLOWDOWN * fresh.compute_s))
                except Exception:  # a busy database: keep the old snapshot (its age grows), try again
                    log.warning("status refresh of run %s failed", rid, exc_info=True)
            self._stop.wait(max(0.05, wait))

    def close(self) -> None:
        self._stop.set()
        thread = self._thread
        if thread is not None:
            thread.join(timeout=10)
