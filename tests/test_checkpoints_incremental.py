"""Incremental checkpoints: a delta holds the rows changed since its base, a restore applies a
chain (full + deltas) and the digest check catches a missed row; broken chains fall back,
pruning keeps chains; and kill -9 recovery stays bit-identical with deltas, on both databases."""

from __future__ import annotations

import time
import uuid
from datetime import timedelta

import numpy as np
import pytest
from sqlalchemy import create_engine, delete, select, text, update
from sqlalchemy.orm import sessionmaker

from app.database import utc_now
from app.devices.models import Device
from app.ingest.models import Reading
from app.learning import checkpoints
from app.learning.checkpoints import ChainPosition, CheckpointMeta
from app.learning.models import Checkpoint
from app.migrations import downgrade, upgrade
from conftest import reference_run, stream_frames
from engine.mpl import MPL_SENSORS, MPLSession
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile

LOW, HIGH = [s.low for s in MPL_SENSORS], [s.high for s in MPL_SENSORS]
CHECKPOINT_EVERY = 50


@pytest.fixture(scope="module")
def moving_stream():
    """Readings that cross from rest into movement (the first 5 min of a session are rest),
    so that the features change and deltas hold more than one state's rows."""
    stream = MPLSession(duration_s=340.0, seed=5).generate()
    return stream.times[1000:1280], stream.values[1000:1280]


def new_pipeline(lam: float = 0.0) -> HordePipeline:
    return HordePipeline(LOW, HIGH, EngineProfile(prototypes=500, lam=lam))


def learn_with_checkpoints(pipeline, times, values, full_every: int):
    """Learn, and at every CHECKPOINT_EVERY steps encode a checkpoint as the learner does
    (encode_next, mark_saved). Returns [(index, encoded, base position)]."""
    written, base = [], None
    for index, (t, reading) in enumerate(zip(times, values)):
        pipeline.learn(t, reading)
        if pipeline.steps and pipeline.steps % CHECKPOINT_EVERY == 0:
            encoded = checkpoints.encode_next(pipeline, base, full_every, index)
            kind = encoded.kind
            assert encoded.digest == pipeline.digest()
            pipeline.mark_saved()
            base = ChainPosition(len(written), 0 if kind == checkpoints.FULL else base.deltas_since_full + 1)
            written.append((index, encoded))
    return written


# ------------------------------------------------------------------ engine + encoding, no database
@pytest.mark.parametrize("lam", [0.0, 0.9])
def test_full_plus_deltas_restores_the_digest_and_then_the_same_model(moving_stream, lam):
    times, values = moving_stream
    uninterrupted = new_pipeline(lam)
    written = learn_with_checkpoints(uninterrupted, times, values, full_every=100)
    kinds = [encoded.kind for _index, encoded in written]
    assert kinds[0] == "full" and set(kinds[1:]) == {"delta"}, kinds
    assert all(encoded.rows < 500 for _index, encoded in written[1:])
    for cut in (1, len(written) - 1):  # from the first delta, and from the end of the chain
        index, target = written[cut]
        restored = new_pipeline(lam)
        learned_seq = checkpoints.restore_chain(restored, [e.blob for _i, e in written[:cut + 1]], target.digest)
        assert learned_seq == index and restored.digest() == target.digest
        for t, reading in zip(times[index + 1:], values[index + 1:]):
            restored.learn(t, reading)
        assert restored.digest() == uninterrupted.digest()
        np.testing.assert_array_equal(restored.predict(), uninterrupted.predict())


