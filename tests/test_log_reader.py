"""The learners' group read of the log (app.learning.reader, app.ingest.service.logs_after) against
the one-device read it replaces (log_after), on SQLite and Postgres: each learner gets exactly the
rows its own query would have given, whatever the seqs, limits and company of its read."""

from __future__ import annotations

import random
import threading
import time
import uuid

import numpy as np
import pytest
from sqlalchemy import create_engine, insert
from sqlalchemy.exc import DBAPIError

from app.database import make_session_factory
from app.devices.models import Device
from app.ingest.models import VALUES_DTYPE, Reading
from app.ingest.service import LOGS_AFTER_MOST, log_after, logs_after
from app.learning.reader import LogReader


@pytest.fixture(scope="module")
def engine(migrated_engine):
    return migrated_engine


def devices_with_logs(engine, n: int, seed: int) -> dict[int, list[int]]:
    """``n`` new devices, each with a log of its own: seqs with gaps (a device may skip seqs), some
    inserted out of order, one device with none. Returns each device's stored seqs."""
    rng = random.Random(seed)
    sessions = make_session_factory(engine)
    with sessions() as session:
        devices = [Device(name=f"arm-{uuid.uuid4().hex[:8]}", sensor_spec_name="custom", sensors=[],
                          engine_profile={}, ingest_token_sha256=uuid.uuid4().hex) for _ in range(n)]
        session.add_all(devices)
        session.commit()
        seqs = {device.id: sorted(rng.sample(range(400), rng.randrange(0, 120))) for device in devices}
        seqs[devices[0].id] = []
        rows = [{"device_id": device_id, "seq": seq, "t": 0.25 * seq + device_id,
                 "values": np.array([seq, device_id, np.nan], dtype=VALUES_DTYPE).tobytes()}
                for device_id, stored in seqs.items() for seq in stored]
        rng.shuffle(rows)
        if rows:
            session.execute(insert(Reading.__table__), rows)
        session.commit()
    return seqs


def as_tuples(rows) -> list[tuple]:
    return [(int(seq), float(t), bytes(values)) for seq, t, values in rows]


def test_a_group_read_gives_each_device_what_its_own_read_gives(engine):
    seqs = devices_with_logs(engine, 12, seed=1)
    rng = random.Random(2)
    wanted = []
    for device_id, stored in seqs.items():
        for _ in range(3):  # a device twice in one group (an old learner stopping beside its successor)
            after = rng.choice([-1, *stored, 500]) if stored else -1
            wanted.append((device_id, after, rng.choice([1, 3, 64, 256])))
    rng.shuffle(wanted)
    chunks = logs_after(engine, wanted)
    assert len(chunks) == len(wanted)
    for (device_id, after, limit), chunk in zip(wanted, chunks):
        assert as_tuples(chunk) == as_tuples(log_after(engine, device_id, after, limit))
        expected = [seq for seq in seqs[device_id] if seq > after][:limit]
        assert [seq for seq, _, _ in chunk] == expected


def test_more_devices_than_one_statement_holds(engine):
    seqs = devices_with_logs(engine, 5, seed=3)
    ids = list(seqs)
    wanted = [(ids[k % len(ids)], k % 7 - 1, 1 + k % 5) for k in range(LOGS_AFTER_MOST * 2 + 3)]
    chunks = logs_after(engine, wanted)
    assert [as_tuples(chunk) for chunk in chunks] == [as_tuples(log_after(engine, *w)) for w in wanted]


def test_one_take_reads_for_every_learner_waiting_and_theirs_find_their_rows(engine):
    seqs = devices_with_logs(engine, 8, seed=4)
    reader = LogReader(engine)
    wants = [reader.want(device_id, stored[len(stored) // 2] if stored else -1, 16) for device_id, stored in seqs.items()]
    forgotten = reader.want(wants[0].device_id, -1, 16)
    reader.forget(forgotten)  # its learner stopped before its turn: read for nobody
    for want in wants:  # the learners' turns, one after the other, each with the slot
        assert as_tuples(reader.take(want)) == as_tuples(log_after(engine, want.device_id, want.after, want.limit))
    assert (reader.groups, reader.reads) == (1, len(wants))
    assert forgotten.rows is None


def test_rows_read_for_a_waiting_learner_are_a_prefix_of_its_chunk_when_more_came_meanwhile(engine):
    seqs = devices_with_logs(engine, 2, seed=6)
    first, second = seqs
    top = max(seqs[second], default=-1)
    reader = LogReader(engine)
    mine, waiting = reader.want(first, -1, 256), reader.want(second, top, 256)
    reader.take(mine)  # reads for the waiting learner too: nothing after its top yet
    with make_session_factory(engine)() as session:
        session.execute(insert(Reading.__table__), [{"device_id": second, "seq": top + 1 + k, "t": float(k),
                                                     "values": b""} for k in range(3)])
        session.commit()
    assert reader.take(waiting) == []  # what the log held at the group read
    again = reader.want(second, top, 256)
    assert [seq for seq, _, _ in reader.take(again)] == [top + 1, top + 2, top + 3]  # the next read has them


def test_learners_taking_turns_in_one_slot_are_read_in_groups_each_getting_its_own_rows(engine):
    seqs = devices_with_logs(engine, 40, seed=7)
    reader = LogReader(engine)
    slot = threading.Semaphore(1)
    results, errors = {}, []
    start = threading.Barrier(len(seqs))

    def learner(device_id: int, after: int) -> None:
        try:
            start.wait()
            for _ in range(3):  # three chunks each, as a learner does
                want = reader.want(device_id, after, 4)
                with slot:
                    rows = as_tuples(reader.take(want))
                    time.sleep(0.002)  # learning the chunk: the others queue for the slot meanwhile
                results.setdefault(device_id, []).extend(rows)
                time.sleep(0.01)  # its derived writes and learn interval, out of the slot
                after = rows[-1][0] if rows else after
        except Exception as error:  # pragma: no cover - reported below
            errors.append(error)

    afters = {device_id: (stored[len(stored) // 3] if stored else -1) for device_id, stored in seqs.items()}
    threads = [threading.Thread(target=learner, args=item) for item in afters.items()]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert not errors
    assert results == {device_id: as_tuples(log_after(engine, device_id, after, 12)) for device_id, after in afters.items()}
    assert reader.reads == 3 * len(seqs)
    assert reader.groups < reader.reads / 4  # gathered: not one statement per learner


def test_a_failed_group_read_fails_each_of_its_reads_and_the_next_read_works(engine, tmp_path):
    seqs = devices_with_logs(engine, 2, seed=5)
    device_id = next(device for device, stored in seqs.items() if stored)
    # A database with no readings table: the statement fails in the database, as a lost one would.
    broken = create_engine(f"sqlite:///{tmp_path / 'empty.sqlite'}")
    reader = LogReader(broken)
    mine, waiting = reader.want(device_id, -1, 8), reader.want(device_id, 0, 8)
    for want in (mine, waiting):  # the waiting learner's take raises the same: its read failed too
        with pytest.raises(DBAPIError):
            reader.take(want)
    assert reader.groups == 0
    reader.engine = engine  # the database answers again
    assert as_tuples(reader.take(reader.want(device_id, -1, 8))) == as_tuples(log_after(engine, device_id, -1, 8))
    broken.dispose()
