"""Per-device limits on a real server: a device over its rate gets "rate_limited" naming the
limit with nothing stored; within its rate it is acknowledged again. The token bucket itself."""

from __future__ import annotations

import asyncio

import pytest

from app.ingest.client import IngestClient
from app.ops.limits import TokenBucket
from conftest import run

RATE, BURST = 50, 100


@pytest.fixture(scope="module")
def server_env():
    return {"HORDEWATCH_RATE_LIMIT_READINGS_PER_SECOND": str(RATE),
            "HORDEWATCH_RATE_LIMIT_BURST_READINGS": str(BURST)}


def test_token_bucket_takes_whole_messages_or_nothing():
    bucket = TokenBucket(rate=10, burst=20)
    now = bucket.updated
    assert bucket.take(20, now) == 0.0
    assert bucket.take(1, now) == pytest.approx(0.1)
    assert bucket.take(5, now + 0.5) == 0.0  # 5 tokens came back in 0.5 s
    assert bucket.take(21, now + 100) == float("inf")  # above the burst: never fits
    assert TokenBucket(rate=0, burst=1).take(10**6) == 0.0  # 0: no limit


def test_over_the_rate_is_refused_naming_the_limit_and_stores_nothing(server, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, 130)

    async def scenario():
        client = IngestClient(server.ws_url(device["id"]), token)
        hello = await client.connect()
        for start in range(0, 100, 10):  # the whole burst at once
            await client.send(frames[start:start + 10])
        await client.wait_acked(99, timeout=30)
        await client.send(frames[100:130])  # 30 more at once: over the rate
        async with client.acked:
            await asyncio.wait_for(client.acked.wait_for(lambda: client.stats.errors), 30)
        refused = list(client.stats.errors)
        await asyncio.sleep(30 / RATE + 0.2)  # the bucket refills
        await client.resend_unacked()
        await client.wait_acked(129, timeout=30)
        await client.close()
        return hello, refused, client

    hello, refused, client = run(scenario())
    assert hello["rate_limit_readings_per_second"] == RATE
    assert [error["code"] for error in refused] == ["rate_limited"]
    assert f"{RATE} readings/s" in refused[0]["detail"] and str(BURST) in refused[0]["detail"]
    assert refused[0]["seq"] == 129
    assert client.acked_seq == 129
    with server.http() as http:
        readings = http.get(f"/api/devices/{device['id']}/readings").json()
        metrics = http.get("/metrics").text
    assert readings["seq"] == list(range(130))
    assert 'hordewatch_ingest_messages_rejected_total{reason="rate_limited"} 1.0' in metrics


def test_a_message_above_the_burst_can_never_fit(server, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, BURST + 1)

    async def scenario():
        client = IngestClient(server.ws_url(device["id"]), token)
        await client.connect()
        await client.send(frames)
        async with client.acked:
            await asyncio.wait_for(client.acked.wait_for(lambda: client.stats.errors), 30)
        await client.close()
        return client.stats.errors

    errors = run(scenario())
    assert errors[0]["code"] == "rate_limited" and "send fewer readings per message" in errors[0]["detail"]


def test_ready_and_metrics(server, mpl_session):
    with server.http() as http:
        ready = http.get("/ready", headers={})
        metrics = http.get("/metrics")
    assert ready.status_code == 200 and ready.json()["status"] == "ready"
    assert ready.json()["revision"] == ready.json()["head"]
    text = metrics.text
    for family in ("hordewatch_readings_received_total", "hordewatch_readings_accepted_total",
                   "hordewatch_ack_latency_seconds_bucket", "hordewatch_learner_steps_total",
                   "hordewatch_learner_learn_seconds_total", "hordewatch_learner_lag_readings"):
        assert family in text, family
