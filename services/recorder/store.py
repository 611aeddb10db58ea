"""The study store: every message of a study, appended to one SQLite file (pure: no Zenoh).

One table, ``messages``, holds a row per message as received: its key, type tag, robot, id
(label, query or request id), the sender's and the recorder's clocks, and the JSON payload as it
was on the wire. Views (``episodes``, ``steps``, ``labels``, ``queries``, ``requests``,
``model_reports``, ``teacher_policies``) unpack the payloads most analyses need. The layout is
documented in ``docs/store.md``.

Durability: WAL journal with ``synchronous=NORMAL``; a committed transaction survives the
recorder's (or any process's) ``kill -9``. Labels, queries, requests, grants and releases carry
an id and are stored once (a UNIQUE index), so a retry or a restarted recorder that hears a
message again does not double it.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from schemas import PROTOCOL_VERSION, Message

LAYOUT_VERSION = 1
"""Version of the store's tables and views; bumped when they change incompatibly."""
STORE_NAME = "store.sqlite"
"""The store's file name inside a run folder."""
SQLITE_HEADER = b"SQLite format 3\x00"

ID_FIELDS: dict[str, str] = {
    "feedback.label": "label_id",
    "robot.episode": "summary_id",
    "feedback.query": "query_id",
    "attention.request": "request_id",
    "attention.grant": "request_id",
    "attention.release": "request_id",
    "teacher.distractor": "answer_id",
}
"""Message types stored once per id, and the field that holds the id."""

ALIVE_JOIN = "alive.join"
ALIVE_LEAVE = "alive.leave"
"""Types of the rows for liveliness tokens appearing and vanishing (not protocol messages)."""
LABELS_REFUSED = "labels.refused"
"""A robot's answers refused (after its last episode, or not its to take), from its receipt
requests: left out of the `labels` view, as out of labels.csv."""
LABELS_TAKEN = "labels.taken"
"""The answers a robot took in, from its receipt requests: of the answers to one query, the
`labels` view keeps the one the robot took (another, that never reached it, is not its)."""
QUERIES_UNANSWERED = "queries.unanswered"
"""The queries a robot, done, took no answer to, from its last receipt requests: an answer to
one of them (one that came after the robot's last receipt) is left out of the `labels` view."""


class StoreError(RuntimeError):
    """A study store that cannot be used; the message says which file and why."""


class NotAStoreError(StoreError):
    """A file that is not a study store (missing, not SQLite, or without its tables)."""


