"""The alerts REST API and the no-data watcher on a running server (SQLite and Postgres).

Alerts are put in the server's database with ``observe_conditions`` (the detector's entry
point) from this process; the no-data alert comes from the server itself, and its webhook
notifications reach a real HTTP receiver here."""

from __future__ import annotations

import json
import time
import uuid
from datetime import timedelta

import numpy as np
import pytest

from app.alerts.service import Condition, observe_conditions
from app.config import Settings
from app.database import make_engine, make_session_factory, utc_now
from app.ingest.client import frames_from_stream
from webhook_receiver import HookReceiver
from conftest import stream_frames

VIEWER_TOKEN = "test-viewer-token-" + uuid.uuid4().hex
SENSORS = [{"name": name, "unit": "", "low": 0.0, "high": 1.0, "group": ""} for name in ("aa", "bb", "cc")]
BASE = utc_now().replace(microsecond=0) - timedelta(hours=2)


@pytest.fixture(scope="module")
def hook():
    receiver = HookReceiver()
    yield receiver
    receiver.close()


@pytest.fixture(scope="module")
def server_env(hook):
    return {"HORDEWATCH_VIEWER_TOKEN": VIEWER_TOKEN, "HORDEWATCH_NO_DATA_SECONDS": "2.0",
            "HORDEWATCH_NO_DATA_CHECK_SECONDS": "0.1", "HORDEWATCH_WEBHOOK_URLS": json.dumps([hook.url]),
            "HORDEWATCH_WEBHOOK_BACKOFF_SECONDS": "0.1"}


@pytest.fixture(scope="module")
def db(server):
    engine = make_engine(Settings(database_url=server.database_url, data_dir=server.data_dir))
    yield make_session_factory(engine)
    engine.dispose()


def observe(db, device_id, conditions, kinds, t, seconds_after_base, pending=60.0):
    with db() as session:
        transitions = observe_conditions(session, device_id, conditions, set(kinds), t,
                                         BASE + timedelta(seconds=seconds_after_base), pending, 120.0)
        session.commit()
    return transitions


def rising(*sensors, severity="warning", statistic=3.0):
    return Condition("rising", sensors, severity, statistic, 2.5, 0.01, 1)


@pytest.fixture(scope="module")
def alerts(server, db):
    """Two devices' alerts, by name: one1 (firing), three (resolved), two (pending), four (other device)."""
    first, _ = server.create_device(sensors=SENSORS)
    second, _ = server.create_device(sensors=SENSORS)
    d1, d2 = first["id"], second["id"]
    ids = {}
    [opened] = observe(db, d1, [rising("aa", statistic=5.0)], {"rising"}, 0.0, 0)
    ids["one"] = opened.alert_id
    [opened] = observe(db, d1, [rising("aa", statistic=5.5), rising("cc", statistic=2.0)], {"rising"}, 5.0, 100)
    ids["three"] = opened.alert_id
    [opened] = observe(db, d1, [Condition("falling", ("cc", "bb"), "critical", -6.0, 2.5, None, 1)],
                       {"falling"}, 10.0, 200)
    ids["two"] = opened.alert_id
    [fired] = observe(db, d1, [rising("aa", statistic=6.0)], {"rising"}, 60.0, 300)
    assert fired.new_state == "firing"
    [resolved] = observe(db, d1, [rising("aa", statistic=6.5)], {"rising"}, 200.0, 400)
    assert (resolved.alert_id, resolved.new_state) == (ids["three"], "resolved")
    [opened] = observe(db, d2, [rising("aa", severity="critical", statistic=9.0)], {"rising"}, 0.0, 500, pending=0)
    ids["four"] = opened.alert_id
    return {"d1": d1, "d2": d2, **ids}


def get(server, path, **params):
    with server.http() as http:
        response = http.get(path, params=params)
    assert response.status_code == 200, response.text
    return response.json()


def names(alerts, page) -> list[str]:
    by_id = {value: key for key, value in alerts.items() if key not in ("d1", "d2")}
    return [by_id.get(item["id"], f"other-{item['id']}") for item in page["items"]]


def at(seconds: int) -> str:
    return (BASE + timedelta(seconds=seconds)).isoformat()


