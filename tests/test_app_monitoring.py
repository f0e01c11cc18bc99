"""Step-size histograms and predictions over REST: equal to the engine's, and kept across restarts."""

from __future__ import annotations

import numpy as np
import pytest

from app.monitoring.histograms import HistogramBins, step_size_histograms
from conftest import reference_run, stream_frames

HISTOGRAM_EVERY = 50
N_FRAMES = 260


@pytest.fixture(scope="module")
def streamed(server, mpl_session):
    device, token = server.create_device()
    frames = mpl_session.frames(0, N_FRAMES)

    stream_frames(server, device["id"], token, frames, batch=13)
    server.wait_learned(device["id"], frames[-1].seq)
    return device, frames


def reference_histograms(device, frames, bins: HistogramBins, steps: int) -> np.ndarray:
    horde = reference_run(device, frames[:steps + 1]).horde
    return step_size_histograms(horde.step_sizes()[:, horde.updated_features()], bins)


def test_snapshots_every_k_steps_over_a_time_range(server, streamed):
    device, frames = streamed
    with server.http() as http:
        snapshots = http.get(f"/api/devices/{device['id']}/step-size-snapshots").json()
        assert [s["step"] for s in snapshots] == list(range(HISTOGRAM_EVERY, N_FRAMES, HISTOGRAM_EVERY))
        assert all(s["t"] == frames[s["seq"]].t for s in snapshots)
        t_start, t_end = frames[100].t, frames[200].t
        ranged = http.get(f"/api/devices/{device['id']}/step-size-snapshots",
                          params={"start": t_start, "end": t_end}).json()
        assert [s["step"] for s in ranged] == [100, 150, 200]
        latest = http.get(f"/api/devices/{device['id']}/step-size-snapshots",
                          params={"newest_first": True, "limit": 1}).json()
        assert [s["step"] for s in latest] == [snapshots[-1]["step"]]


def test_snapshot_histograms_equal_the_engines(server, streamed):
    device, frames = streamed
    with server.http() as http:
        summary = http.get(f"/api/devices/{device['id']}/step-size-snapshots").json()[1]
        detail = http.get(f"/api/devices/{device['id']}/step-size-snapshots/{summary['id']}").json()
        one = http.get(f"/api/devices/{device['id']}/step-size-snapshots/{summary['id']}",
                       params={"sensor": "elbow_position"}).json()
        unknown = http.get(f"/api/devices/{device['id']}/step-size-snapshots/{summary['id']}",
                           params={"sensor": "tail_wag"})
        missing = http.get(f"/api/devices/{device['id']}/step-size-snapshots/987654")
    edges = detail["bin_edges_log10"]
    bins = HistogramBins(edges[0], edges[-1], len(edges) - 1)
    expected = reference_histograms(device, frames, bins, summary["step"])
    got = np.array([[h["underflow"], *h["counts"], h["overflow"]] for h in detail["histograms"]])
    assert np.array_equal(got, expected)
    assert len(detail["histograms"]) == len(device["sensors"])
    for histogram in detail["histograms"]:
        updated = histogram["underflow"] + sum(histogram["counts"]) + histogram["overflow"]
        assert updated + detail["never_updated"] == detail["n_features"] == 500
    assert 0 < detail["never_updated"] < 500  # 100 steps of 16 active features cannot reach all 500
    assert [h["sensor"] for h in one["histograms"]] == ["elbow_position"]
    assert one["histograms"][0] == next(h for h in detail["histograms"] if h["sensor"] == "elbow_position")
    assert unknown.status_code == 404 and "tail_wag" in unknown.json()["detail"]
    assert missing.status_code == 404


def test_predictions_per_sensor_equal_the_engines(server, streamed):
    device, frames = streamed
    reference = reference_run(device, frames)
    with server.http() as http:
        page = http.get(f"/api/devices/{device['id']}/predictions",
                        params={"sensor": ["elbow_position", "thumb_pressure_1"], "start": frames[20].t,
                                "end": frames[120].t}).json()
        paged = http.get(f"/api/devices/{device['id']}/predictions", params={"limit": 100}).json()
        unknown = http.get(f"/api/devices/{device['id']}/predictions", params={"sensor": "tail_wag"})
    assert page["seq"] == list(range(20, 121))
    names = [s["name"] for s in device["sensors"]]
    for series in page["sensors"]:
        index = names.index(series["name"])
        assert series["reading"] == [frames[seq].values[index] for seq in page["seq"]]
        assert series["prediction"] == [float(reference.predictions[seq][index]) for seq in page["seq"]]
    assert paged["seq"] == list(range(100)) and paged["next_after_seq"] == 99
    assert len(paged["sensors"]) == len(names)
    assert unknown.status_code == 404


def test_readings_predictions_and_snapshots_survive_a_restart(server, streamed):
    device, frames = streamed
    paths = [f"/api/devices/{device['id']}/predictions", f"/api/devices/{device['id']}/step-size-snapshots",
             f"/api/devices/{device['id']}/readings"]
    with server.http() as http:
        before = [http.get(path).json() for path in paths]
    server.kill()
    server.start()
    server.wait_learned(device["id"], frames[-1].seq)
    with server.http() as http:
        after = [http.get(path).json() for path in paths]
    assert after[0] == before[0]
    assert [(s["step"], s["seq"], s["t"]) for s in after[1]] == [(s["step"], s["seq"], s["t"]) for s in before[1]]
    assert after[2] == before[2] and after[2]["seq"] == list(range(N_FRAMES))
