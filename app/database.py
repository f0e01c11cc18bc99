"""The SQLAlchemy engine, the declarative base and the request-scoped session."""

from __future__ import annotations

import fcntl
import threading
from datetime import datetime, timezone

from sqlalchemy import DateTime, Engine, MetaData, create_engine, event
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.types import TypeDecorator

from app.config import Settings

# Explicit constraint names: Alembic can then drop and alter them on both SQLite and
# Postgres, and autogenerate compares like with like.
NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class UtcDateTime(TypeDecorator):
    """A timezone-aware UTC datetime on every backend (SQLite stores it naive)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is not None and value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        return value.astimezone(timezone.utc) if value is not None else None

    def process_result_value(self, value, dialect):
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=timezone.utc)
        return value


def utc_now() -> datetime:
    return datetime.now(timezone.utc)


def make_engine(settings: Settings) -> Engine:
    url = settings.resolved_database_url
    if url.startswith("sqlite"):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        # Many learner threads and one log writer share the file: WAL lets readers run
        # beside the single writer, and the busy timeout makes writers queue, not fail.
        # The pool: a connection for each thread that reads at once (a worker's hundred learner
        # threads read the log every learn interval), never a wait for one; beyond 32 they are
        # opened and closed as needed (an SQLite connection is cheap to open).
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 60},
                               pool_size=32, max_overflow=-1)
        synchronous = settings.sqlite_synchronous

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection, _record):
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute(f"PRAGMA synchronous={synchronous}")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.close()

        # A group commit's rows go in INSERT ... VALUES (...), (...) statements (SQLAlchemy's
        # "insertmanyvalues", up to 1,000 rows each, bind processing as before) instead of the DBAPI's
        # executemany: sqlite3 gives the interpreter up and takes it back for every row of an
        # executemany, and beside a thread that computes (a learner; the server's event loop) each
        # take waits its turn while the transaction holds the database's one write lock. Measured
        # (bench/group_commit.py, 100 rows, interleaved with executemany in one process): beside a
        # learning thread 0.65-0.78x the wall time (median), 0.66-0.85x (p90); alone 0.9x.
        # Set before any statement is compiled (the compiled form caches it).
        engine.dialect.use_insertmanyvalues_wo_returning = True
        return engine
    # One connection per learner thread at most, plus the log writer and the requests.
    return create_engine(url, pool_size=10, max_overflow=40, pool_pre_ping=True)


class SqliteWriteGate:
    """A lock file beside an SQLite database that its busiest writers (the readings-log writer, the
    learners' derived writer) take, in every process, around each write transaction.

    SQLite's own write lock makes a waiting writer sleep and retry (the busy handler: 1, 2, 5, 10,
    15, 20, 25 ... 100 ms): one that comes a moment after another waits at least the next
    sleep, and under load acks waited for those sleeps, not for the commits. ``flock`` queues in
    the kernel and hands over at once. Writers that do not take the gate (lease polls, checkpoints,
    REST) still queue through SQLite's lock as before, so the gate only orders, it guards nothing.
    """

    def __init__(self, database_path: str):
        self.path = database_path + ".write-gate"
        # Each thread keeps its own open handle (flock excludes per open file, so two threads'
        # handles exclude each other as two processes' do); opening and closing it per
        # transaction cost 26 us of CPU against 5 for the lock and unlock alone. A thread's
        # handle closes when the thread ends (its thread-local data goes).
        self._local = threading.local()

    def __enter__(self):
        handle = getattr(self._local, "handle", None)
        if handle is None:
            handle = self._local.handle = open(self.path, "a+b")
        fcntl.flock(handle, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        fcntl.flock(self._local.handle, fcntl.LOCK_UN)
        return False


class _NoGate:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def write_gate(engine: Engine):
    """The :class:`SqliteWriteGate` of an SQLite file database, else a gate that does nothing."""
    url = engine.url
    if url.get_backend_name() == "sqlite" and url.database and url.database != ":memory:":
        return SqliteWriteGate(url.database)
    return _NoGate()


def discard_connection(connection) -> None:
    """Invalidate and close a connection a writer thread kept (after an error: it may be broken)."""
    if connection is not None:
        try:
            connection.invalidate()
            connection.close()
        except Exception:
            pass


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


def in_range(query, t_column, seq_column, start: float | None, end: float | None, after_seq: int | None):
    """Restrict a query to device times in [start, end] and seqs after ``after_seq`` (paging)."""
    if start is not None:
        query = query.where(t_column >= start)
    if end is not None:
        query = query.where(t_column <= end)
    if after_seq is not None:
        query = query.where(seq_column > after_seq)
    return query


def one_page(rows: list, limit: int) -> tuple[list, bool]:
    """The first ``limit`` of ``limit + 1`` fetched rows, and whether there are more."""
    return rows[:limit], len(rows) > limit
