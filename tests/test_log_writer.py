"""The readings log writer (app.ingest.service.ReadingLogWriter, an app.ops.batches.BatchThread) on
SQLite and Postgres: appends from many tasks go in group commits, stop() commits everything queued
before it, and an append after stop() is refused at once instead of waiting for ever."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from sqlalchemy import event, func, insert, select

from app.database import make_session_factory, utc_now
from app.ingest.models import VALUES_DTYPE, Reading
from app.ingest.service import LogWriterStopped, ReadingLogWriter
from conftest import add_bare_device


@pytest.fixture(scope="module")
def sessions(migrated_engine):
    return make_session_factory(migrated_engine)


def rows(device_id: int, seqs) -> list[dict]:
    return [{"device_id": device_id, "seq": seq, "t": 0.25 * seq, "received_at": utc_now(),
             "values": np.array([seq, np.nan], dtype=VALUES_DTYPE).tobytes()} for seq in seqs]


def stored(sessions, device_id: int) -> list[int]:
    with sessions() as session:
        return list(session.scalars(select(Reading.seq).where(Reading.device_id == device_id).order_by(Reading.seq)))


def test_appends_of_many_tasks_are_committed_together_and_each_is_told(sessions):
    device_ids = [add_bare_device(sessions) for _ in range(4)]
    committed: list[set[int]] = []
    writer = ReadingLogWriter(sessions, max_batch_rows=1000, on_committed=committed.append, gather_seconds=0.05)
    writer.start()

    async def stream():
        for first in range(0, 40, 4):  # each device appends four readings at a time, all at once
            await asyncio.gather(*[writer.append(device_id, rows(device_id, range(first, first + 4)))
                                   for device_id in device_ids])

    try:
        asyncio.run(stream())
    finally:
        writer.stop()
    for device_id in device_ids:
        assert stored(sessions, device_id) == list(range(40))
    assert set().union(*committed) == set(device_ids)
    assert len(committed) < 40  # forty appends, fewer commits: they were grouped


def test_stop_commits_what_was_queued_and_a_later_append_is_refused_at_once(sessions):
    device_id = add_bare_device(sessions)
    writer = ReadingLogWriter(sessions, max_batch_rows=1000, on_committed=lambda _ids: None)

    async def run():
        queued = [asyncio.ensure_future(writer.append(device_id, rows(device_id, [seq]))) for seq in range(5)]
        await asyncio.sleep(0)  # each append is queued (the first starts the thread)
        await asyncio.to_thread(writer.stop)
        await asyncio.gather(*queued)
        with pytest.raises(LogWriterStopped, match="has stopped"):
            await asyncio.wait_for(writer.append(device_id, rows(device_id, [5])), timeout=5)

    asyncio.run(run())
    assert stored(sessions, device_id) == [0, 1, 2, 3, 4]


def test_a_bad_append_fails_alone(sessions):
    device_id = add_bare_device(sessions)
    writer = ReadingLogWriter(sessions, max_batch_rows=1000, on_committed=lambda _ids: None, gather_seconds=0.05)
    writer.start()

    async def run():
        await writer.append(device_id, rows(device_id, [0]))
        return await asyncio.gather(writer.append(device_id, rows(device_id, [1, 2])),
                                    writer.append(device_id, rows(device_id, [0])),  # stored already
                                    writer.append(device_id, rows(device_id, [3])), return_exceptions=True)

    try:
        results = asyncio.run(run())
    finally:
        writer.stop()
    assert results[0] is None and results[2] is None
    assert isinstance(results[1], Exception)
    assert stored(sessions, device_id) == [0, 1, 2, 3]
    with sessions() as session:
        assert session.scalar(select(func.count()).select_from(Reading).where(Reading.device_id == device_id)) == 4


def test_on_sqlite_a_group_commit_is_one_multi_row_statement(migrated_engine, sessions):
    """SQLite: many rows in one INSERT ... VALUES (...), (...) (app.database.make_engine), not an
    executemany that gives the interpreter up and takes it back per row under the write lock.
    Postgres keeps psycopg's executemany."""
    device_id = add_bare_device(sessions)
    statements = []

    def seen(_connection, _cursor, statement, parameters, _context, executemany):
        if statement.startswith("INSERT INTO readings"):
            statements.append((statement.count("(?, ?, ?, ?, ?)") + statement.count("%(") // 5, executemany))

    event.listen(migrated_engine, "before_cursor_execute", seen)
    try:
        with migrated_engine.begin() as connection:
            connection.execute(insert(Reading.__table__), rows(device_id, range(7)))
    finally:
        event.remove(migrated_engine, "before_cursor_execute", seen)
    assert stored(sessions, device_id) == list(range(7))
    if migrated_engine.dialect.name == "sqlite":
        assert [count for count, _ in statements] == [7]  # one statement, every row in it
    else:
        assert statements == [(statements[0][0], True)] and len(statements) == 1  # one executemany


def test_a_steady_stream_of_one_reading_messages_shares_commits_and_a_lone_device_waits_for_none(sessions):
    """Many devices' messages arrive one at a time, spread out (100 a second here): each commit finds
    about one waiting, so a writer that waited for more only after a commit of several never waited
    and committed every message alone. It waits while messages come faster than one per gather time,
    and not for a lone device's."""
    device_ids = [add_bare_device(sessions) for _ in range(20)]
    gather = 0.05
    writer = ReadingLogWriter(sessions, max_batch_rows=1000, on_committed=lambda _ids: None, gather_seconds=gather)
    writer.start()

    async def spread(n_messages: int, every: float, first_seq: int) -> list[float]:
        waits, started = [], asyncio.get_running_loop().time()

        async def one(k: int) -> None:
            await asyncio.sleep(max(0.0, started + k * every - asyncio.get_running_loop().time()))
            device_id = device_ids[k % len(device_ids)]
            sent = asyncio.get_running_loop().time()
            await writer.append(device_id, rows(device_id, [first_seq + k]))
            waits.append(asyncio.get_running_loop().time() - sent)

        await asyncio.gather(*(one(k) for k in range(n_messages)))
        return waits

    try:
        asyncio.run(spread(200, 0.01, 0))  # 100 messages a second: five per gather time
        assert writer.appends == 200
        assert writer.appends / writer.commits >= 2, (writer.commits, writer.appends)
        commits_before = writer.commits
        lone = asyncio.run(spread(5, 0.6, 1000))  # one message every 0.6 s: fewer than one per gather time
        assert writer.commits - commits_before == 5
        # Committed at once, not after a gather's wait; the rate is that of the last commit, so the
        # second message may still wait once (the first one's commit came just after the stream's).
        assert max(lone[2:]) < gather, lone
    finally:
        writer.stop()
    for index, device_id in enumerate(device_ids):
        assert stored(sessions, device_id) == [k for k in range(200) if k % 20 == index] + \
            [1000 + k for k in range(5) if k % 20 == index]