def test_with_lambda_traced_rows_are_in_the_delta_and_without_them_the_digest_fails(moving_stream):
    """With lambda > 0 a row whose trace was non-zero at the last checkpoint changes while
    inactive: the union of the active sets alone misses it, and the digest says so."""
    times, values = moving_stream
    pipeline = new_pipeline(lam=0.9)
    for t, reading in zip(times[:200], values[:200]):  # into the movement: features change
        pipeline.learn(t, reading)
    base = checkpoints.encode_full(pipeline, 199)
    pipeline.mark_saved()
    active_since = np.zeros(500, dtype=bool)
    active_since[pipeline.last_active] = True
    for t, reading in zip(times[200:220], values[200:220]):
        pipeline.learn(t, reading)
        active_since[pipeline.last_active] = True
    rows = pipeline.changed_rows()
    only_active = np.flatnonzero(active_since)
    assert set(only_active) < set(rows), "the checkpoint had traced rows that were not active since"
    good = checkpoints.encode_delta(pipeline, 219, rows)
    checkpoints.restore_chain(new_pipeline(0.9), [base.blob, good.blob], good.digest)
    missing = checkpoints.encode_delta(pipeline, 219, only_active)
    with pytest.raises(ValueError, match="digest mismatch"):
        checkpoints.restore_chain(new_pipeline(0.9), [base.blob, missing.blob], missing.digest)


def test_a_dropped_row_fails_the_digest_check(moving_stream):
    times, values = moving_stream
    pipeline = new_pipeline()
    written = learn_with_checkpoints(pipeline, times[:100], values[:100], full_every=100)
    for t, reading in zip(times[100:150], values[100:150]):
        pipeline.learn(t, reading)
    rows = pipeline.changed_rows()
    assert rows.size > 1
    dropped = checkpoints.encode_delta(pipeline, 149, rows[1:])
    blobs = [encoded.blob for _index, encoded in written] + [dropped.blob]
    with pytest.raises(ValueError, match="digest mismatch"):
        checkpoints.restore_chain(new_pipeline(), blobs, dropped.digest)


def test_a_step_size_scale_fold_makes_the_next_checkpoint_full(moving_stream):
    """A fold rewrites a GVF's column in every row: the pipeline then cannot name the changed rows."""
    times, values = moving_stream
    pipeline = new_pipeline()
    for t, reading in zip(times[:20], values[:20]):
        pipeline.learn(t, reading)
    pipeline.mark_saved()
    before = pipeline.horde.relative_step_sizes.copy()
    pipeline.horde.log_step_size_scale[3] = -25.0  # beyond the fold limit: the next step folds it
    pipeline.learn(times[20], values[20])
    assert pipeline.horde.log_step_size_scale[3] == 0.0
    assert np.count_nonzero((pipeline.horde.relative_step_sizes != before).any(axis=1)) == 500
    assert pipeline.changed_rows() is None
    assert checkpoints.choose_kind(pipeline, ChainPosition(1, 0), 10) == ("full", None)


def test_row_arrays_are_derived_from_the_state():
    tidbd = new_pipeline().horde.state_dict()
    assert checkpoints.row_array_keys(tidbd) == ["normalisers", "relative_step_sizes", "update_traces", "visited",
                                                 "weights"]
    assert "traces" in checkpoints.row_array_keys(new_pipeline(lam=0.5).horde.state_dict())
    td = HordePipeline(LOW, HIGH, EngineProfile(prototypes=500, learner="td")).horde.state_dict()
    assert checkpoints.row_array_keys(td) == ["visited", "weights"]
    # As many prototypes as sensors: per-GVF entries look like rows, so every checkpoint is full.
    square = HordePipeline(LOW, HIGH, EngineProfile(prototypes=108))
    assert checkpoints.row_array_keys(square.horde.state_dict()) is None
    square.learn(0.0, np.asarray(LOW) + 1e-3)
    square.mark_saved()
    assert checkpoints.choose_kind(square, ChainPosition(1, 0), 10)[0] == "full"