@pytest.mark.parametrize("params, expected", [
    ({}, {"one", "two", "three"}),
    ({"state": "firing"}, {"one"}),
    ({"state": ["pending", "firing"]}, {"one", "two"}),
    ({"state": "resolved"}, {"three"}),
    ({"kind": "falling"}, {"two"}),
    ({"kind": "no_data"}, set()),
    ({"severity": "critical"}, {"two"}),
    ({"severity": "warning", "state": "firing"}, {"one"}),
    ({"sensor": "cc"}, {"two", "three"}),
    ({"sensor": "bb"}, {"two"}),
    ({"sensor": "bb,cc"}, set()),  # a sensor name, not the key
    ({"sensor": "a"}, set()),  # exact names, not a prefix
    ({"start": at(50)}, {"two", "three"}),
    ({"end": at(150)}, {"one", "three"}),
    ({"start": at(50), "end": at(150)}, {"three"}),
    ({"start": at(0), "end": at(0)}, {"one"}),  # inclusive
])
def test_filters_of_one_device(server, alerts, params, expected):
    page = get(server, "/api/alerts", device_id=alerts["d1"], **params)
    assert set(names(alerts, page)) == expected and page["total"] == len(expected)
    assert all(item["device_id"] == alerts["d1"] for item in page["items"])
    assert get(server, f"/api/devices/{alerts['d1']}/alerts", **params) == page


def test_filters_across_devices(server, alerts):
    assert set(names(alerts, get(server, "/api/alerts", sensor="aa"))) == {"one", "four"}
    assert names(alerts, get(server, "/api/alerts", sensor="aa", severity="critical")) == ["four"]
    assert names(alerts, get(server, "/api/alerts", device_id=alerts["d2"])) == ["four"]


def test_an_alert_holds_what_was_observed(server, alerts):
    one = get(server, f"/api/alerts/{alerts['one']}")
    assert {key: one[key] for key in ("device_id", "kind", "severity", "state", "sensors", "sensors_key",
                                      "statistic", "threshold", "p_value", "baseline_version", "started_t",
                                      "last_seen_t", "resolved_t", "acknowledged_at")} == {
        "device_id": alerts["d1"], "kind": "rising", "severity": "warning", "state": "firing", "sensors": ["aa"],
        "sensors_key": "aa", "statistic": 6.5, "threshold": 2.5, "p_value": 0.01, "baseline_version": 1,
        "started_t": 0.0, "last_seen_t": 200.0, "resolved_t": None, "acknowledged_at": None}
    assert one["started_at"] == at(0).replace("+00:00", "Z")
    assert one["fired_at"] == at(300).replace("+00:00", "Z")
    two = get(server, f"/api/alerts/{alerts['two']}")
    assert two["sensors"] == ["bb", "cc"] and two["fired_at"] is None and two["p_value"] is None


@pytest.mark.parametrize("sort, order, expected", [
    ("started_at", "asc", ["one", "three", "two"]),
    ("started_at", "desc", ["two", "three", "one"]),
    ("statistic", "asc", ["two", "three", "one"]),
    ("statistic", "desc", ["one", "three", "two"]),
    ("severity", "desc", ["two", "three", "one"]),  # critical first; ties by id, the same direction
    ("severity", "asc", ["one", "three", "two"]),
    ("id", "asc", ["one", "three", "two"]),
    ("last_seen_at", "desc", ["one", "two", "three"]),
])
def test_sorting(server, alerts, sort, order, expected):
    assert names(alerts, get(server, "/api/alerts", device_id=alerts["d1"], sort=sort, order=order)) == expected


def test_paging_keeps_the_total(server, alerts):
    pages = [get(server, "/api/alerts", device_id=alerts["d1"], sort="id", order="asc", limit=2, offset=offset)
             for offset in (0, 2, 4)]
    assert [page["total"] for page in pages] == [3, 3, 3]
    assert [names(alerts, page) for page in pages] == [["one", "three"], ["two"], []]
    assert (pages[1]["limit"], pages[1]["offset"]) == (2, 2)
    assert get(server, "/api/alerts", device_id=alerts["d1"])["limit"] == 100  # the default


def test_counts(server, alerts):
    assert get(server, "/api/alerts/counts", device_id=alerts["d1"]) == {
        "pending": 1, "firing": 1, "resolved": 1, "acknowledged_open": 0,
        "by_severity": {"warning": 1, "critical": 1}}
    assert get(server, "/api/alerts/counts", device_id=alerts["d2"]) == {
        "pending": 0, "firing": 1, "resolved": 0, "acknowledged_open": 0,
        "by_severity": {"warning": 0, "critical": 1}}
    # Over every device: the same as counting the full list.
    counts = get(server, "/api/alerts/counts")
    items = get(server, "/api/alerts", limit=1000)["items"]
    for state in ("pending", "firing", "resolved"):
        assert counts[state] == sum(item["state"] == state for item in items)


