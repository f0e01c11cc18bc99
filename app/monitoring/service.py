from __future__ import annotations

import numpy as np
from fastapi import HTTPException, status
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.database import in_range, one_page
from app.devices.models import Device
from app.devices.schemas import EngineProfile
from app.ingest.models import VALUES_DTYPE, Reading
from app.monitoring.histograms import HistogramBins
from app.monitoring.models import Prediction, StepSizeSnapshot
from app.monitoring.schemas import GvfHistogram, PredictionsPage, SensorSeries, SnapshotDetail, SnapshotSummary


def sensor_indices(device: Device, names: list[str] | None) -> list[int]:
    all_names = [sensor["name"] for sensor in device.sensors]
    if not names:
        return list(range(len(all_names)))
    unknown = [name for name in names if name not in all_names]
    if unknown:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            detail=f"device {device.id} has no sensor(s) {unknown}")
    return [all_names.index(name) for name in names]


def predictions_page(session: Session, device: Device, sensors: list[str] | None, start: float | None,
                     end: float | None, after_seq: int | None, limit: int) -> PredictionsPage:
    indices = sensor_indices(device, sensors)
    query = (select(Prediction.seq, Prediction.t, Prediction.values, Reading.values.label("readings"))
             .join(Reading, (Reading.device_id == Prediction.device_id) & (Reading.seq == Prediction.seq))
             .where(Prediction.device_id == device.id))
    query = in_range(query, Prediction.t, Prediction.seq, start, end, after_seq)
    rows, more = one_page(session.execute(query.order_by(Prediction.seq).limit(limit + 1)).all(), limit)
    n_sensors = len(device.sensors)
    predictions = np.array([np.frombuffer(row.values, VALUES_DTYPE) for row in rows]).reshape(-1, n_sensors)
    readings = np.array([np.frombuffer(row.readings, VALUES_DTYPE) for row in rows]).reshape(-1, n_sensors)
    gamma = EngineProfile.model_validate(device.engine_profile).gamma
    series = []
    for index in indices:
        sensor = device.sensors[index]
        # A GVF predicts sum_k gamma^k c: (1 - gamma) times it is a weighted mean of future
        # normalised readings, which maps back onto the sensor's range.
        in_units = sensor["low"] + (sensor["high"] - sensor["low"]) * (1 - gamma) * predictions[:, index]
        series.append(SensorSeries(name=sensor["name"], unit=sensor["unit"], reading=readings[:, index].tolist(),
                                   prediction=predictions[:, index].tolist(),
                                   prediction_in_sensor_units=in_units.tolist()))
    return PredictionsPage(device_id=device.id, gamma=gamma, seq=[row.seq for row in rows],
                           t=[row._mapping["t"] for row in rows], sensors=series,
                           next_after_seq=rows[-1].seq if more else None)


def list_snapshots(session: Session, device: Device, start: float | None, end: float | None,
                   limit: int, newest_first: bool) -> list[SnapshotSummary]:
    query = select(StepSizeSnapshot.id, StepSizeSnapshot.step, StepSizeSnapshot.seq, StepSizeSnapshot.t,
                   StepSizeSnapshot.created_at).where(StepSizeSnapshot.device_id == device.id)
    query = in_range(query, StepSizeSnapshot.t, StepSizeSnapshot.seq, start, end, None)
    order = StepSizeSnapshot.step.desc() if newest_first else StepSizeSnapshot.step
    return [SnapshotSummary(**row._mapping) for row in session.execute(query.order_by(order).limit(limit))]


def snapshot_detail(session: Session, device: Device, snapshot_id: int, sensor: str | None) -> SnapshotDetail:
    snapshot = session.get(StepSizeSnapshot, snapshot_id)
    if snapshot is None or snapshot.device_id != device.id:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            detail=f"device {device.id} has no step-size snapshot {snapshot_id}")
    indices = sensor_indices(device, [sensor] if sensor else None)
    counts = np.frombuffer(snapshot.counts, dtype="<i4").reshape(len(device.sensors), snapshot.n_bins + 2)
    bins = HistogramBins(snapshot.log10_min, snapshot.log10_max, snapshot.n_bins)
    n_features = int(counts[0].sum()) + snapshot.never_updated
    return SnapshotDetail(
        id=snapshot.id, device_id=device.id, step=snapshot.step, seq=snapshot.seq, t=snapshot.t,
        created_at=snapshot.created_at, bin_edges_log10=bins.edges_log10.tolist(), n_features=n_features,
        never_updated=snapshot.never_updated,
        histograms=[GvfHistogram(sensor=device.sensors[i]["name"], gvf_index=i, underflow=int(counts[i, 0]),
                                 counts=counts[i, 1:-1].tolist(), overflow=int(counts[i, -1])) for i in indices],
    )