def test_choose_kind_policy(moving_stream):
    times, values = moving_stream
    pipeline = new_pipeline()
    assert checkpoints.choose_kind(pipeline, None, 10)[0] == "full"  # nothing saved yet
    for t, reading in zip(times[:10], values[:10]):
        pipeline.learn(t, reading)
    assert checkpoints.choose_kind(pipeline, ChainPosition(1, 0), 10)[0] == "full"  # never marked saved
    pipeline.mark_saved()
    pipeline.learn(times[10], values[10])
    assert checkpoints.choose_kind(pipeline, ChainPosition(1, 0), 10)[0] == "delta"
    assert checkpoints.choose_kind(pipeline, ChainPosition(1, 8), 10)[0] == "delta"
    assert checkpoints.choose_kind(pipeline, ChainPosition(1, 9), 10)[0] == "full"  # every K-th is full
    assert checkpoints.choose_kind(pipeline, ChainPosition(1, 0), 1)[0] == "full"  # K = 1: today's behaviour
    assert checkpoints.choose_kind(pipeline, None, 10)[0] == "full"  # no base (e.g. after a fallback)
    pipeline._rows_changed[:300] = True  # more than half the rows: a full one is about as big
    assert checkpoints.choose_kind(pipeline, ChainPosition(1, 0), 10)[0] == "full"


def test_chains_keep_set_and_oldest_restorable():
    metas = [CheckpointMeta(1, 10, "full", None), CheckpointMeta(2, 20, "delta", 1), CheckpointMeta(3, 30, "delta", 2),
             CheckpointMeta(5, 50, "delta", 4),  # base 4 is gone: broken
             CheckpointMeta(6, 60, "full", None), CheckpointMeta(7, 70, "delta", 6)]
    by_id = {meta.id: meta for meta in metas}
    assert checkpoints.chain_of(3, by_id) == [1, 2, 3]
    assert checkpoints.chain_of(5, by_id) is None
    assert [meta.id for meta, _chain in checkpoints.restorable_newest_first(metas)] == [7, 6, 3, 2, 1]
    assert checkpoints.checkpoints_to_keep(metas, 1) == {6, 7}
    assert checkpoints.checkpoints_to_keep(metas, 3) == {1, 2, 3, 6, 7}
    assert checkpoints.oldest_restorable_seq(metas) == 10
    assert checkpoints.oldest_restorable_seq([CheckpointMeta(5, 50, "delta", 4)]) is None
    # A base newer than its delta is no chain either.
    assert checkpoints.chain_of(2, {1: CheckpointMeta(1, 30, "full", None), 2: CheckpointMeta(2, 20, "delta", 1)}) \
        is None


# ------------------------------------------------------------------ on the databases
@pytest.fixture(scope="module")
def session_factory(database_url):
    upgrade(database_url)
    engine = create_engine(database_url)
    yield sessionmaker(engine, expire_on_commit=False)
    engine.dispose()


def new_device(session_factory) -> int:
    with session_factory() as session:
        device = Device(name=f"arm-{uuid.uuid4().hex[:8]}", sensor_spec_name="mpl-v3", sensors=[], engine_profile={},
                        ingest_token_sha256=uuid.uuid4().hex)
        session.add(device)
        session.commit()
        return device.id


def store_run(session_factory, device_id, pipeline, times, values, full_every: int, kept: int):
    """Learn and store checkpoints exactly as DeviceLearner._write_checkpoint does; returns
    {checkpoint id: digest}."""
    base, digests = None, {}
    for index, (t, reading) in enumerate(zip(times, values)):
        pipeline.learn(t, reading)
        if pipeline.steps and pipeline.steps % CHECKPOINT_EVERY == 0:
            encoded = checkpoints.encode_next(pipeline, base, full_every, index)
            kind = encoded.kind
            info = checkpoints.save_checkpoint(session_factory, device_id, index, pipeline.steps, encoded,
                                               base.checkpoint_id if kind == checkpoints.DELTA else None,
                                               {"step": pipeline.steps}, kept)
            pipeline.mark_saved()
            base = ChainPosition(info.id, 0 if kind == checkpoints.FULL else base.deltas_since_full + 1)
            digests[info.id] = encoded.digest
    return digests


def stored(session_factory, device_id) -> list[tuple]:
    with session_factory() as session:
        return [tuple(row) for row in session.execute(
            select(Checkpoint.id, Checkpoint.seq, Checkpoint.kind, Checkpoint.base_id)
            .where(Checkpoint.device_id == device_id).order_by(Checkpoint.seq))]