@pytest.mark.parametrize("params, fragment", [
    ({"state": "stuck"}, "state"),
    ({"kind": "noise"}, "kind"),
    ({"severity": "major"}, "severity"),
    ({"sort": "name"}, "sort"),
    ({"order": "up"}, "order"),
    ({"limit": 0}, "limit"),
    ({"limit": 1001}, "limit"),
    ({"offset": -1}, "offset"),
    ({"start": "2026-01-01T00:00:00"}, "timezone"),
    ({"start": "yesterday"}, "start"),
    ({"start": at(100), "end": at(50)}, "is after end"),
    ({"device_id": "x"}, "device_id"),
    ({"offset": 2**63}, "offset"),
    ({"sensor": "a\x00b"}, "sensor"),
    ({"sensor": "s" * 101}, "sensor"),
    ({"start": "9999-12-31T23:59:00-23:00"}, "out of the range"),
])
def test_bad_queries_are_refused_with_the_problem_named(server, alerts, params, fragment):
    with server.http() as http:
        response = http.get("/api/alerts", params=params)
    assert response.status_code == 422, response.text
    assert fragment in json.dumps(response.json()["detail"])


@pytest.mark.parametrize("method, path, detail", [
    ("GET", "/api/alerts/999999", "no alert with id 999999"),
    ("POST", "/api/alerts/999999/acknowledge", "no alert with id 999999"),
    ("GET", "/api/alerts?device_id=999999", "no device with id 999999"),
    ("GET", "/api/alerts/counts?device_id=999999", "no device with id 999999"),
    ("GET", "/api/devices/999999/alerts", "no device with id 999999"),
    ("GET", f"/api/alerts/{2**40}", f"no alert with id {2**40}"),  # beyond the 32-bit id column
    ("GET", f"/api/alerts?device_id={2**40}", f"no device with id {2**40}"),
])
def test_unknown_ids_are_404(server, alerts, method, path, detail):
    with server.http() as http:
        response = http.request(method, path)
    assert response.status_code == 404 and response.json()["detail"] == detail


def test_reading_needs_a_token_and_acknowledging_an_operator_or_admin_token(server, alerts):
    alert_path = f"/api/alerts/{alerts['two']}"
    viewer = {"Authorization": f"Bearer {VIEWER_TOKEN}"}
    with server.http() as http:
        for path in ("/api/alerts", "/api/alerts/counts", alert_path, f"/api/devices/{alerts['d1']}/alerts"):
            assert http.get(path, headers={"Authorization": ""}).status_code == 401
            assert http.get(path, headers=viewer).status_code == 200
        assert http.post(f"{alert_path}/acknowledge", headers={"Authorization": ""}).status_code == 401
        refused = http.post(f"{alert_path}/acknowledge", headers=viewer)
        assert refused.status_code == 403 and "operator" in refused.json()["detail"]
        assert http.get(alert_path).json()["acknowledged_at"] is None

        acknowledged = http.post(f"{alert_path}/acknowledge")  # no body: the comment is optional
        assert acknowledged.status_code == 200, acknowledged.text
        first_time = acknowledged.json()["acknowledged_at"]
        assert first_time is not None and acknowledged.json()["state"] == "pending"  # not a state change
        assert acknowledged.json()["acknowledged_by"] == "admin"  # the bootstrap token's name
        assert acknowledged.json()["acknowledge_comment"] is None
        again = http.post(f"{alert_path}/acknowledge", json={"comment": "later"}).json()
        assert again["acknowledged_at"] == first_time and again["acknowledge_comment"] is None  # the first counts
    counts = get(server, "/api/alerts/counts", device_id=alerts["d1"])
    assert counts["acknowledged_open"] == 1 and counts["pending"] == 1


def wait_for_alert(server, device_id, **params) -> dict:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        page = get(server, "/api/alerts", device_id=device_id, kind="no_data", **params)
        if page["items"]:
            return page["items"][0]
        time.sleep(0.05)
    raise AssertionError(f"no no_data alert with {params} for device {device_id}:\n{server.log()}")


def wait_for_hook(hook, status: str, device_name: str) -> dict:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        for body in list(hook.bodies):
            for alert in body["alerts"]:
                if body["status"] == status and alert["labels"]["device"] == device_name:
                    return alert
        time.sleep(0.05)
    raise AssertionError(f"no {status} webhook for {device_name}: {hook.bodies}")