class CorruptStoreError(StoreError):
    """A study store whose file is damaged (truncated, overwritten)."""


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    name  TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS sessions (
    session    INTEGER PRIMARY KEY,
    started_at REAL NOT NULL,
    stopped_at REAL,
    pid        INTEGER NOT NULL,
    host       TEXT NOT NULL,
    study      TEXT,
    stored     INTEGER NOT NULL DEFAULT 0,
    duplicates INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS messages (
    seq         INTEGER PRIMARY KEY,
    received_at REAL NOT NULL,
    key         TEXT NOT NULL,
    type        TEXT NOT NULL,
    robot       TEXT,
    msg_id      TEXT,
    sent_at     REAL,
    session     INTEGER NOT NULL,
    payload     TEXT NOT NULL
);
CREATE UNIQUE INDEX IF NOT EXISTS messages_once ON messages (type, msg_id)
    WHERE msg_id IS NOT NULL;
CREATE INDEX IF NOT EXISTS messages_by_type ON messages (type, robot);

CREATE VIEW IF NOT EXISTS episodes AS
SELECT seq, received_at, sent_at, robot,
       json_extract(payload, '$.condition') AS condition,
       json_extract(payload, '$.episode') AS episode,
       json_extract(payload, '$.episodes_total') AS episodes_total,
       json_extract(payload, '$.return') AS return,
       json_extract(payload, '$.steps') AS steps,
       json_extract(payload, '$.total_steps') AS total_steps,
       json_extract(payload, '$.hazards') AS hazards,
       json_extract(payload, '$.terminated') AS terminated,
       json_extract(payload, '$.queries') AS queries,
       json_extract(payload, '$.labels_positive') AS labels_positive,
       json_extract(payload, '$.labels_negative') AS labels_negative,
       json_extract(payload, '$.model_labels') AS model_labels,
       json_extract(payload, '$.attention_requests') AS attention_requests,
       json_extract(payload, '$.wall_time_s') AS wall_time_s
FROM messages
WHERE seq IN (SELECT max(seq) FROM messages WHERE type = 'robot.episode'
              GROUP BY robot, json_extract(payload, '$.episode'));

CREATE VIEW IF NOT EXISTS steps AS
SELECT seq, received_at, sent_at, robot,
       json_extract(payload, '$.episode') AS episode,
       json_extract(payload, '$.step') AS step,
       json_extract(payload, '$.total_steps') AS total_steps,
       json_extract(payload, '$.state') AS state,
       json_extract(payload, '$.action') AS action,
       json_extract(payload, '$.reward') AS reward,
       json_extract(payload, '$.next_state') AS next_state,
       json_extract(payload, '$.terminated') AS terminated,
       json_extract(payload, '$.truncated') AS truncated,
       json_extract(payload, '$.hazard') AS hazard
FROM messages WHERE type = 'robot.step';

CREATE VIEW IF NOT EXISTS labels AS
WITH taken AS (
    SELECT a.robot AS robot, json_extract(a.payload, '$.query_id') AS query_id,
           a.msg_id AS label_id
    FROM messages t CROSS JOIN json_each(t.payload, '$.labels') AS ids CROSS JOIN messages a
    WHERE t.type = 'labels.taken' AND a.type = 'feedback.label' AND a.msg_id IS NOT NULL
      AND a.msg_id = ids.value AND a.robot = t.robot
)
SELECT seq, received_at, sent_at, robot, msg_id AS label_id,
       json_extract(payload, '$.query_id') AS query_id,
       json_extract(payload, '$.teacher') AS teacher,
       json_extract(payload, '$.state') AS state,
       json_extract(payload, '$.action') AS action,
       json_extract(payload, '$.label') AS label,
       json_extract(payload, '$.delay_actions') AS delay_actions,
       json_extract(payload, '$.attending') AS attending
FROM messages m WHERE type = 'feedback.label'
AND msg_id NOT IN (SELECT value FROM messages r, json_each(r.payload, '$.labels')
                   WHERE r.type = 'labels.refused' AND r.robot = m.robot)
AND (msg_id IN (SELECT label_id FROM taken)
     OR (NOT EXISTS (SELECT 1 FROM taken WHERE taken.robot = m.robot
                     AND taken.query_id = json_extract(m.payload, '$.query_id'))
         AND COALESCE(json_extract(payload, '$.query_id'), '') NOT IN (
             SELECT value FROM messages u, json_each(u.payload, '$.queries')
             WHERE u.type = 'queries.unanswered' AND u.robot = m.robot)));

CREATE VIEW IF NOT EXISTS queries AS
SELECT seq, received_at, sent_at, robot, msg_id AS query_id,
       json_extract(payload, '$.episode') AS episode,
       json_extract(payload, '$.total_steps') AS total_steps,
       json_extract(payload, '$.state') AS state,
       json_extract(payload, '$.action') AS action,
       json_extract(payload, '$.request_id') AS request_id
FROM messages WHERE type = 'feedback.query';

CREATE VIEW IF NOT EXISTS requests AS
SELECT r.msg_id AS request_id, r.robot,
       r.received_at AS requested_at,
       json_extract(r.payload, '$.n_states') AS n_states,
       json_extract(r.payload, '$.confidence') AS confidence,
       json_extract(r.payload, '$.wait_s') AS wait_s,
       g.received_at AS granted_at,
       json_extract(g.payload, '$.teacher') AS teacher,
       e.received_at AS released_at,
       json_extract(e.payload, '$.by') AS released_by,
       json_extract(e.payload, '$.reason') AS reason
FROM messages r
LEFT JOIN messages g ON g.type = 'attention.grant' AND g.msg_id = r.msg_id
LEFT JOIN messages e ON e.type = 'attention.release' AND e.msg_id = r.msg_id
WHERE r.type = 'attention.request';

CREATE VIEW IF NOT EXISTS model_reports AS
SELECT seq, received_at, robot,
       json_extract(payload, '$.trainer') AS trainer,
       json_extract(payload, '$.labels_used') AS labels_used,
       json_extract(payload, '$.accuracy') AS accuracy,
       json_extract(payload, '$.brier') AS brier,
       json_extract(payload, '$.ece') AS ece,
       json_extract(payload, '$.confident_share') AS confident_share,
       json_extract(payload, '$.threshold') AS threshold
FROM messages WHERE type = 'trainer.report';

CREATE VIEW IF NOT EXISTS refused AS
SELECT seq, received_at, sent_at,
       json_extract(payload, '$.service') AS service,
       json_extract(payload, '$.key') AS key,
       json_extract(payload, '$.reason') AS reason
FROM messages WHERE type = 'error.rejected';

CREATE VIEW IF NOT EXISTS teacher_policies AS
SELECT seq, received_at, robot,
       json_extract(payload, '$.teacher') AS teacher,
       json_extract(payload, '$.kind') AS kind,
       json_extract(payload, '$.expected_return') AS expected_return,
       json_extract(payload, '$.random_return') AS random_return,
       payload
FROM messages
WHERE seq IN (SELECT max(seq) FROM messages WHERE type = 'teacher.policy' GROUP BY robot);
"""

_COLUMNS = "received_at, key, type, robot, msg_id, sent_at, session, payload"


@dataclass(frozen=True)
class Record:
    """One row of ``messages`` before it is stored."""

    received_at: float
    key: str
    type: str
    robot: str | None
    msg_id: str | None
    sent_at: float | None
    payload: str


def record_of(key: str, message: Message, payload: bytes | str, received_at: float) -> Record:
    """The row for `message`, received on `key` as `payload` (kept as sent)."""
    kind = str(getattr(message, "type", type(message).__name__))
    robot = getattr(message, "robot", None)
    id_field = ID_FIELDS.get(kind)
    msg_id = getattr(message, id_field) if id_field else None
    text = payload.decode() if isinstance(payload, bytes) else payload
    return Record(received_at, key, kind, robot, msg_id, message.sent_at, text)


def alive_record(key: str, joined: bool, received_at: float) -> Record:
    """The row for a liveliness token (``.../alive/<role>/<name>``) appearing or vanishing."""
    parts = key.split("/")
    role, name = parts[-2], parts[-1]
    kind = ALIVE_JOIN if joined else ALIVE_LEAVE
    payload = json.dumps({"type": kind, "role": role, "name": name})
    robot = name if role == "learner" else None
    return Record(received_at, key, kind, robot, None, None, payload)


def refused_labels_record(robot: str, label_ids: list[str], key: str, at: float) -> Record:
    """The row for answers a robot refused (its receipt request named them)."""
    payload = json.dumps({"type": LABELS_REFUSED, "robot": robot, "labels": label_ids})
    return Record(at, key, LABELS_REFUSED, robot, None, None, payload)


def unanswered_queries_record(robot: str, query_ids: list[str], key: str, at: float) -> Record:
    """The row for queries a robot, done, took no answer to (its receipt request named them)."""
    payload = json.dumps({"type": QUERIES_UNANSWERED, "robot": robot, "queries": query_ids})
    return Record(at, key, QUERIES_UNANSWERED, robot, None, None, payload)


def taken_labels_record(robot: str, label_ids: list[str], key: str, at: float) -> Record:
    """The row for answers a robot took in (its receipt request named them)."""
    payload = json.dumps({"type": LABELS_TAKEN, "robot": robot, "labels": label_ids})
    return Record(at, key, LABELS_TAKEN, robot, None, None, payload)


def _connect(path: Path, readonly: bool) -> sqlite3.Connection:
    if readonly:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, check_same_thread=False)
    else:
        con = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
    return con


class Store:
    """A study store open for appending (the recorder) or for reading (reports, replay)."""

    def __init__(self, con: sqlite3.Connection, path: Path, session: int | None) -> None:
        self.con = con
        self.path = path
        self.session = session
        self.stored = 0
        self.duplicates = 0

    # -- opening ----------------------------------------------------------------------------
    @classmethod
    def create_or_append(cls, path: Path, study: str | None = None) -> Store:
        """Open `path` for appending (creating it), and start a new recorder session in it."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() and path.stat().st_size > 0:
            _check_header(path)
        con = _connect(path, readonly=False)
        try:
            tables = {row[0] for row in con.execute("SELECT name FROM sqlite_master")}
            if tables and "messages" not in tables:
                con.close()
                raise NotAStoreError(f"{path}: an SQLite file, but not a study store")
            con.execute("PRAGMA journal_mode=WAL")
            con.execute("PRAGMA synchronous=NORMAL")
            con.executescript(_SCHEMA)
            with con:
                con.execute("BEGIN")
                con.execute(
                    "INSERT OR IGNORE INTO meta VALUES ('layout', ?), ('created_at', ?), "
                    "('protocol', ?)",
                    (str(LAYOUT_VERSION), repr(time.time()), PROTOCOL_VERSION),
                )
                if study is not None:
                    con.execute("INSERT OR IGNORE INTO meta VALUES ('study', ?)", (study,))
                cur = con.execute(
                    "INSERT INTO sessions (started_at, pid, host, study) VALUES (?, ?, ?, ?)",
                    (time.time(), os.getpid(), socket.gethostname(), study),
                )
        except sqlite3.DatabaseError as exc:
            con.close()
            raise _explain(path, exc) from None
        store = cls(con, path, cur.lastrowid)
        store._check_layout()
        return store

    @classmethod
    def open_readonly(cls, path: Path, check: bool = True) -> Store:
        """Open an existing store to read it; with `check`, verify the file is whole first.

        Raises NotAStoreError or CorruptStoreError with a one-line reason.
        """
        path = Path(path)
        if not path.is_file():
            raise NotAStoreError(f"{path}: no such store file")
        _check_header(path)
        con = _connect(path, readonly=True)
        store = cls(con, path, None)
        try:
            store._check_layout()
            if check:
                problems = [row[0] for row in con.execute("PRAGMA quick_check(3)")]
                if problems != ["ok"]:
                    raise CorruptStoreError(
                        f"{path}: the store is damaged ({'; '.join(problems)[:200]})"
                    )
            con.execute("SELECT count(*) FROM messages").fetchone()
        except sqlite3.DatabaseError as exc:
            con.close()
            raise _explain(path, exc) from None
        except StoreError:
            con.close()
            raise
        return store

    def _check_layout(self) -> None:
        try:
            tables = {row[0] for row in self.con.execute("SELECT name FROM sqlite_master")}
        except sqlite3.DatabaseError as exc:
            raise _explain(self.path, exc) from None
        if not {"meta", "messages", "sessions"} <= tables:
            raise NotAStoreError(f"{self.path}: an SQLite file, but not a study store")
        layout = self.meta().get("layout")
        if layout != str(LAYOUT_VERSION):
            raise NotAStoreError(
                f"{self.path}: store layout {layout}, this version reads layout {LAYOUT_VERSION}"
            )

    # -- writing ----------------------------------------------------------------------------
    def append(self, records: Iterable[Record]) -> int:
        """Store `records` in one transaction, each id once; returns how many were new."""
        rows = [
            (
                r.received_at,
                r.key,
                r.type,
                r.robot,
                r.msg_id,
                r.sent_at,
                self.session,
                r.payload,
            )
            for r in records
        ]
        if not rows:
            return 0
        with self.con:
            self.con.execute("BEGIN")
            before = self.con.total_changes
            self.con.executemany(
                f"INSERT OR IGNORE INTO messages ({_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                rows,
            )
            added = self.con.total_changes - before
            self.stored += added
            self.duplicates += len(rows) - added
            self.con.execute(
                "UPDATE sessions SET stored = ?, duplicates = ? WHERE session = ?",
                (self.stored, self.duplicates, self.session),
            )
        return added

    # -- receipts ---------------------------------------------------------------------------
    def labels_held(self, robot: str, label_ids: list[str]) -> set[str]:
        """Of `label_ids`, those stored as labels for `robot` (committed: what a reader sees).
        One lookup per id in the index of ids, however many labels the store holds."""
        if not label_ids:
            return set()
        try:
            rows = self.con.execute(
                "SELECT m.msg_id FROM json_each(?) AS ids CROSS JOIN messages AS m "
                "WHERE m.type = 'feedback.label' AND m.msg_id = ids.value AND m.robot = ?",
                (json.dumps(label_ids), robot),
            ).fetchall()
        except sqlite3.DatabaseError as exc:
            raise _explain(self.path, exc) from None
        return {row[0] for row in rows}

    def episode_numbers(self, robot: str) -> list[int]:
        """The episode numbers of `robot`'s summaries stored (committed), in increasing order."""
        try:
            rows = self.con.execute(
                "SELECT DISTINCT json_extract(payload, '$.episode') AS n FROM messages "
                "WHERE type = 'robot.episode' AND robot = ? ORDER BY n",
                (robot,),
            ).fetchall()
        except sqlite3.DatabaseError as exc:
            raise _explain(self.path, exc) from None
        return [int(row[0]) for row in rows if row[0] is not None]

    def close(self) -> None:
        """Mark the session stopped (when appending) and close the file."""
        try:
            if self.session is not None:
                with self.con:
                    self.con.execute(
                        "UPDATE sessions SET stopped_at = ? WHERE session = ?",
                        (time.time(), self.session),
                    )
        finally:
            self.con.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- reading ----------------------------------------------------------------------------
    def meta(self) -> dict[str, str]:
        return dict(self.con.execute("SELECT name, value FROM meta").fetchall())

    def count(self, kind: str | None = None) -> int:
        if kind is None:
            row = self.con.execute("SELECT count(*) FROM messages").fetchone()
        else:
            row = self.con.execute("SELECT count(*) FROM messages WHERE type = ?", (kind,))
            row = row.fetchone()
        return int(row[0])

    def counts(self) -> dict[str, int]:
        """Rows per message type."""
        rows = self.con.execute("SELECT type, count(*) FROM messages GROUP BY type")
        return {kind: int(n) for kind, n in rows}

    def rows(self, sql: str, params: tuple[Any, ...] = ()) -> list[dict[str, Any]]:
        """The rows of a query, as dicts (column name -> value)."""
        try:
            cur = self.con.execute(sql, params)
            names = [d[0] for d in cur.description]
            return [dict(zip(names, row, strict=True)) for row in cur]
        except sqlite3.DatabaseError as exc:
            raise _explain(self.path, exc) from None

    def payloads(self, kind: str, robot: str | None = None) -> list[dict[str, Any]]:
        """The decoded JSON payloads of one message type, in arrival order."""
        sql = "SELECT payload FROM messages WHERE type = ?"
        params: tuple[Any, ...] = (kind,)
        if robot is not None:
            sql += " AND robot = ?"
            params = (kind, robot)
        try:
            cur = self.con.execute(sql + " ORDER BY seq", params)
            return [json.loads(row[0]) for row in cur]
        except sqlite3.DatabaseError as exc:
            raise _explain(self.path, exc) from None

    def iter_messages(
        self, after_seq: int = 0, batch: int = 1000
    ) -> Iterator[tuple[int, float, str, str, str]]:
        """(seq, received_at, key, type, payload) of every row, in arrival order."""
        last = after_seq
        while True:
            try:
                chunk = self.con.execute(
                    "SELECT seq, received_at, key, type, payload FROM messages "
                    "WHERE seq > ? ORDER BY seq LIMIT ?",
                    (last, batch),
                ).fetchall()
            except sqlite3.DatabaseError as exc:
                raise _explain(self.path, exc) from None
            if not chunk:
                return
            yield from chunk
            last = chunk[-1][0]


def _check_header(path: Path) -> None:
    with path.open("rb") as f:
        header = f.read(len(SQLITE_HEADER))
    if header != SQLITE_HEADER:
        if not header:
            raise NotAStoreError(f"{path}: the file is empty, not a study store")
        raise NotAStoreError(f"{path}: not an SQLite file, so not a study store")


def _explain(path: Path, exc: sqlite3.DatabaseError) -> StoreError:
    text = str(exc)
    if "malformed" in text or "corrupt" in text or "disk I/O" in text:
        return CorruptStoreError(f"{path}: the store is damaged ({text})")
    if "not a database" in text or "encrypted" in text:
        return NotAStoreError(f"{path}: not a study store ({text})")
    return StoreError(f"{path}: cannot read the store ({text})")