@pytest.mark.parametrize("lam", [0.0, 0.9])
def test_database_restore_of_a_chain_continues_as_an_uninterrupted_run(session_factory, moving_stream, lam):
    times, values = moving_stream
    device_id = new_device(session_factory)
    store_run(session_factory, device_id, new_pipeline(lam), times[:230], values[:230], full_every=4, kept=2)
    rows = stored(session_factory, device_id)
    # Checkpoints at steps (= indices) 50 F, 100 D, 150 D, 200 D: the 2 newest need all.
    assert [(seq, kind) for _id, seq, kind, _base in rows] == [(50, "full"), (100, "delta"), (150, "delta"),
                                                               (200, "delta")]
    assert [base for _id, _seq, _kind, base in rows[1:]] == [row[0] for row in rows[:-1]]
    restored = new_pipeline(lam)
    with session_factory() as session:
        result = checkpoints.restore_newest(session, restored, device_id)
        listing = checkpoints.list_checkpoints(session, device_id)
    assert (result.seq, result.learned_seq, result.newest, result.position.deltas_since_full) == (200, 200, True, 3)
    assert result.detector_state == {"step": 200}
    assert [(item.kind, item.base_id) for item in listing] == [("delta", rows[2][0]), ("delta", rows[1][0]),
                                                               ("delta", rows[0][0]), ("full", None)]
    assert all(item.size_bytes < listing[-1].size_bytes / 3 for item in listing[:-1])
    for t, reading in zip(times[201:], values[201:]):
        restored.learn(t, reading)
    uninterrupted = new_pipeline(lam)
    for t, reading in zip(times, values):
        uninterrupted.learn(t, reading)
    assert restored.digest() == uninterrupted.digest()


def test_pruning_keeps_every_checkpoint_a_kept_delta_needs(session_factory, moving_stream):
    times, values = moving_stream
    device_id = new_device(session_factory)
    store_run(session_factory, device_id, new_pipeline(), times, values, full_every=4, kept=2)
    # Checkpoints at 50 F, 100 D, 150 D, 200 D, 250 F: the two newest are 200 (a delta on
    # 150 on 100 on 50) and 250: the whole first chain stays.
    rows = stored(session_factory, device_id)
    assert [(seq, kind) for _id, seq, kind, _base in rows] == [
        (50, "full"), (100, "delta"), (150, "delta"), (200, "delta"), (250, "full")]
    ids = {row[0] for row in rows}
    assert all(base in ids for _id, _seq, kind, base in rows if kind == "delta")
    # Readings are pruned only up to the oldest restorable checkpoint (the full one at 50).
    with session_factory() as session:
        old = utc_now() - timedelta(days=30)
        session.add_all([Reading(device_id=device_id, seq=seq, t=float(seq), values=b"", received_at=old)
                         for seq in range(0, 260)])
        session.commit()
    checkpoints.prune_readings(session_factory, device_id, retention_seconds=1.0)
    with session_factory() as session:
        first = session.scalar(select(Reading.seq).where(Reading.device_id == device_id).order_by(Reading.seq))
    assert first == 51
    # With one kept, the chain behind the newest full checkpoint goes.
    other = new_device(session_factory)
    store_run(session_factory, other, new_pipeline(), times, values, full_every=4, kept=1)
    assert [(seq, kind) for _id, seq, kind, _base in stored(session_factory, other)] == [(250, "full")]


