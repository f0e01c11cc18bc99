"""Monitoring: what learning derives (predictions, step-size snapshots, baselines), read and written.

The REST reads are here, and so are the writes the learner makes (:mod:`app.learning`
calls the functions at the end of this module; monitoring never imports learning).
"""

from __future__ import annotations

import numpy as np
from sqlalchemy import delete, func, insert, select, update
from sqlalchemy.orm import Session

from app.database import in_range, one_page, utc_now
from app.devices.models import Device
from app.errors import NotFound
from app.ingest.models import VALUES_DTYPE, Reading, values_or_null
from app.monitoring.histograms import HistogramBins, step_size_histograms
from app.monitoring.models import Baseline, Prediction, StepSizeSnapshot
from app.monitoring.schemas import (BaselineRead, DivergencePage, DivergenceSeries, GvfDivergence, GvfHistogram,
                                    PredictionsPage, SensorSeries, SnapshotJudged, SnapshotSummary)
from engine.detection import DivergenceBaseline
from engine.monitoring import Observation
from engine.pipeline import StepSizeSnapshot as StepSizes


def sensor_indices(device: Device, names: list[str] | None) -> list[int]:
    all_names = [sensor["name"] for sensor in device.sensors]
    if not names:
        return list(range(len(all_names)))
    unknown = [name for name in names if name not in all_names]
    if unknown:
        raise NotFound(f"device {device.id} has no sensor(s) {unknown}")
    return [all_names.index(name) for name in names]