def test_a_device_gone_silent_gets_a_no_data_alert_that_resolves_when_it_streams_again(server, hook):
    device, token = server.create_device(sensors=SENSORS)
    values = np.random.default_rng(0).uniform(0.1, 0.9, size=(10, 3))
    times = np.arange(10) * 0.25
    silent_device, _ = server.create_device(sensors=SENSORS)  # never streams: never "silent"

    stream_frames(server, device["id"], token, frames_from_stream(values[:5], times[:5]))
    firing = wait_for_alert(server, device["id"], state="firing")
    assert firing["sensors"] == [] and firing["started_t"] == times[4] and firing["threshold"] == 2.0
    assert firing["statistic"] >= 2.0
    sent = wait_for_hook(hook, "firing", device["name"])
    assert sent["labels"]["kind"] == "no_data" and sent["labels"]["device_id"] == str(device["id"])
    assert sent["annotations"]["alert_id"] == str(firing["id"])

    stream_frames(server, device["id"], token, frames_from_stream(values[5:], times[5:], first_seq=5))
    resolved = wait_for_alert(server, device["id"], state="resolved")
    assert resolved["id"] == firing["id"] and resolved["resolved_t"] >= times[5]
    ended = wait_for_hook(hook, "resolved", device["name"])
    assert ended["fingerprint"] == sent["fingerprint"] and ended["endsAt"] != "0001-01-01T00:00:00Z"
    assert get(server, "/api/alerts", device_id=silent_device["id"])["total"] == 0


def test_the_new_kinds_carry_their_latest_evidence_and_filter_by_kind(server, db):
    """A reading-check ('stuck') and a residual ('noisy') condition open alerts with their evidence;
    a repeat replaces it with the newer text, one without evidence keeps it; REST filters by the new
    kinds and refuses an unknown one naming the kinds; the webhook entry carries the evidence."""
    from app.alerts.webhooks import alert_entry

    device, _ = server.create_device(sensors=SENSORS)
    stuck = lambda seconds, evidence: Condition("stuck", ("bb",), "warning", seconds, 120.0, None, None,
                                                evidence=evidence)
    noisy = Condition("noisy", ("cc",), "critical", 14.0, 6.0, None, None,
                      evidence="cc: prediction-error spread 14.0 healthy standard deviations above its level")
    [opened_stuck, opened_noisy] = observe(db, device["id"], [stuck(130.0, "bb: reading constant for 130 s"), noisy],
                                           {"stuck", "noisy"}, 1000.0, 600)
    assert opened_stuck.evidence == "bb: reading constant for 130 s"
    observe(db, device["id"], [stuck(160.0, "bb: reading constant for 160 s"), noisy], {"stuck", "noisy"}, 1030.0, 630)
    fired = {transition.kind: transition
             for transition in observe(db, device["id"], [stuck(190.0, ""), noisy], {"stuck", "noisy"}, 1060.0, 660)}
    assert {kind: (t.alert_id, t.new_state) for kind, t in fired.items()} == {
        "stuck": (opened_stuck.alert_id, "firing"), "noisy": (opened_noisy.alert_id, "firing")}
    assert fired["stuck"].evidence == "bb: reading constant for 160 s"

    alert = get(server, f"/api/alerts/{opened_stuck.alert_id}")
    assert (alert["kind"], alert["sensors"], alert["statistic"]) == ("stuck", ["bb"], 190.0)
    assert alert["evidence"] == "bb: reading constant for 160 s"  # the latest given; an empty one keeps it
    for kind, expected in (("stuck", [opened_stuck.alert_id]), ("noisy", [opened_noisy.alert_id]),
                           ("out_of_range", []), ("missing", []), ("flat", []), ("biased", [])):
        page = get(server, "/api/alerts", device_id=device["id"], kind=kind)
        assert [item["id"] for item in page["items"]] == expected
    noisy_alert = get(server, f"/api/alerts/{opened_noisy.alert_id}")
    assert noisy_alert["state"] == "firing" and noisy_alert["evidence"].startswith("cc: prediction-error spread 14.0")
    assert "noisy or broken" in noisy_alert["summary"]
    with server.http() as http:
        refused = http.get("/api/alerts", params={"kind": "wobbly"})
    assert refused.status_code == 422
    assert all(f"'{kind}'" in refused.text for kind in ("stuck", "noisy", "out_of_range", "rising"))

    entry = alert_entry(fired["noisy"])
    assert entry["annotations"]["evidence"] == noisy.evidence and noisy.evidence in entry["annotations"]["description"]
    assert alert_entry(opened_stuck)["labels"]["kind"] == "stuck"
