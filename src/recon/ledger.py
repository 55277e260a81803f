"""Durable record of pass processing: an SQLite ledger that survives SIGKILL at any moment.

One row per pass (its id is the pass folder's name)::

    passes(pass_id PK, source, input_key, input_hashes (JSON), recipe_hash, state,
           attempts, error, permanent, partition, products (JSON), summary (JSON),
           created_at, updated_at, started_at, finished_at)
    history(id PK, pass_id, at, state, detail)          append-only log of every transition

``state`` is ``queued -> running -> done | failed``. ``input_key`` is the SHA-256 of the input
files' hashes and the recipe hash: a pass is *done* only for the inputs and recipe it was done
with. Every change is one transaction in WAL mode with ``synchronous = FULL``, so after a
SIGKILL the database holds exactly the transitions that committed. A row left in ``running`` by
a killed process is *interrupted*: :meth:`Ledger.recover` puts it back to ``queued`` (the
attempt stays counted) and its staging folder is discarded, so work is redone, never lost, and
never published twice (publication is idempotent: same partition, files replaced).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import sqlite3
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

STATES = ("queued", "running", "done", "failed")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS passes (
    pass_id      TEXT PRIMARY KEY,
    source       TEXT NOT NULL,
    input_key    TEXT NOT NULL,
    input_hashes TEXT NOT NULL,
    recipe_hash  TEXT NOT NULL,
    state        TEXT NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed')),
    attempts     INTEGER NOT NULL DEFAULT 0,
    error        TEXT,
    permanent    INTEGER NOT NULL DEFAULT 0,
    partition    TEXT,
    products     TEXT,
    summary      TEXT,
    created_at   TEXT NOT NULL,
    updated_at   TEXT NOT NULL,
    started_at   TEXT,
    finished_at  TEXT
);
CREATE TABLE IF NOT EXISTS history (
    id       INTEGER PRIMARY KEY AUTOINCREMENT,
    pass_id  TEXT NOT NULL,
    at       TEXT NOT NULL,
    state    TEXT NOT NULL,
    detail   TEXT
);
CREATE INDEX IF NOT EXISTS history_pass ON history(pass_id);
"""