def every_kth(session: Session, query, seq_column, max_points: int | None):
    """``query`` (rows in seq order) thinned to at most ``max_points`` rows: every k-th row of
    the range, k = ceil(rows / max_points), the first row kept (None: the query unchanged).

    Returns (query, k). The database numbers the rows (a window function, on SQLite and
    Postgres) and only the kept ones are fetched and decoded: a 24 h range at 100 Hz draws
    from ``max_points`` rows. A plain stride: a spike between two kept rows is not shown.
    """
    if max_points is None:
        return query.order_by(seq_column), 1
    seqs = query.with_only_columns(seq_column)  # the same rows, without their blobs
    n = session.scalar(select(func.count()).select_from(seqs.subquery()))
    k = max(1, -(-n // max_points))
    if k == 1:
        return query.order_by(seq_column), 1
    numbered = seqs.add_columns(func.row_number().over(order_by=seq_column).label("row_number")).subquery()
    kept = select(numbered.c[0]).where((numbered.c.row_number - 1) % k == 0)
    return query.where(seq_column.in_(kept)).order_by(seq_column), k


def predictions_page(session: Session, device: Device, sensors: list[str] | None, start: float | None,
                     end: float | None, after_seq: int | None, limit: int,
                     max_points: int | None = None) -> PredictionsPage:
    """Readings and predictions in seq order; ``max_points``: at most that many, evenly spaced
    over the range (see :func:`every_kth`; ``limit`` still bounds the page)."""
    indices = sensor_indices(device, sensors)
    query = (select(Prediction.seq, Prediction.t, Prediction.values, Reading.values.label("readings"))
             .join(Reading, (Reading.device_id == Prediction.device_id) & (Reading.seq == Prediction.seq))
             .where(Prediction.device_id == device.id))
    query = in_range(query, Prediction.t, Prediction.seq, start, end, after_seq)
    query, _ = every_kth(session, query, Prediction.seq, max_points)
    rows, more = one_page(session.execute(query.limit(limit + 1)).all(), limit)
    n_sensors = len(device.sensors)
    predictions = np.array([np.frombuffer(row.values, VALUES_DTYPE) for row in rows]).reshape(-1, n_sensors)
    readings = np.array([np.frombuffer(row.readings, VALUES_DTYPE) for row in rows]).reshape(-1, n_sensors)
    gamma = float(device.engine_profile["gamma"])
    series = []
    for index in indices:
        sensor = device.sensors[index]
        # A GVF predicts sum_k gamma^k c: (1 - gamma) times it is a weighted mean of future
        # normalised readings, which maps back onto the sensor's range.
        in_units = sensor["low"] + (sensor["high"] - sensor["low"]) * (1 - gamma) * predictions[:, index]
        # A missing reading (NaN, the sensor did not report) is null: JSON has no NaN.
        series.append(SensorSeries(name=sensor["name"], unit=sensor["unit"],
                                   reading=values_or_null(readings[:, index]),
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


def _histograms(device: Device, counts_blob: bytes, n_bins: int, indices: list[int],
                divergence: np.ndarray | None = None) -> list:
    counts = np.frombuffer(counts_blob, dtype="<i4").reshape(len(device.sensors), n_bins + 2)
    entry = GvfHistogram if divergence is None else GvfDivergence
    extra = (lambda i: {}) if divergence is None else (lambda i: {"divergence": float(divergence[i])})
    return [entry(sensor=device.sensors[i]["name"], gvf_index=i, underflow=int(counts[i, 0]),
                  counts=counts[i, 1:-1].tolist(), overflow=int(counts[i, -1]), **extra(i)) for i in indices]


def snapshot_detail(session: Session, device: Device, snapshot_id: int, sensor: str | None) -> SnapshotJudged:
    snapshot = session.get(StepSizeSnapshot, snapshot_id)
    if snapshot is None or snapshot.device_id != device.id:
        raise NotFound(f"device {device.id} has no step-size snapshot {snapshot_id}")
    indices = sensor_indices(device, [sensor] if sensor else None)
    bins = HistogramBins(snapshot.log10_min, snapshot.log10_max, snapshot.n_bins)
    counts = np.frombuffer(snapshot.counts, dtype="<i4").reshape(len(device.sensors), snapshot.n_bins + 2)
    n_features = int(counts[0].sum()) + snapshot.never_updated
    divergence = (np.frombuffer(snapshot.divergence, "<f8") if snapshot.divergence is not None
                  else np.full(len(device.sensors), np.nan))
    histograms = _histograms(device, snapshot.counts, snapshot.n_bins, indices, divergence)
    for histogram in histograms:
        if np.isnan(histogram.divergence):
            histogram.divergence = None
    return SnapshotJudged(
        id=snapshot.id, device_id=device.id, step=snapshot.step, seq=snapshot.seq, t=snapshot.t,
        created_at=snapshot.created_at, bin_edges_log10=bins.edges_log10.tolist(), n_features=n_features,
        never_updated=snapshot.never_updated, histograms=histograms, device_statistic=snapshot.device_statistic,
        threshold=snapshot.threshold, baseline_version=snapshot.baseline_version,
    )


def divergence_page(session: Session, device: Device, sensors: list[str] | None, start: float | None,
                    end: float | None, limit: int, newest: bool) -> DivergencePage:
    indices = sensor_indices(device, sensors) if sensors else []
    query = select(StepSizeSnapshot.step, StepSizeSnapshot.t, StepSizeSnapshot.device_statistic,
                   StepSizeSnapshot.threshold, StepSizeSnapshot.baseline_version, StepSizeSnapshot.divergence
                   ).where(StepSizeSnapshot.device_id == device.id)
    query = in_range(query, StepSizeSnapshot.t, StepSizeSnapshot.seq, start, end, None)
    # newest: the latest `limit` snapshots (what a live chart wants), still returned oldest first.
    order = StepSizeSnapshot.step.desc() if newest else StepSizeSnapshot.step
    rows = session.execute(query.order_by(order).limit(limit)).all()
    if newest:
        rows.reverse()
    per_sensor = {index: [] for index in indices}
    for row in rows:
        divergence = np.frombuffer(row.divergence, "<f8") if row.divergence is not None else None
        for index in indices:
            per_sensor[index].append(None if divergence is None else float(divergence[index]))
    return DivergencePage(
        device_id=device.id, step=[row.step for row in rows], t=[row._mapping["t"] for row in rows],  # Row.t is a method
        statistic=[row.device_statistic for row in rows], threshold=[row.threshold for row in rows],
        baseline_version=[row.baseline_version for row in rows],
        sensors=[DivergenceSeries(name=device.sensors[index]["name"], statistic=per_sensor[index])
                 for index in indices],
    )


def _baseline_read(device: Device, baseline: Baseline) -> BaselineRead:
    bins = HistogramBins(baseline.log10_min, baseline.log10_max, baseline.n_bins)
    return BaselineRead(
        device_id=device.id, version=baseline.version, state="active" if baseline.retired_at is None else "retired",
        reason=baseline.reason, created_at=baseline.created_at, retired_at=baseline.retired_at,
        step_from=baseline.step_from, step_to=baseline.step_to, t_from=baseline.t_from, t_to=baseline.t_to,
        n_snapshots=baseline.n_snapshots, bin_edges_log10=bins.edges_log10.tolist(),
        histograms=_histograms(device, baseline.counts, baseline.n_bins, list(range(len(device.sensors)))),
        scales=baseline.detector["scales"],
    )


def active_baseline(session: Session, device: Device, version: int | None = None) -> BaselineRead:
    query = select(Baseline).where(Baseline.device_id == device.id)
    query = query.where(Baseline.version == version) if version is not None else query.where(
        Baseline.retired_at.is_(None))
    baseline = session.scalars(query.order_by(Baseline.version.desc()).limit(1)).first()
    if baseline is None:
        what = f"baseline version {version}" if version is not None else "active baseline (it is still warming up)"
        raise NotFound(f"device {device.id} has no {what}")
    return _baseline_read(device, baseline)


# ------------------------------------------------------- what the learner writes
def prediction_row(device_id: int, seq: int, t: float, predictions: np.ndarray) -> dict:
    return {"device_id": device_id, "seq": seq, "t": t, "values": predictions.astype(VALUES_DTYPE).tobytes()}


def snapshot_row(device_id: int, seq: int, snapshot: StepSizes, observation: Observation, bins: HistogramBins,
                 baseline_version: int | None) -> dict:
    """The ``step_size_snapshots`` row of one snapshot: histogram counts from its step sizes
    over the updated features, the per-GVF log means and the score the policy gave them."""
    counts = step_size_histograms(snapshot.updated_step_sizes, bins)
    score = observation.score
    return {
        "device_id": device_id, "step": snapshot.step, "seq": seq, "t": snapshot.t, "created_at": utc_now(),
        "log10_min": bins.log10_min, "log10_max": bins.log10_max, "n_bins": bins.n_bins,
        "never_updated": int(snapshot.updated.size - snapshot.updated.sum()),
        "counts": counts.astype("<i4").tobytes(),
        "log_step_size_means": observation.log_means.astype("<f8").tobytes(),
        "divergence": None if score is None else score.statistics.astype("<f8").tobytes(),
        "device_statistic": None if score is None else score.device_statistic,
        "threshold": None if score is None else score.threshold,
        "baseline_version": None if score is None else baseline_version,
    }


_PREDICTIONS_INSERT = insert(Prediction.__table__)
_SNAPSHOTS_INSERT = insert(StepSizeSnapshot.__table__)


def store_derived(session: Session, predictions: list[dict], snapshots: list[dict]) -> None:
    """Insert prediction and snapshot rows (from :func:`prediction_row`, :func:`snapshot_row`)."""
    # Core's executemany on the tables in the session's transaction, not the ORM's bulk insert
    # (its per-row Python, annotations and the mapper's parameters, was most of a learner's writes).
    if predictions:
        session.connection().execute(_PREDICTIONS_INSERT, predictions)
    if snapshots:
        session.connection().execute(_SNAPSHOTS_INSERT, snapshots)


def forget_derived_after(session: Session, device_id: int, seq: int) -> None:
    """Delete the predictions, snapshots and baselines derived from readings after ``seq``
    (a learner restarting from a checkpoint at ``seq`` writes them again)."""
    session.execute(delete(Prediction).where(Prediction.device_id == device_id, Prediction.seq > seq))
    session.execute(delete(StepSizeSnapshot).where(StepSizeSnapshot.device_id == device_id,
                                                   StepSizeSnapshot.seq > seq))
    session.execute(delete(Baseline).where(Baseline.device_id == device_id, Baseline.seq > seq))


def prune_predictions(session: Session, device_id: int, covered: int, first_kept_reading: int) -> None:
    """Delete the predictions at or below ``covered`` whose readings are gone (below the first kept)."""
    session.execute(delete(Prediction).where(Prediction.device_id == device_id, Prediction.seq <= covered,
                                             Prediction.seq < first_kept_reading))


def newest_baseline_version(session: Session, device_id: int) -> int:
    return session.scalar(select(func.coalesce(func.max(Baseline.version), 0)).where(Baseline.device_id == device_id))


def add_baseline(session: Session, device_id: int, version: int | None, reason: str, fitted: DivergenceBaseline,
                 step_from: int, t_from: float, snapshot: dict) -> None:
    """A baseline fitted from the sample that began at (``step_from``, ``t_from``) and ended at
    ``snapshot`` (a :func:`snapshot_row`-like dict: step, t, seq, bins and counts)."""
    session.add(Baseline(
        device_id=device_id, version=version, reason=reason,
        step_from=step_from, step_to=snapshot["step"], t_from=t_from, t_to=snapshot["t"], seq=snapshot["seq"],
        n_snapshots=fitted.n_snapshots, detector=fitted.state_dict(),
        log10_min=snapshot["log10_min"], log10_max=snapshot["log10_max"], n_bins=snapshot["n_bins"],
        counts=snapshot["counts"], created_at=utc_now(),
    ))


def retire_active_baseline(session: Session, device_id: int) -> None:
    session.execute(update(Baseline).where(Baseline.device_id == device_id, Baseline.retired_at.is_(None))
                    .values(retired_at=utc_now()))


def snapshots_since(session: Session, device_id: int, after_step: int) -> list[StepSizeSnapshot]:
    """The device's snapshots after ``after_step`` that have log step-size means, in step order."""
    return session.execute(
        select(StepSizeSnapshot).where(StepSizeSnapshot.device_id == device_id, StepSizeSnapshot.step > after_step,
                                       StepSizeSnapshot.log_step_size_means.is_not(None))
        .order_by(StepSizeSnapshot.step)).scalars().all()