def test_a_broken_chain_falls_back_to_the_newest_restorable_state(session_factory, moving_stream):
    times, values = moving_stream
    device_id = new_device(session_factory)
    pipeline = new_pipeline()
    digests = store_run(session_factory, device_id, pipeline, times[:260], values[:260], full_every=3, kept=10)
    rows = stored(session_factory, device_id)
    assert [(seq, kind) for _id, seq, kind, _base in rows] == [
        (50, "full"), (100, "delta"), (150, "delta"), (200, "full"), (250, "delta")]
    by_seq = {seq: checkpoint_id for checkpoint_id, seq, _kind, _base in rows}
    with session_factory() as session:
        # The newest chain loses its full checkpoint; the one before gets a corrupt last delta.
        session.execute(delete(Checkpoint).where(Checkpoint.id == by_seq[200]))
        session.execute(update(Checkpoint).where(Checkpoint.id == by_seq[150]).values(state_sha256="0" * 64))
        session.commit()
        restored_pipeline = new_pipeline()
        result = checkpoints.restore_newest(session, restored_pipeline, device_id)
    assert (result.seq, result.newest) == (100, False)
    assert restored_pipeline.digest() == digests[by_seq[100]]
    # The broken delta covers nothing: readings stay from the oldest restorable state on.
    with session_factory() as session:
        metas = checkpoints._metas(session, device_id)
    assert checkpoints.oldest_restorable_seq(metas) == 50
    # A delta on a base that is gone is refused, and stores nothing.
    encoded = checkpoints.encode_delta(pipeline, 259, pipeline.changed_rows())
    with pytest.raises(checkpoints.BrokenChain):
        checkpoints.save_checkpoint(session_factory, device_id, 259, pipeline.steps, encoded, by_seq[200], {}, 10)
    assert len(stored(session_factory, device_id)) == 4
    # Nothing restores at all (every digest wrong): refused, since the log may be pruned.
    with session_factory() as session:
        session.execute(update(Checkpoint).where(Checkpoint.device_id == device_id).values(state_sha256="0" * 64))
        session.commit()
        with pytest.raises(checkpoints.NoRestorableCheckpoint):
            checkpoints.restore_newest(session, new_pipeline(), device_id)


def test_0005_keeps_full_checkpoints_and_drops_deltas_going_down(database_url):
    downgrade(database_url, "base")
    upgrade(database_url, "0004")
    engine = create_engine(database_url)
    try:
        with engine.begin() as connection:
            connection.execute(text(
                "INSERT INTO devices (id, name, sensor_spec_name, sensors, engine_profile, ingest_token_sha256, "
                "created_at) VALUES (1, 'arm', 'custom', '[]', '{}', 'x', CURRENT_TIMESTAMP)"))
            connection.execute(text(
                "INSERT INTO checkpoints (id, device_id, seq, steps, state, state_sha256, created_at) "
                "VALUES (1, 1, 10, 10, :state, 'a', CURRENT_TIMESTAMP)"), {"state": b"old"})
        upgrade(database_url)
        with engine.begin() as connection:
            assert tuple(connection.execute(text("SELECT kind, base_id FROM checkpoints")).one()) == ("full", None)
            connection.execute(text(
                "INSERT INTO checkpoints (id, device_id, seq, steps, state, state_sha256, created_at, kind, base_id) "
                "VALUES (2, 1, 20, 20, :state, 'b', CURRENT_TIMESTAMP, 'delta', 1)"), {"state": b"new"})
        with pytest.raises(Exception):  # a delta must name its base
            with engine.begin() as connection:
                connection.execute(text(
                    "INSERT INTO checkpoints (id, device_id, seq, steps, state, state_sha256, created_at, kind) "
                    "VALUES (3, 1, 30, 30, :state, 'c', CURRENT_TIMESTAMP, 'delta')"), {"state": b"x"})
        downgrade(database_url, "0004")
        with engine.connect() as connection:
            assert connection.execute(text("SELECT id FROM checkpoints")).scalars().all() == [1]
    finally:
        engine.dispose()
    downgrade(database_url, "base")
    upgrade(database_url)


# ------------------------------------------------------------------ the real server, kill -9
def stored_checkpoints(database_url: str, device_id: int) -> list[tuple]:
    """(id, seq, kind, base_id) of the device's checkpoints, oldest first."""
    engine = create_engine(database_url)
    try:
        with engine.connect() as connection:
            return [tuple(row) for row in connection.execute(
                select(Checkpoint.id, Checkpoint.seq, Checkpoint.kind, Checkpoint.base_id)
                .where(Checkpoint.device_id == device_id).order_by(Checkpoint.id))]
    finally:
        engine.dispose()


