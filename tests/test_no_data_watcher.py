"""The no-data watcher's one query for the fleet (``last_readings``) against the per-device
lookup it replaced, on SQLite and Postgres: every device's newest reading by seq, none for a
device that never streamed."""

from __future__ import annotations

import uuid
from datetime import datetime, timedelta, timezone

import pytest
from sqlalchemy import insert

from app.alerts.watcher import check_no_data, last_readings
from app.database import make_session_factory
from app.devices.models import Device
from app.ingest.models import Reading
from bench.no_data import one_query_per_device

T0 = datetime(2026, 3, 1, 12, 0, tzinfo=timezone.utc)


@pytest.fixture(scope="module")
def db(migrated_engine):
    return make_session_factory(migrated_engine)


def new_devices(db, n: int) -> list[int]:
    with db() as session:
        devices = [Device(name=f"arm-{uuid.uuid4().hex[:8]}", sensor_spec_name="custom", sensors=[],
                          engine_profile={}, ingest_token_sha256=uuid.uuid4().hex) for _ in range(n)]
        session.add_all(devices)
        session.commit()
        return [device.id for device in devices]


def test_the_fleet_query_finds_each_devices_newest_reading_by_seq(db):
    device_ids = new_devices(db, 6)
    # seqs out of insertion order and with gaps, t not monotone in seq across devices, received_at
    # not in seq order (a resend stored late): the newest is the highest seq, whatever else.
    rows = []
    for k, device_id in enumerate(device_ids[:-1]):  # the last device never streams
        for seq in sorted({0, 3, 7 + k, 2, 40 * k + 1}, reverse=k % 2 == 0):
            rows.append({"device_id": device_id, "seq": seq, "t": 0.5 * seq + k, "values": b"",
                         "received_at": T0 + timedelta(seconds=1000 - seq if k == 2 else seq)})
    with db() as session:
        session.execute(insert(Reading.__table__), rows)
        session.commit()
    with db() as session:
        found = [row for row in last_readings(session) if row[0] in device_ids]
        assert found == one_query_per_device(session, device_ids)
    tops = {device_id: max(r["seq"] for r in rows if r["device_id"] == device_id) for device_id in device_ids[:-1]}
    assert [(device_id, t) for device_id, t, _ in found] == [(d, 0.5 * tops[d] + k) for k, d in enumerate(device_ids[:-1])]
    assert device_ids[-1] not in {row[0] for row in found}


def test_no_data_fires_for_exactly_the_silent_devices_of_a_fleet(db):
    device_ids = new_devices(db, 5)
    # device k last heard from 20 k seconds before the check; 60 s of silence fires
    now = T0 + timedelta(hours=2)
    with db() as session:
        session.execute(insert(Reading.__table__), [
            {"device_id": device_id, "seq": seq, "t": float(seq), "values": b"",
             "received_at": now - timedelta(seconds=20 * k + (5 - seq))}
            for k, device_id in enumerate(device_ids) for seq in range(6)])
        transitions = check_no_data(session, now, 60.0, T0)
        session.commit()
    fired = sorted(t.device_id for t in transitions if t.device_id in device_ids and t.new_state == "firing")
    assert fired == [device_ids[3], device_ids[4]]  # 60 and 80 s silent; 0, 20 and 40 s are not
