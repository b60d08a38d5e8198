"""Durable service state in one SQLite file (stdlib ``sqlite3``, WAL journal).

Tables
------
``streams``       stream id -> its configuration (JSON) and forecaster name
``calibrations``  every finished calibration: ``tau_s`` and ``sigma_hat`` (Algorithm 1, line 7)
``alarms``        the alarm log, one row per *run* of consecutive alarms (``k`` first,
                  ``last_k``, ``count``; a stream locked in alarm updates one row instead of
                  writing one per step); a round's alarms are committed *before* they are
                  published, so an alarm seen on the bus is always in the log, even across a
                  SIGKILL. Kept by age and by rows (:meth:`Store.prune_alarms`)
``snapshots``     the newest detector state per stream (:meth:`StreamDetector.to_state`), the
                  last sequence number it consumed and its counters, so a restarted service
                  resumes every stream in its phase, with its calibration, and sees the samples
                  sent while it was down as a gap.

WAL with ``synchronous=NORMAL``: a commit survives a process crash (SIGKILL) at once; only a
power loss may lose the last commits. One connection, guarded by a lock, serves the worker
thread and the HTTP threads.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from pydantic_core import to_json

from .models import AlarmRecord

__all__ = ["AlarmRecord", "Store"]

SCHEMA = """
CREATE TABLE IF NOT EXISTS streams (
    id TEXT PRIMARY KEY,
    config TEXT NOT NULL,
    updated REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS calibrations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    stream TEXT NOT NULL,
    step INTEGER NOT NULL,
    seq INTEGER,
    tau_s REAL NOT NULL,
    sigma_hat TEXT NOT NULL,
    at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS calibrations_stream ON calibrations (stream, id);
CREATE TABLE IF NOT EXISTS alarms (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    stream TEXT NOT NULL,
    k INTEGER NOT NULL,
    step INTEGER NOT NULL,
    t REAL,
    g_s REAL NOT NULL,
    tau_s REAL NOT NULL,
    y_tilde TEXT,
    y_hat TEXT,
    at REAL NOT NULL,
    test TEXT
);
CREATE INDEX IF NOT EXISTS alarms_stream ON alarms (stream, k);
CREATE TABLE IF NOT EXISTS snapshots (
    stream TEXT PRIMARY KEY,
    seq INTEGER,
    state TEXT NOT NULL,
    counters TEXT NOT NULL,
    at REAL NOT NULL
);
"""


def _dumps(obj) -> str:
    """JSON text of a snapshot, a covariance or an alarm vector: pydantic-core's encoder is
    ~9x faster than ``json.dumps`` on a 63 kB detector snapshot (2.7 ms -> 0.31 ms), which is
    a third of the worker's time at 100 streams. Same text as ``json.dumps`` but for spacing
    (NaN is written as ``NaN``, as ``json.dumps`` writes it, and ``json.loads`` reads it)."""
    return to_json(obj).decode()


class Store:
    """The SQLite file behind one service (``path=":memory:"`` for a throw-away store)."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.execute("PRAGMA busy_timeout=5000")
        self._db.executescript(SCHEMA)
        # snapshots (the bulk of the writes: ~190 kB per IEEE-14 stream every few seconds) go
        # through a second connection of their own, which also runs the WAL checkpoints
        # (the main connection's automatic checkpoint is off): a checkpoint's fsync then
        # never stalls the worker's alarm-log commit. A :memory: store has one database per
        # connection, so it keeps the one.
        self._snap_lock, self._snap_db = self._lock, self._db
        if self.path != ":memory:":
            self._db.execute("PRAGMA wal_autocheckpoint=0")
            self._snap_lock = threading.Lock()
            self._snap_db = sqlite3.connect(
                self.path, check_same_thread=False, isolation_level=None
            )
            self._snap_db.execute("PRAGMA synchronous=NORMAL")
            self._snap_db.execute("PRAGMA busy_timeout=5000")
        cols = {row[1] for row in self._db.execute("PRAGMA table_info(alarms)")}
        if "test" not in cols:  # a database written before alarms named their test
            self._db.execute("ALTER TABLE alarms ADD COLUMN test TEXT")
        for col, decl in (("last_k", "INTEGER"), ("count", "INTEGER NOT NULL DEFAULT 1"),
                          ("last_at", "REAL")):  # fmt: skip
            if col not in cols:  # written before alarms were logged as runs
                self._db.execute(f"ALTER TABLE alarms ADD COLUMN {col} {decl}")

    def close(self) -> None:
        """Close both connections (checkpointing the WAL first); closing twice is a no-op."""
        if self._snap_db is not self._db:
            with self._snap_lock:
                try:
                    self._snap_db.execute("PRAGMA wal_checkpoint(PASSIVE)")
                except sqlite3.ProgrammingError:  # closed already
                    pass
                self._snap_db.close()
        with self._lock:
            self._db.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ helpers
    def _write(
        self, sql: str, rows: Iterable[tuple] | tuple = (), *, snapshots: bool = False
    ) -> None:
        """One transaction: ``sql`` with ``rows`` (one tuple: ``execute``; else
        ``executemany``), on the main connection, or with ``snapshots`` on the snapshot
        connection (``BEGIN IMMEDIATE``: it takes the write lock at once)."""
        lock, db = (self._snap_lock, self._snap_db) if snapshots else (self._lock, self._db)
        with lock:
            db.execute("BEGIN IMMEDIATE" if snapshots else "BEGIN")
            try:
                if isinstance(rows, tuple):
                    db.execute(sql, rows)
                else:
                    db.executemany(sql, rows)
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise

    def _read(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    # ------------------------------------------------------------------ streams
    def put_stream(self, stream: str, config: dict[str, Any]) -> None:
        self._write(
            "INSERT INTO streams (id, config, updated) VALUES (?, ?, ?) "
            "ON CONFLICT (id) DO UPDATE SET config = excluded.config, updated = excluded.updated",
            (stream, json.dumps(config), time.time()),
        )

    def delete_stream(self, stream: str) -> None:
        """Forget a stream's configuration, calibrations and snapshot (the alarm log is kept)."""
        with self._lock:
            self._db.execute("BEGIN")
            for table, col in (
                ("streams", "id"),
                ("snapshots", "stream"),
                ("calibrations", "stream"),
            ):
                self._db.execute(f"DELETE FROM {table} WHERE {col} = ?", (stream,))
            self._db.execute("COMMIT")

    def streams(self) -> dict[str, dict[str, Any]]:
        return {sid: json.loads(c) for sid, c in self._read("SELECT id, config FROM streams")}

    # ------------------------------------------------------------------ calibrations
    def add_calibration(
        self, stream: str, *, step: int, seq: int | None, tau_s: float, sigma_hat: list
    ) -> None:
        self._write(
            "INSERT INTO calibrations (stream, step, seq, tau_s, sigma_hat, at) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (stream, step, seq, tau_s, _dumps(sigma_hat), time.time()),
        )

    def calibrations(self, stream: str) -> list[dict[str, Any]]:
        rows = self._read(
            "SELECT step, seq, tau_s, sigma_hat, at FROM calibrations WHERE stream = ? ORDER BY id",
            (stream,),
        )
        return [
            {"step": s, "seq": q, "tau_s": tau, "sigma_hat": json.loads(sig), "at": at}
            for s, q, tau, sig, at in rows
        ]

    # ------------------------------------------------------------------ alarms
    def add_alarms(self, alarms: list[AlarmRecord], updates: Sequence[tuple] = ()) -> list[int]:
        """Commit new alarm runs and the runs that went on (one transaction); call before
        publishing them. ``updates``: ``(row id, last k, count, max g_s, tests, at)``.
        Returns the new rows' ids, in order."""
        if not alarms and not updates:
            return []
        ids: list[int] = []
        with self._lock:
            self._db.execute("BEGIN")
            try:
                for a in alarms:
                    cur = self._db.execute(
                        "INSERT INTO alarms (stream, k, step, t, g_s, tau_s, y_tilde, y_hat, at, "
                        "test, last_k, count, last_at) "
                        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (
                            a.stream, a.k, a.step, a.t, a.g_s, a.tau_s,
                            None if a.y_tilde is None else _dumps(a.y_tilde),
                            None if a.y_hat is None else _dumps(a.y_hat),
                            a.at, a.test, a.k if a.last_k is None else a.last_k, a.count,
                            a.at if a.last_at is None else a.last_at,
                        ),
                    )  # fmt: skip
                    assert cur.lastrowid is not None  # an INSERT always sets it
                    ids.append(cur.lastrowid)
                if updates:
                    self._db.executemany(
                        "UPDATE alarms SET last_k = ?, count = ?, g_s = MAX(g_s, ?), test = ?, "
                        "last_at = ? WHERE id = ?",
                        [(lk, n, g, test, at, i) for i, lk, n, g, test, at in updates],
                    )
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return ids

    def prune_alarms(self, *, max_age_s: float = 0.0, max_rows: int = 0) -> int:
        """Delete runs whose last alarm is older than ``max_age_s`` (0: none) and then the
        oldest beyond ``max_rows`` (0: no cap); returns the rows deleted."""
        deleted = 0
        with self._lock:
            self._db.execute("BEGIN")
            try:
                if max_age_s > 0:
                    cur = self._db.execute(
                        "DELETE FROM alarms WHERE COALESCE(last_at, at) < ?",
                        (time.time() - max_age_s,),
                    )
                    deleted += cur.rowcount
                if max_rows > 0:
                    cur = self._db.execute(
                        "DELETE FROM alarms WHERE id <= (SELECT id FROM alarms ORDER BY id DESC "
                        "LIMIT 1 OFFSET ?)",
                        (max_rows,),
                    )
                    deleted += cur.rowcount
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return deleted

    def alarm_stats(self, stream: str | None = None) -> dict[str, Any]:
        """How much of the alarm log is stored: runs (rows) and alarms, in all or of one
        stream, and the database file's size (bytes, with its WAL)."""
        where, args = ("WHERE stream = ?", (stream,)) if stream is not None else ("", ())
        ((runs, alarms),) = self._read(
            f"SELECT COUNT(*), COALESCE(SUM(count), 0) FROM alarms {where}", args
        )
        out: dict[str, Any] = {"runs": int(runs), "alarms": int(alarms)}
        if stream is None:
            out["db_bytes"] = self.size_bytes()
        return out

    def checkpoint(self) -> None:
        """Move the WAL into the database file and truncate it (the WAL is otherwise recycled
        at ~1000 pages, ~4 MB, by SQLite's automatic checkpoints)."""
        with self._lock:
            self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")

    def size_bytes(self) -> int:
        """The database file and its WAL, in bytes (0 in memory)."""
        if self.path == ":memory:":
            return 0
        return sum(p.stat().st_size for p in (Path(self.path), Path(self.path + "-wal"))
                   if p.exists())  # fmt: skip

    def alarms(
        self, stream: str, *, since: int | None = None, limit: int = 1000
    ) -> tuple[list[AlarmRecord], int]:
        """Alarm runs of ``stream`` whose last alarm has ``k >= since`` (oldest first, at
        most ``limit``), and the total number matching."""
        lo = -(2**63) if since is None else since
        (total,) = self._read(
            "SELECT COUNT(*) FROM alarms WHERE stream = ? AND COALESCE(last_k, k) >= ?",
            (stream, lo),
        )[0]
        rows = self._read(
            "SELECT id, stream, k, step, t, g_s, tau_s, y_tilde, y_hat, at, test, last_k, count, "
            "last_at FROM alarms WHERE stream = ? AND COALESCE(last_k, k) >= ? "
            "ORDER BY k, id LIMIT ?",
            (stream, lo, limit),
        )
        out = [
            AlarmRecord(
                id=i,
                stream=s,
                k=k,
                step=st,
                t=t,
                g_s=g,
                tau_s=tau,
                y_tilde=None if yt is None else json.loads(yt),
                y_hat=None if yh is None else json.loads(yh),
                at=at,
                test=test,
                last_k=k if lk is None else lk,
                count=n,
                last_at=at if la is None else la,
            )  # fmt: skip
            for i, s, k, st, t, g, tau, yt, yh, at, test, lk, n, la in rows
        ]
        return out, int(total)

    # ------------------------------------------------------------------ snapshots
    def put_snapshots(self, snaps: list[tuple[str, int | None, dict, dict]]) -> None:
        """Upsert ``(stream, last seq, detector state, counters)`` rows in one transaction."""
        if not snaps:
            return
        now = time.time()
        self._write(
            "INSERT INTO snapshots (stream, seq, state, counters, at) VALUES (?, ?, ?, ?, ?) "
            "ON CONFLICT (stream) DO UPDATE SET seq = excluded.seq, state = excluded.state, "
            "counters = excluded.counters, at = excluded.at",
            [(s, q, _dumps(st), _dumps(c), now) for s, q, st, c in snaps],
            snapshots=True,
        )

    def snapshots(self) -> dict[str, dict[str, Any]]:
        rows = self._read("SELECT stream, seq, state, counters, at FROM snapshots")
        return {
            s: {"seq": q, "state": json.loads(st), "counters": json.loads(c), "at": at}
            for s, q, st, c, at in rows
        }