def wait_for_checkpoints(server, device_id: int, ready, timeout: float = 30.0) -> list[tuple]:
    deadline = time.monotonic() + timeout
    while True:
        rows = stored_checkpoints(server.database_url, device_id)
        if rows and ready(rows):
            return rows
        assert time.monotonic() < deadline, f"checkpoints not written: {rows}"
        time.sleep(0.05)


def test_kill_9_recovers_bit_identically_from_a_delta_chain(server, mpl_session):
    """The server of tests/test_crash_recovery.py (same settings: the default
    checkpoint_full_every) writes deltas; a kill -9 whose newest checkpoint is a delta
    restarts from its chain and ends bit-identical to an uninterrupted run."""
    device, token = server.create_device()
    frames = mpl_session.frames(0, 560)
    stream_frames(server, device["id"], token, frames[:430])
    server.wait_learned(device["id"], 429)
    # A checkpoint is written just after the chunk it covers (>= 100 steps after the last
    # one): with 429 steps learned the newest covers seq 330 or later.
    before = wait_for_checkpoints(server, device["id"], lambda rows: rows[-1][1] >= 330)
    # About every 100 steps (the tests' cadence): a full one, then deltas, each on the one before.
    kinds = [kind for _id, _seq, kind, _base in before]
    assert kinds[0] == "full" and len(kinds) >= 3 and set(kinds[1:]) == {"delta"}, before
    assert all(base == previous[0] for previous, (_id, _seq, _kind, base) in zip(before, before[1:]))
    with server.http() as http:
        listing = http.get(f"/api/devices/{device['id']}/checkpoints").json()
    assert [item["kind"] for item in listing] == kinds[::-1]
    assert all(item["size_bytes"] < listing[-1]["size_bytes"] / 5 for item in listing[:-1])
    server.kill()
    server.start()
    assert server.wait_learned(device["id"], 429)["state_sha256"] == reference_run(device, frames[:430]).digest()
    stream_frames(server, device["id"], token, frames[430:])
    model = server.wait_learned(device["id"], frames[-1].seq)
    assert model["state_sha256"] == reference_run(device, frames).digest()
    # The restarted learner continued the chain it restored (the newest).
    after = [row for row in stored_checkpoints(server.database_url, device["id"]) if row[0] > before[-1][0]]
    assert after and after[0][2:] == ("delta", before[-1][0]), after


def test_restart_past_a_broken_chain_replays_and_starts_a_new_chain(server, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, 480)
    # Checkpoints come at most 100 + 63 steps apart (a 64-reading chunk): by 359 a delta is due.
    stream_frames(server, device["id"], token, frames[:360])
    server.wait_learned(device["id"], 359)
    before = wait_for_checkpoints(server, device["id"], lambda rows: rows[-1][2] == "delta")
    server.kill()
    engine = create_engine(server.database_url)
    try:
        with engine.begin() as connection:  # the newest delta no longer gives its stored digest
            connection.execute(update(Checkpoint).where(Checkpoint.id == before[-1][0]).values(state_sha256="0" * 64))
    finally:
        engine.dispose()
    server.start()
    stream_frames(server, device["id"], token, frames[360:])
    model = server.wait_learned(device["id"], frames[-1].seq)
    assert model["state_sha256"] == reference_run(device, frames).digest()
    # The learner's next checkpoint comes after the chunk that made it due, so after the model shows
    # the readings learned (a loaded machine once looked before it was written).
    rows = wait_for_checkpoints(server, device["id"], lambda rows: rows[-1][0] > before[-1][0])
    after = [row for row in rows if row[0] > before[-1][0]]
    assert after[0][2] == "full", after  # after a fallback the next checkpoint starts a chain
