"""Missing values and time gaps (issue 12), from a frame to learning: the pipeline's policy
(engine.pipeline, invariants 5 and 6), its saved state and digest, the ingest protocol's
``null`` / NaN, and a real server on both databases (stored bytes, REST nulls, the model
API's counts, kill -9 with missing values and a gap in the stream)."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from sqlalchemy import create_engine, select
from websockets.asyncio.client import connect

from app.ingest.client import Frame, IngestClient
from app.ingest.models import Reading
from app.ingest.protocol import MISSING, ErrorCode, FrameError, encode_binary, encode_one_binary, parse_message
from app.learning import checkpoints
from app.learning.models import Checkpoint
from conftest import run, stream_frames
from engine.mpl import MPL_SENSORS, SENSOR_NAMES, MPLSession
from engine.pipeline import STREAM_KEYS, HordePipeline, state_digest
from engine.profile import EngineProfile
from tests.test_pipeline import assert_same_reading  # the one comparison of two LearnedReadings

LOW = np.array([spec.low for spec in MPL_SENSORS])
HIGH = np.array([spec.high for spec in MPL_SENSORS])
MISSING_BITS = np.array([MISSING]).view("<u8")[0]
#: The server's default HORDEWATCH_MAX_GAP_SECONDS.
SERVER_MAX_GAP_S = 60.0


def pipeline_of(profile: EngineProfile, max_gap_s: float | None = None) -> HordePipeline:
    return HordePipeline(LOW, HIGH, profile, SENSOR_NAMES, snapshot_every=50, max_gap_s=max_gap_s)


def horde_digest(pipeline: HordePipeline) -> str:
    """The digest without the stream state: the Horde and the last features only."""
    return state_digest(pipeline.horde.state_dict(), pipeline.last_active)


def with_missing_and_gaps(times: np.ndarray, values: np.ndarray, seed: int = 3):
    """The stream with missing values of every kind and two gaps."""
    rng = np.random.default_rng(seed)
    values, times = values.copy(), times.copy()
    values[rng.random(values.shape) < 0.05] = np.nan          # scattered
    values[30:90, 5] = np.nan                                  # one sensor silent for a while
    values[:4, 7] = np.nan                                     # a sensor missing from the start: its middle
    for row in (0, 40, 41, 63, 64, 140, 141, len(values) - 1):  # whole readings missing, at batch edges too
        values[row] = np.nan
    times[64:] += 500.0   # a gap after an all-missing reading (64 is missing: 65 starts the episode)
    times[150:] += 90.0   # a gap at a batch's first reading
    return times, values


@pytest.fixture(scope="module")
def stream():
    session = MPLSession(duration_s=60.0, seed=4).generate()
    return with_missing_and_gaps(session.times, session.values)


# ---------------------------------------------------------------------------- the pipeline
@pytest.mark.parametrize("profile", [
    EngineProfile(prototypes=600),
    EngineProfile(prototypes=600, learner="td", lam=0.5),
    EngineProfile(prototypes=600, lam=0.9, seed=2),
], ids=["tidbd", "td-lambda", "tidbd-lambda"])
def test_learn_batch_equals_learn_with_missing_values_and_gaps(stream, profile):
    times, values = stream
    one = pipeline_of(profile, max_gap_s=10.0)
    singles = [one.learn(t, row) for t, row in zip(times, values)]
    batched = pipeline_of(profile, max_gap_s=10.0)
    readings = []
    for start, stop in ((0, 1), (1, 41), (41, 64), (64, 65), (65, 150), (150, 151), (151, len(times))):
        readings += batched.learn_batch(times[start:stop], values[start:stop])
    assert len(readings) == len(singles) == len(times)
    for a, b in zip(singles, readings):
        assert_same_reading(a, b)
    skipped = int(np.isnan(values).all(axis=1).sum())
    assert one.skipped_readings == batched.skipped_readings == skipped == 8
    assert one.gaps == batched.gaps == 2
    assert [r.t for r in singles if r.after_gap] == [times[65], times[150]]
    assert one.steps == batched.steps == len(times) - skipped - 1 - 2  # no step at S_0 of each episode
    assert one.missing_by_sensor() == batched.missing_by_sensor()
    assert list(one.missing_by_sensor().values()) == np.isnan(values).sum(axis=0).tolist()
    assert batched.digest() == one.digest() != horde_digest(one)
    assert np.array_equal(batched.predict(), one.predict())


@pytest.mark.parametrize("profile", [
    EngineProfile(prototypes=600, learner="td", lam=0.5),
    EngineProfile(prototypes=600, lam=0.9),
    EngineProfile(prototypes=600),
], ids=["td-lambda", "tidbd-lambda", "tidbd"])
def test_a_gap_learns_no_transition_the_two_sides_are_separate_episodes(profile):
    session = MPLSession(duration_s=40.0, seed=9).generate()
    times, values = session.times.copy(), session.values.copy()
    cut = 80
    times[cut:] += 3600.0
    values[cut, 3] = np.nan  # missing at the episode's first reading: the middle, not what was held before
    gapped = pipeline_of(profile, max_gap_s=5.0)
    learned = gapped.learn_batch(times, values)
    assert gapped.gaps == 1 and learned[cut].after_gap and learned[cut].td_errors is None
    assert gapped.steps == len(times) - 2

    # The same as two separate episodes: the first side learned, then its Horde continued with
    # no last features and no traces, and a hold that holds nothing yet.
    first = pipeline_of(profile)
    first.learn_batch(times[:cut], values[:cut])
    state = first.state_dict()
    if "traces" in state["horde"]:
        assert state["horde"]["traces"].any()
        state["horde"]["traces"] = np.zeros_like(state["horde"]["traces"])
    state["last_active"], state["stream"] = None, None
    second = HordePipeline.from_state_dict(state)
    second.learn_batch(times[cut:], values[cut:])
    assert horde_digest(second) == horde_digest(gapped)
    assert second.hold.missing_counts[3] == 1 and np.array_equal(second.hold.held, gapped.hold.held)

    # Without the gap limit the 3600 s step is learned as one transition: another model.
    continued = pipeline_of(profile)
    continued.learn_batch(times, values)
    assert continued.gaps == 0 and continued.steps == len(times) - 1
    assert horde_digest(continued) != horde_digest(gapped)


def test_a_missing_value_is_the_last_reported_one_never_zero():
    session = MPLSession(duration_s=5.0, seed=2).generate()
    values = session.values[:5].copy()  # missing at the last two: held until the end
    profile = EngineProfile(prototypes=500)
    sensor = 10
    missing = values.copy()
    missing[3:5, sensor] = np.nan
    held = values.copy()
    held[3:5, sensor] = values[2, sensor]
    zeroed = values.copy()
    zeroed[3:5, sensor] = 0.0
    pipelines = {}
    for name, rows in (("missing", missing), ("held", held), ("zeroed", zeroed)):
        pipelines[name] = pipeline_of(profile)
        for t, row in zip(session.times, rows):
            pipelines[name].learn(t, row)
    assert pipelines["missing"].hold.held[sensor] == values[2, sensor] != 0.0
    assert horde_digest(pipelines["missing"]) == horde_digest(pipelines["held"])
    assert horde_digest(pipelines["missing"]) != horde_digest(pipelines["zeroed"])
    assert pipelines["missing"].missing_by_sensor()[SENSOR_NAMES[sensor]] == 2
    # Before a sensor's first report: the middle of its declared range.
    fresh = pipeline_of(profile)
    first = values[0].copy()
    first[sensor] = np.nan
    fresh.learn(0.0, first)
    assert fresh.hold.held[sensor] == (LOW[sensor] + HIGH[sensor]) / 2


def test_an_all_missing_reading_is_skipped_and_counted():
    session = MPLSession(duration_s=5.0, seed=2).generate()
    profile = EngineProfile(prototypes=500)
    times, values = session.times[:5], session.values[:5]
    skipping = pipeline_of(profile, max_gap_s=1.0)
    learned = [skipping.learn(t, row) for t, row in zip(times[:2], values[:2])]
    empty = skipping.learn(times[2], np.full(len(LOW), np.nan))
    assert empty.skipped and empty.td_errors is None and not empty.took_step
    assert np.array_equal(empty.predictions, learned[-1].predictions)
    for t, row in zip(times[3:], values[3:]):
        skipping.learn(t, row)
    reference = pipeline_of(profile, max_gap_s=1.0)
    reference.learn_batch(np.delete(times, 2), np.delete(values, 2, axis=0))
    assert skipping.steps == reference.steps == 3 and skipping.skipped_readings == 1
    assert horde_digest(skipping) == horde_digest(reference)
    assert set(skipping.missing_by_sensor().values()) == {1}


def test_the_digest_is_unchanged_without_missing_values_or_gaps_and_the_state_round_trips(stream):
    session = MPLSession(duration_s=20.0, seed=5).generate()
    clean = pipeline_of(EngineProfile(prototypes=500), max_gap_s=10.0)
    clean.learn_batch(session.times, session.values)
    assert clean.digest() == horde_digest(clean)  # the digests stored before issue 12 stay valid
    times, values = stream
    dirty = pipeline_of(EngineProfile(prototypes=500), max_gap_s=10.0)
    dirty.learn_batch(times[:100], values[:100])
    assert dirty.digest() != horde_digest(dirty)
    restored = HordePipeline.from_state_dict(dirty.state_dict())
    assert restored.digest() == dirty.digest() and restored.max_gap_s == 10.0
    for pipeline in (dirty, restored):
        pipeline.learn_batch(times[100:], values[100:])
    assert restored.digest() == dirty.digest()
    assert (restored.gaps, restored.skipped_readings) == (dirty.gaps, dirty.skipped_readings) == (2, 8)


def test_checkpoints_hold_the_stream_state_full_and_delta_and_old_ones_restore(stream):
    times, values = stream
    profile = EngineProfile(prototypes=500, lam=0.5)
    pipeline = pipeline_of(profile, max_gap_s=10.0)
    pipeline.learn_batch(times[:70], values[:70])
    full = checkpoints.encode_full(pipeline, 69)
    pipeline.mark_saved()
    pipeline.learn_batch(times[70:160], values[70:160])
    rows = pipeline.changed_rows()  # None after a step-size fold: every row
    delta = checkpoints.encode_delta(pipeline, 159, np.arange(pipeline.horde.n_features) if rows is None else rows)
    target = pipeline_of(profile, max_gap_s=10.0)
    assert checkpoints.restore_chain(target, [full.blob, delta.blob], delta.digest) == 159
    assert target.digest() == pipeline.digest() == delta.digest
    assert (target.gaps, target.previous_t, target.skipped_readings) == (2, float(times[159]), 7)
    # A checkpoint written before the stream state existed: restores, a new stream state.
    clean = pipeline_of(profile, max_gap_s=10.0)
    short = MPLSession(duration_s=10.0, seed=1).generate()
    clean.learn_batch(short.times[:20], short.values[:20])
    old = checkpoints.decode_checkpoint(checkpoints.encode_full(clean, 19).blob)
    for key in STREAM_KEYS:
        old.pop(key)
    again = pipeline_of(profile, max_gap_s=10.0)
    assert checkpoints.load_into(again, old, state_digest(clean.horde.state_dict(), clean.last_active)) == 19
    assert again.previous_t is None and again.gaps == 0


# ---------------------------------------------------------------------------- the protocol
def test_protocol_null_and_binary_nan_are_missing_other_non_finite_values_refused():
    names = ["a", "b", "c"]
    frames = parse_message('{"frames": [{"seq": 0, "t": 1, "values": [null, 2, 3]},'
                           ' {"seq": 1, "t": 2, "values": [null, null, null]}]}', names, 10_000, 10)
    assert np.isnan(frames.values[0, 0]) and np.isnan(frames.values[1]).all()
    assert frames.values[0, 1:].tolist() == [2.0, 3.0]
    odd_nan = np.array([0xFFF4000000000123], dtype="<u8").view("<f8")[0]
    binary = parse_message(encode_binary([0], [1.0], [[odd_nan, 2.0, np.nan]]), names, 10_000, 10)
    assert binary.values.view("<u8")[0].tolist() == [MISSING_BITS, np.array([2.0]).view("<u8")[0], MISSING_BITS]
    assert frames.values.view("<u8")[0, 0] == MISSING_BITS
    refused = {
        '{"seq": 0, "t": 1, "values": [NaN, 2, 3]}': "null",
        '{"seq": 0, "t": 1, "values": [Infinity, 2, 3]}': "not finite",
        '{"seq": 0, "t": 1, "values": [1, -Infinity, 3]}': "not finite",
        '{"seq": 0, "t": 1, "values": [1, 2, 1e400]}': "not finite",
        encode_binary([0], [1.0], [[np.inf, 2.0, 3.0]]): "not finite",
        encode_binary([0], [1.0], [[1.0, -np.inf, 3.0]]): "not finite",
    }
    for message, said in refused.items():
        with pytest.raises(FrameError) as error:
            parse_message(message, names, 10_000, 10)
        assert error.value.code == ErrorCode.NON_FINITE_VALUE and said in error.value.detail
    for message in ('{"seq": 0, "t": null, "values": [1, 2, 3]}', '{"seq": 0, "t": NaN, "values": [1, 2, 3]}'):
        with pytest.raises(FrameError):
            parse_message(message, names, 10_000, 10)
    assert Frame(0, 1.0, [float("nan"), 2.0]).as_json()["values"] == [None, 2.0]


def test_a_one_record_binary_message_parses_as_the_same_record_in_a_longer_message():
    """The one-record path (struct, no structured array) gives the general path's frames bit for
    bit, and refuses what it refuses with the same error."""
    names = ["a", "b", "c", "d"]
    rng = np.random.default_rng(3)
    odd_nan = np.array([0xFFF4000000000123], dtype="<u8").view("<f8")[0]
    specials = [np.nan, odd_nan, -0.0, 0.0, 5e-324, 1e308, -1e308, np.inf, -np.inf]
    outcomes = set()
    for case in range(300):
        values = rng.normal(size=4)
        values[rng.random(4) < 0.4] = rng.choice(specials)
        seq, t = int(rng.choice([-3, -1, 0, 7, 10**12])), float(rng.choice([0.0, 1.5, 1e10, 2e10, -1.0, rng.random()]))
        one, two = encode_binary([seq], [t], [values]), encode_binary([seq, seq + 1], [t, t], [values, values])
        # the client's one-record encoder: the same bytes (NaN payloads too), from an array or a list
        assert encode_one_binary(seq, t, values) == one == encode_one_binary(seq, t, values.tolist()), case
        results = []
        for message in (one, two):
            try:
                frames = parse_message(message, names, 10_000, 10)
                results.append(("ok", frames.seqs[:1].tolist(), frames.times[:1].view("<u8").tolist(),
                                frames.values[:1].view("<u8").tolist(), frames.values.flags.writeable))
            except FrameError as error:
                results.append(("refused", error.code, error.seq, error.detail))
        assert results[0] == results[1], (case, seq, t, values)
        outcomes.add(results[0][0] if results[0][0] == "ok" else results[0][1])
    assert {"ok", ErrorCode.NON_FINITE_VALUE, ErrorCode.INVALID_FRAME, ErrorCode.T_OUT_OF_RANGE} <= outcomes


# ---------------------------------------------------------------------------- a real server
def reference(device: dict, frames: list[Frame], max_gap_s: float | None = SERVER_MAX_GAP_S) -> HordePipeline:
    """The uninterrupted run, with the server's gap limit (conftest's reference_run has none)."""
    sensors = device["sensors"]
    pipeline = HordePipeline([s["low"] for s in sensors], [s["high"] for s in sensors],
                             EngineProfile.from_dict(device["engine_profile"]), [s["name"] for s in sensors],
                             max_gap_s=max_gap_s)
    for frame in frames:
        pipeline.learn(frame.t, np.asarray(frame.values, dtype=np.float64))
    return pipeline


def gappy_frames(n: int, seed: int = 11, gap_at: int | None = None) -> list[Frame]:
    session = MPLSession(duration_s=0.265 * n + 5, seed=seed).generate()
    times, values = session.times[:n].copy(), session.values[:n].copy()
    rng = np.random.default_rng(seed)
    values[rng.random(values.shape) < 0.03] = np.nan
    values[20:40, 2] = np.nan
    values[[7, 8, n - 3]] = np.nan  # all missing
    if gap_at is not None:
        times[gap_at:] += 5 * 3600.0  # 5 hours without readings
    return [Frame(i, float(t), row.tolist()) for i, (t, row) in enumerate(zip(times, values))]


def stored_values(database_url: str, device_id: int) -> dict[int, bytes]:
    engine = create_engine(database_url)
    try:
        with engine.connect() as connection:
            return dict(connection.execute(select(Reading.seq, Reading.values)
                                           .where(Reading.device_id == device_id)).all())
    finally:
        engine.dispose()


def expected_bytes(frame: Frame) -> bytes:
    values = np.asarray(frame.values, dtype="<f8")
    values[np.isnan(values)] = MISSING
    return values.tobytes()


def test_frames_with_nulls_and_nan_are_stored_learned_counted_and_read_back_as_null(server):
    device, token = server.create_device()
    frames = gappy_frames(120, gap_at=90)
    stream_frames(server, device["id"], token, frames[:60])  # JSON: null

    async def binary():  # binary: NaN (a non-standard NaN too)
        client = IngestClient(server.ws_url(device["id"]), token, binary=True)
        await client.connect()
        odd = frames[60].values.copy()
        odd[0] = float(np.array([0x7FF0000000000ABC], dtype="<u8").view("<f8")[0])
        await client.send([Frame(60, frames[60].t, odd)])
        await client.send(frames[61:])
        await client.wait_acked(frames[-1].seq, timeout=60)
        await client.close()

    frames[60].values[0] = math.nan
    run(binary())
    model = server.wait_learned(device["id"], frames[-1].seq)
    expected = reference(device, frames)
    counts = np.isnan(np.array([frame.values for frame in frames])).sum(axis=0)
    assert model["missing_by_sensor"] == {sensor["name"]: int(count) for sensor, count in zip(device["sensors"], counts)}
    assert model["skipped_readings"] == 3 and model["gaps"] == 1 and model["max_gap_seconds"] == SERVER_MAX_GAP_S
    assert model["steps"] == expected.steps == len(frames) - 3 - 2
    assert model["state_sha256"] == expected.digest()
    assert stored_values(server.database_url, device["id"]) == {frame.seq: expected_bytes(frame) for frame in frames}
    with server.http() as http:
        readings = http.get(f"/api/devices/{device['id']}/readings", params={"limit": 1000})
        assert readings.status_code == 200, readings.text
        for frame, row in zip(frames, readings.json()["values"]):
            assert row == [None if math.isnan(value) else value for value in frame.values]
        predictions = http.get(f"/api/devices/{device['id']}/predictions", params={"limit": 1000})
        assert predictions.status_code == 200, predictions.text
        page = predictions.json()
    by_seq = {frame.seq: frame for frame in frames}
    assert 7 not in page["seq"] and 8 not in page["seq"]  # a skipped reading has no prediction
    for series, index in ((page["sensors"][2], 2), (page["sensors"][0], 0)):
        assert series["reading"] == [None if math.isnan(by_seq[seq].values[index]) else by_seq[seq].values[index]
                                     for seq in page["seq"]]
        assert None in series["reading"] and None not in series["prediction"]


def test_a_resend_in_the_other_form_is_the_same_reading_and_refusals_name_null(server):
    device, token = server.create_device()
    frames = gappy_frames(12)
    stream_frames(server, device["id"], token, frames)

    async def scenario():
        async with connect(server.ws_url(device["id"]), additional_headers={"Authorization": f"Bearer {token}"},
                           max_size=None) as socket:
            json.loads(await socket.recv())
            answers = []
            missing = frames[7]  # all missing, stored from JSON nulls: resent as binary NaN
            await socket.send(encode_binary([missing.seq], [missing.t], [missing.values]))
            answers.append(json.loads(await socket.recv()))
            bad = frames[-1].values.copy()
            bad[1] = math.nan
            await socket.send(json.dumps({"seq": 12, "t": frames[-1].t + 1, "values": bad}))  # a NaN literal
            answers.append(json.loads(await socket.recv()))
            bad[1] = math.inf
            await socket.send(encode_binary([12], [frames[-1].t + 1], [bad]))
            answers.append(json.loads(await socket.recv()))
            return answers

    resent, literal, infinite = run(scenario())
    assert resent == {"type": "ack", "seq": 7, "new": 0}
    assert literal["code"] == infinite["code"] == "non_finite_value"
    assert "null" in literal["detail"] and "NaN" in literal["detail"] and "inf" in infinite["detail"]
    model = server.wait_learned(device["id"], frames[-1].seq)
    assert model["last_stored_seq"] == frames[-1].seq and model["state_sha256"] == reference(device, frames).digest()


def test_all_null_readings_only_are_accepted_counted_and_nothing_learned(server):
    device, token = server.create_device()
    n = len(device["sensors"])
    frames = [Frame(seq, 0.5 * seq, [math.nan] * n) for seq in range(5)]
    stream_frames(server, device["id"], token, frames)
    model = server.wait_learned(device["id"], 4)
    assert (model["steps"], model["skipped_readings"], model["gaps"]) == (0, 5, 0)
    assert set(model["missing_by_sensor"].values()) == {5}


def newest_checkpoint(database_url: str, device_id: int):
    engine = create_engine(database_url)
    try:
        with engine.connect() as connection:
            return connection.execute(select(Checkpoint.seq, Checkpoint.state_sha256)
                                      .where(Checkpoint.device_id == device_id)
                                      .order_by(Checkpoint.seq.desc()).limit(1)).first()
    finally:
        engine.dispose()


def test_kill_9_with_missing_values_and_a_gap_ends_bit_identical(server):
    device, token = server.create_device()
    frames = gappy_frames(420, seed=13, gap_at=150)
    stream_frames(server, device["id"], token, frames[:300])
    server.wait_learned(device["id"], 299)
    # SMALL_ENGINE checkpoints every 100 steps: wait for one after the gap and the missing values.
    deadline = time.monotonic() + 180  # a wait, generous on a loaded machine
    while (checkpoint := newest_checkpoint(server.database_url, device["id"])) is None or checkpoint.seq < 150:
        assert time.monotonic() < deadline, "no checkpoint after the gap"
        time.sleep(0.05)
    server.kill()
    server.start()
    stream_frames(server, device["id"], token, frames[300:])
    model = server.wait_learned(device["id"], frames[-1].seq)
    expected = reference(device, frames)
    assert model["state_sha256"] == expected.digest() != horde_digest(expected)
    assert (model["gaps"], model["skipped_readings"]) == (1, 3)
    assert model["missing_by_sensor"] == expected.missing_by_sensor()


def test_a_slow_device_gets_a_gap_limit_from_its_own_measured_period():
    # A device reporting every 120 s, above the 60 s floor: its first intervals are gaps,
    # then its measured period (median of its intervals) raises the limit to 1,200 s and it
    # learns transitions; a real 5-hour gap still starts an episode.
    low, high = [0.0, 0.0], [1.0, 1.0]
    rng = np.random.default_rng(2)
    times = np.concatenate([np.arange(20) * 120.0, 20 * 120.0 + 5 * 3600 + np.arange(5) * 120.0])
    values = rng.random((times.size, 2))
    one = HordePipeline(low, high, EngineProfile(prototypes=200), max_gap_s=60.0)
    learned = [one.learn(t, v) for t, v in zip(times, values)]
    gaps = [r.after_gap for r in learned]
    assert gaps[1:9] == [True] * 8 and not any(gaps[9:20]) and gaps[20] and not any(gaps[21:])
    assert one.sample_period_s == 120.0 and one.gap_limit() == 1200.0 and one.gaps == 9
    assert one.steps == 11 + 4  # transitions learned after the period was known, on both sides of the gap
    batch = HordePipeline(low, high, EngineProfile(prototypes=200), max_gap_s=60.0)
    batch.learn_batch(times[:7], values[:7])
    batch.learn_batch(times[7:], values[7:])
    assert batch.digest() == one.digest() and batch.gaps == one.gaps
    restored = HordePipeline.from_state_dict(one.state_dict())
    assert restored.gap_limit() == 1200.0 and restored.digest() == one.digest()