def utc_now() -> str:
    """Current UTC time, ISO 8601 with microseconds and ``Z``."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


@dataclass(frozen=True)
class PassRecord:
    """One ledger row."""

    pass_id: str
    source: str
    input_key: str
    input_hashes: dict[str, str]
    recipe_hash: str
    state: str
    attempts: int
    error: str | None
    permanent: bool
    partition: str | None
    products: dict[str, str]
    summary: dict[str, Any]
    created_at: str
    updated_at: str
    started_at: str | None
    finished_at: str | None


def _row(r: sqlite3.Row) -> PassRecord:
    return PassRecord(
        pass_id=r["pass_id"], source=r["source"], input_key=r["input_key"],
        input_hashes=json.loads(r["input_hashes"]), recipe_hash=r["recipe_hash"], state=r["state"],
        attempts=int(r["attempts"]), error=r["error"], permanent=bool(r["permanent"]), partition=r["partition"],
        products=json.loads(r["products"] or "{}"), summary=json.loads(r["summary"] or "{}"),
        created_at=r["created_at"], updated_at=r["updated_at"], started_at=r["started_at"],
        finished_at=r["finished_at"],
    )


class Ledger:
    """The SQLite ledger at ``path`` (created with its folder when absent, unless ``readonly``)."""

    def __init__(self, path: str | Path, *, readonly: bool = False, timeout_s: float = 30.0):
        self.path = Path(path)
        self.readonly = readonly
        if readonly:
            # a database closed cleanly has no WAL: read it immutably (no -wal/-shm files are
            # created, nothing on disk changes). A WAL left by a writer still running, or killed,
            # holds committed records an immutable read would not see (recon watch --status right
            # after a SIGTERM once printed an empty ledger: the runner's connection outlived the
            # watch's, so its close did not checkpoint): read through it (mode=ro; SQLite may add
            # the -shm index), still without writing the database
            wal = self.path.with_name(self.path.name + "-wal")
            dirty = wal.exists() and wal.stat().st_size > 0
            uri = f"file:{self.path.resolve()}?mode=ro" + ("" if dirty else "&immutable=1")
            self.db = sqlite3.connect(uri, uri=True, timeout=timeout_s, isolation_level=None)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(str(self.path), timeout=timeout_s, isolation_level=None)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=FULL")
            self.db.executescript(_SCHEMA)
        self.db.row_factory = sqlite3.Row

    def close(self) -> None:
        """Close the connection (checkpoints the WAL)."""
        self.db.close()

    def __enter__(self) -> "Ledger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        if self.readonly:
            raise PermissionError(f"ledger {self.path} opened read-only")
        self.db.execute("BEGIN IMMEDIATE")
        try:
            yield self.db
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        self.db.execute("COMMIT")

    def _log(self, c: sqlite3.Connection, pass_id: str, state: str, detail: str | None, at: str) -> None:
        c.execute("INSERT INTO history(pass_id, at, state, detail) VALUES (?, ?, ?, ?)", (pass_id, at, state, detail))

    # ---------------------------------------------------------------- reads
    def get(self, pass_id: str) -> PassRecord | None:
        """The row of ``pass_id`` or None."""
        r = self.db.execute("SELECT * FROM passes WHERE pass_id = ?", (pass_id,)).fetchone()
        return None if r is None else _row(r)

    def all(self) -> list[PassRecord]:
        """All rows, by pass id."""
        return [_row(r) for r in self.db.execute("SELECT * FROM passes ORDER BY pass_id")]

    def history(self, pass_id: str | None = None) -> list[tuple[str, str, str, str | None]]:
        """``(pass_id, at, state, detail)`` transitions in commit order."""
        q = "SELECT pass_id, at, state, detail FROM history"
        args: tuple = ()
        if pass_id is not None:
            q += " WHERE pass_id = ?"
            args = (pass_id,)
        return [tuple(r) for r in self.db.execute(q + " ORDER BY id", args)]

    def counts(self) -> dict[str, int]:
        """Number of passes per state."""
        d = dict.fromkeys(STATES, 0)
        for r in self.db.execute("SELECT state, COUNT(*) FROM passes GROUP BY state"):
            d[r[0]] = int(r[1])
        return d

    # ---------------------------------------------------------------- transitions
    def enqueue(self, pass_id: str, source: str, input_key: str, input_hashes: Mapping[str, str],
                recipe_hash: str) -> PassRecord:
        """Record a pass as ``queued`` for these inputs (a new key resets attempts and error)."""
        now = utc_now()
        with self._tx() as c:
            old = c.execute("SELECT input_key, attempts FROM passes WHERE pass_id = ?", (pass_id,)).fetchone()
            if old is None:
                c.execute("INSERT INTO passes(pass_id, source, input_key, input_hashes, recipe_hash, state, "
                          "created_at, updated_at) VALUES (?, ?, ?, ?, ?, 'queued', ?, ?)",
                          (pass_id, source, input_key, json.dumps(dict(input_hashes), sort_keys=True),
                           recipe_hash, now, now))
            else:
                same = old["input_key"] == input_key
                c.execute("UPDATE passes SET source = ?, input_key = ?, input_hashes = ?, recipe_hash = ?, "
                          "state = 'queued', attempts = ?, error = CASE WHEN ? THEN error ELSE NULL END, "
                          "permanent = 0, updated_at = ? WHERE pass_id = ?",
                          (source, input_key, json.dumps(dict(input_hashes), sort_keys=True), recipe_hash,
                           int(old["attempts"]) if same else 0, int(same), now, pass_id))
            self._log(c, pass_id, "queued", input_key[:16], now)
        return self.get(pass_id)  # type: ignore[return-value]

    def start(self, pass_id: str, owner: str | None = None) -> None:
        """``queued -> running``; counts an attempt."""
        now = utc_now()
        with self._tx() as c:
            n = c.execute("UPDATE passes SET state = 'running', attempts = attempts + 1, started_at = ?, "
                          "updated_at = ? WHERE pass_id = ? AND state = 'queued'", (now, now, pass_id)).rowcount
            if n != 1:
                raise RuntimeError(f"ledger: pass {pass_id!r} is not queued; cannot start it")
            self._log(c, pass_id, "running", owner or f"pid {os.getpid()}", now)

    def finish(self, pass_id: str, partition: str, products: Mapping[str, str], summary: Mapping[str, Any]) -> None:
        """``running -> done`` with the published partition and product hashes."""
        now = utc_now()
        with self._tx() as c:
            c.execute("UPDATE passes SET state = 'done', error = NULL, permanent = 0, partition = ?, products = ?, "
                      "summary = ?, finished_at = ?, updated_at = ? WHERE pass_id = ?",
                      (partition, json.dumps(dict(products), sort_keys=True),
                       json.dumps(dict(summary), sort_keys=True, default=str), now, now, pass_id))
            self._log(c, pass_id, "done", partition, now)

    def fail(self, pass_id: str, error: str, *, permanent: bool) -> None:
        """``running -> failed``; ``permanent`` = the same inputs will fail again (bad input)."""
        now = utc_now()
        with self._tx() as c:
            c.execute("UPDATE passes SET state = 'failed', error = ?, permanent = ?, finished_at = ?, "
                      "updated_at = ? WHERE pass_id = ?", (error, int(permanent), now, now, pass_id))
            self._log(c, pass_id, "failed", error, now)

    def recover(self) -> list[str]:
        """Requeue every ``running`` row (its process died); returns their pass ids."""
        now = utc_now()
        with self._tx() as c:
            ids = [r[0] for r in c.execute("SELECT pass_id FROM passes WHERE state = 'running'")]
            for pid in ids:
                c.execute("UPDATE passes SET state = 'queued', updated_at = ? WHERE pass_id = ?", (now, pid))
                self._log(c, pid, "queued", "interrupted: requeued after restart", now)
        return ids
