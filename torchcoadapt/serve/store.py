"""A study's database, through SQLAlchemy 2 (Core): SQLite in WAL mode by default, PostgreSQL by URL.

Tables (the same on every backend)::

    study         key, value                      the operator token, the completion code, the config
    participants  id, number, token_hash, tab,    who plays, where they are, when they were last seen
                  source (JSON: PROLIFIC_PID, STUDY_ID, SESSION_ID), created, last_contact,
                  next_trial, updates, theta_deg, completed
    trials        (participant, trial) key,       one row per committed trial: what the server issued
                  issued, raw, t_ms, frames (JSON), and what the page sent back; its outcome
                  steps, reached, ret, reach_s, theta_deg, block, t0, received
    updates       (participant, update) key,      one row per learning step: its record (play's
                  after_trial, record (JSON),     session ``update`` line) and the learner's state
                  state (bytes)                   after it (torch.save), in the trial's transaction

A trial and, when it completes an update, the update with the learner's state, are one
transaction, committed before the page hears back (:meth:`Store.commit_trial`). The key
(participant, trial) makes a resent trial a no-op: the first copy stays.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import queue
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import (
    Boolean,
    Column,
    Float,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Table,
    Text,
    bindparam,
    create_engine,
    event,
    func,
    insert,
    select,
    update,
)
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError

metadata = MetaData()

study = Table(
    "study", metadata, Column("key", String(64), primary_key=True), Column("value", Text, nullable=False)
)
participants = Table(
    "participants",
    metadata,
    Column("id", String(64), primary_key=True),
    Column("number", Integer, nullable=False, unique=True),
    Column("token_hash", String(64), nullable=False),
    Column("tab", String(64), nullable=False, default=""),
    Column("source", Text, nullable=False, default="{}"),
    Column("created", Float, nullable=False),
    Column("last_contact", Float, nullable=False),
    Column("next_trial", Integer, nullable=False, default=0),
    Column("updates", Integer, nullable=False, default=0),
    Column("theta_deg", Float, nullable=False),
    Column("completed", Boolean, nullable=False, default=False),
)
trials = Table(
    "trials",
    metadata,
    Column("participant", String(64), primary_key=True),
    Column("trial", Integer, primary_key=True),
    Column("issued", Text, nullable=False),
    Column("raw", Text, nullable=False),
    Column("t_ms", Text, nullable=False),
    Column("frames", Text, nullable=False),
    Column("samples", Integer, nullable=False),
    Column("t0", Float, nullable=False),
    Column("steps", Integer, nullable=False),
    Column("reached", Boolean, nullable=False),
    Column("ret", Float, nullable=False),
    Column("reach_s", Float, nullable=False),
    Column("theta_deg", Float, nullable=False),
    Column("block", Integer, nullable=False),
    Column("received", Float, nullable=False),
)
updates = Table(
    "updates",
    metadata,
    Column("participant", String(64), primary_key=True),
    Column("update", Integer, primary_key=True),
    Column("after_trial", Integer, nullable=False),
    Column("record", Text, nullable=False),
    Column("state", LargeBinary, nullable=False),
)


@functools.cache
def _move(keys: tuple[str, ...]) -> Any:
    """``UPDATE participants SET key = :v_key, ... WHERE id = :pid`` (one statement, many rows)."""
    return (
        update(participants)
        .where(participants.c.id == bindparam("pid"))
        .values({k: bindparam(f"v_{k}") for k in keys})
    )


def token_hash(token: str) -> str:
    """What the database keeps of a participant's secret: its SHA-256."""
    return hashlib.sha256(token.encode()).hexdigest()


def sqlite_url(path: Path) -> str:
    return f"sqlite:///{path}"


def make_engine(url: str) -> Engine:
    """The engine of ``url``; SQLite gets WAL, full sync (a committed trial survives a SIGKILL and a
    power cut) and a busy timeout, PostgreSQL a small pool."""
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30}, pool_size=4)

        @event.listens_for(engine, "connect")
        def _pragmas(conn: Any, record: Any) -> None:
            cur = conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        return engine
    return create_engine(url, pool_size=8, max_overflow=4, pool_pre_ping=True)


@dataclass
class TrialRow:
    """A committed trial as stored."""

    participant: str
    trial: int
    issued: dict[str, Any]
    raw: list[list[float]]
    t_ms: list[float]
    frames: list[float]
    samples: int
    t0: float
    steps: int
    reached: bool
    ret: float
    reach_s: float
    theta_deg: float
    block: int
    received: float


def _trial_row(r: Any) -> TrialRow:
    return TrialRow(
        r.participant,
        r.trial,
        json.loads(r.issued),
        json.loads(r.raw),
        json.loads(r.t_ms),
        json.loads(r.frames),
        r.samples,
        r.t0,
        r.steps,
        bool(r.reached),
        r.ret,
        r.reach_s,
        r.theta_deg,
        r.block,
        r.received,
    )


class Store:
    """The study's tables on one engine; every method is one short transaction (thread-safe)."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = make_engine(url)
        self._adding = threading.Lock()
        self._queue: queue.Queue[Any] = queue.Queue()
        self._queue_lock = threading.Lock()
        self._committer: threading.Thread | None = None
        # SQLite has one writer at a time and makes a second one sleep and retry (its busy
        # handler backs off by up to 100 ms): this process's writes take turns here instead.
        self._writing: Any = threading.Lock() if url.startswith("sqlite") else contextlib.nullcontext()
        metadata.create_all(self.engine)

    def close(self) -> None:
        with self._queue_lock:
            if self._committer is not None and self._committer.is_alive():
                self._queue.put(None)
                self._committer.join(timeout=60)
            self._committer = None
        self.engine.dispose()

    # -- the study

    def study_value(self, key: str, default: str) -> str:
        """``study[key]``, set to ``default`` the first time it is asked for (the first start wins)."""
        with self._writing, self.engine.begin() as conn:
            row = conn.execute(select(study.c.value).where(study.c.key == key)).first()
            if row is not None:
                return str(row[0])
            try:
                with conn.begin_nested():
                    conn.execute(insert(study).values(key=key, value=default))
            except IntegrityError:
                return str(conn.execute(select(study.c.value).where(study.c.key == key)).scalar_one())
            return default

    # -- participants

    def participant(self, pid: str) -> Any | None:
        with self.engine.connect() as conn:
            return conn.execute(select(participants).where(participants.c.id == pid)).first()

    def participant_by_token(self, token: str) -> Any | None:
        with self.engine.connect() as conn:
            return conn.execute(
                select(participants).where(participants.c.token_hash == token_hash(token))
            ).first()

    def count(self) -> int:
        with self.engine.connect() as conn:
            return int(conn.execute(select(func.count()).select_from(participants)).scalar_one())

    def add_participant(
        self, pid: str, token: str, source: dict[str, str], theta_deg: float, cap: int
    ) -> int | None:
        """Add ``pid`` with the next number; None when the study is full or the id is taken."""
        with self._adding:  # one at a time: the numbers are counted
            for _ in range(5):
                now = time.time()
                with self._writing, self.engine.begin() as conn:
                    n = int(conn.execute(select(func.count()).select_from(participants)).scalar_one())
                    if n >= cap:
                        return None
                    if conn.execute(select(participants.c.id).where(participants.c.id == pid)).first():
                        return None
                    try:
                        with conn.begin_nested():
                            conn.execute(
                                insert(participants).values(
                                    id=pid, number=n, token_hash=token_hash(token), tab="",
                                    source=json.dumps(source), created=now, last_contact=now, next_trial=0,
                                    updates=0, theta_deg=theta_deg, completed=False,
                                )
                            )  # fmt: skip
                    except IntegrityError:
                        continue  # another process took the number (a shared PostgreSQL): count again
                    return n
            return None

    def touch(self, pid: str, tab: str | None = None) -> None:
        values: dict[str, Any] = {"last_contact": time.time()}
        if tab is not None:
            values["tab"] = tab
        with self._writing, self.engine.begin() as conn:
            conn.execute(update(participants).where(participants.c.id == pid).values(**values))

    def all_participants(self) -> list[Any]:
        with self.engine.connect() as conn:
            return list(conn.execute(select(participants).order_by(participants.c.number)))

    # -- trials and updates

    def commit_trial(
        self,
        row: dict[str, Any],
        participant: dict[str, Any],
        update_row: dict[str, Any] | None,
    ) -> bool:
        """Insert the trial (and its update with the learner's state) and move the participant on,
        in one transaction; False (nothing written) when the trial was committed before. Returns
        once the transaction is durable (:meth:`commit`, waited for)."""
        return self.commit(row, participant, update_row).result()

    def commit(
        self,
        row: dict[str, Any],
        participant: dict[str, Any],
        update_row: dict[str, Any] | None,
    ) -> Future[bool]:
        """:meth:`commit_trial` without the wait: the future is done once the transaction is durable.

        Trials that arrive together are committed together (a group commit, by one thread: one
        transaction, one sync of the log for all of them), so the sync's cost is shared when many
        participants play at once, and the event loop waits for none of it."""
        done: Future[bool] = Future()
        with self._queue_lock:
            if self._committer is None or not self._committer.is_alive():
                self._committer = threading.Thread(target=self._commit_loop, name="commit", daemon=True)
                self._committer.start()
            self._queue.put((row, participant, update_row, done))
        return done

    def _commit_loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = [first]
            while len(batch) < 256:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    self._queue.put(None)  # stop after this batch
                    break
                batch.append(item)
            try:
                results = self._commit_batch(batch)
            except BaseException as err:  # the transaction rolled back: none of them is committed
                for *_, done in batch:
                    done.set_exception(err)
                continue
            for (*_, done), ok in zip(batch, results, strict=True):
                done.set_result(ok)

    def _commit_batch(self, batch: list[Any]) -> list[bool]:
        """One transaction for the batch: its trials, updates and participants each in one
        statement executed for all the rows. Should a trial be there already (sent again and
        committed by another server on the same database), the transaction is rolled back and the
        batch committed row by row (:meth:`_commit_rows`), each trial in a savepoint of its own."""
        try:
            with self._writing, self.engine.begin() as conn:
                conn.execute(insert(trials), [row for row, *_ in batch])
                ups = [u for _, _, u, _ in batch if u is not None]
                if ups:
                    conn.execute(insert(updates), ups)
                by_keys: dict[tuple[str, ...], list[dict[str, Any]]] = {}
                for row, participant, _, _ in batch:
                    values = {f"v_{k}": v for k, v in participant.items()}
                    by_keys.setdefault(tuple(sorted(participant)), []).append(
                        {"pid": row["participant"], **values}
                    )
                for keys, rows in by_keys.items():
                    conn.execute(_move(keys), rows)
            return [True] * len(batch)
        except IntegrityError:
            return self._commit_rows(batch)

    def _commit_rows(self, batch: list[Any]) -> list[bool]:
        results = []
        with self._writing, self.engine.begin() as conn:
            for row, participant, update_row, _ in batch:
                try:
                    with conn.begin_nested():
                        conn.execute(insert(trials).values(**row))
                except IntegrityError:
                    results.append(False)
                    continue
                if update_row is not None:
                    conn.execute(insert(updates).values(**update_row))
                conn.execute(
                    update(participants).where(participants.c.id == row["participant"]).values(**participant)
                )
                results.append(True)
        return results

    def trials_of(self, pid: str, start: int = 0) -> list[TrialRow]:
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(trials)
                .where(trials.c.participant == pid, trials.c.trial >= start)
                .order_by(trials.c.trial)
            )
            return [_trial_row(r) for r in rows]

    def trial(self, pid: str, k: int) -> TrialRow | None:
        with self.engine.connect() as conn:
            r = conn.execute(select(trials).where(trials.c.participant == pid, trials.c.trial == k)).first()
            return None if r is None else _trial_row(r)

    def last_update(self, pid: str) -> Any | None:
        """The latest update of ``pid`` (its state), or None before the first."""
        with self.engine.connect() as conn:
            return conn.execute(
                select(updates).where(updates.c.participant == pid).order_by(updates.c.update.desc()).limit(1)
            ).first()

    def updates_of(self, pid: str) -> list[dict[str, Any]]:
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(updates.c.record).where(updates.c.participant == pid).order_by(updates.c.update)
            )
            return [json.loads(r[0]) for r in rows]

    def theta_curves(self) -> dict[str, list[list[float]]]:
        """Each participant's theta after each trial, ``[[trial, theta_deg], ...]`` (the operator's plot)."""
        out: dict[str, list[list[float]]] = {}
        with self.engine.connect() as conn:
            for pid, k, theta in conn.execute(
                select(trials.c.participant, trials.c.trial, trials.c.theta_deg).order_by(
                    trials.c.participant, trials.c.trial
                )
            ):
                out.setdefault(pid, []).append([k, theta])
        return out

    def size_bytes(self) -> int | None:
        """The database's size on disk (SQLite: the file and its WAL), None where not a file."""
        if not self.url.startswith("sqlite:///"):
            return None
        path = Path(self.url.removeprefix("sqlite:///"))
        return sum(p.stat().st_size for p in (path, Path(f"{path}-wal")) if p.exists())

    def iter_ids(self) -> Iterator[str]:
        with self.engine.connect() as conn:
            yield from (r[0] for r in conn.execute(select(participants.c.id).order_by(participants.c.number)))
