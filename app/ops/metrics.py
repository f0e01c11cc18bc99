"""Prometheus metrics in the text exposition format (prometheus-client).

Counters and the ack-latency histogram are updated where ingestion happens; the learners'
work, per-device lag and open alerts are read at scrape time by a collector (they are
state, not events). Each app has its own registry, so several apps in one process (tests)
never share or clash over series.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.models import Alert
from app.devices.models import Device
from app.ingest.models import Reading
from app.monitoring.models import StepSizeSnapshot
from engine.alerting import ALERT_KINDS, SEVERITIES

log = logging.getLogger("hordewatch.ops")

# Ack latency: a group commit on SQLite/Postgres takes about 1-20 ms; the tail matters.
ACK_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
OPEN_ALERT_STATES = ("pending", "firing")


class IngestMetrics:
    """The ingest side's counters, one set per app (its own registry)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.messages_received = Counter(
            "hordewatch_ingest_messages_received", "WebSocket messages received from devices.",
            registry=self.registry)
        self.readings_received = Counter(
            "hordewatch_readings_received", "Readings (frames) in well-formed messages received.",
            registry=self.registry)
        self.readings_accepted = Counter(
            "hordewatch_readings_accepted", "Readings newly stored in the readings log (resends not counted).",
            registry=self.registry)
        self.messages_rejected = Counter(
            "hordewatch_ingest_messages_rejected", "Messages refused with an error frame, by error code.",
            ["reason"], registry=self.registry)
        self.ack_latency = Histogram(
            "hordewatch_ack_latency_seconds", "From a message's arrival to its ack (commit included).",
            buckets=ACK_LATENCY_BUCKETS, registry=self.registry)
        self.connections = Gauge(
            "hordewatch_ingest_connections", "Open ingest WebSockets.", registry=self.registry)

    def collect_state(self, collector: "StateCollector") -> None:
        """Also expose the state ``collector`` reads at each scrape (once per app)."""
        self.registry.register(collector)

    def exposition(self) -> bytes:
        return generate_latest(self.registry)


class StateCollector:
    """Learner work, per-device lag, detection state and open alerts, read when scraped.

    ``learners()`` gives every learner by device id (objects with ``steps_learned_total``,
    ``learn_seconds_total``, ``learned_seq`` and ``policy``, the detector's baseline policy with
    ``baseline_version``); ``stored_top(device_id)`` the ingest side's newest stored seq of a
    device, if it knows one; ``silenced_total()`` the webhook notifications not sent because of a
    silence.
    """

    def __init__(self, session_factory: sessionmaker[Session], learners: Callable[[], dict[int, Any]],
                 stored_top: Callable[[int], int | None], silenced_total: Callable[[], int] | None = None):
        self.session_factory = session_factory
        self.learners = learners
        self.stored_top = stored_top
        self.silenced_total = silenced_total

    def describe(self):
        return []  # series depend on the devices present; no fixed description

    def collect(self):
        steps = CounterMetricFamily("hordewatch_learner_steps", "Learning steps since the process started "
                                    "(replay included).", labels=["device_id"])
        seconds = CounterMetricFamily("hordewatch_learner_learn_seconds", "Seconds spent learning; "
                                      "step time = rate(seconds) / rate(steps).", labels=["device_id"])
        lag = GaugeMetricFamily("hordewatch_learner_lag_readings", "Readings stored but not learned yet "
                                "(last stored seq - learned seq).", labels=["device_id"])
        learners = self.learners()
        last_stored = self._last_stored_seqs()
        for device_id, learner in sorted(learners.items()):
            label = [str(device_id)]
            steps.add_metric(label, float(getattr(learner, "steps_learned_total", 0)))
            seconds.add_metric(label, float(getattr(learner, "learn_seconds_total", 0.0)))
            stored = last_stored.get(device_id)
            learned = learner.learned_seq
            if stored is not None:
                lag.add_metric(label, float(stored - (-1 if learned is None else learned)))
        yield steps
        yield seconds
        yield lag
        if self.silenced_total is not None:
            yield CounterMetricFamily("hordewatch_webhook_notifications_silenced",
                                      "Webhook notifications not sent because a silence matched the alert.",
                                      value=float(self.silenced_total()))
        try:
            with self.session_factory() as session:
                names = dict(session.execute(select(Device.id, Device.name).order_by(Device.id)).all())
                detection = self._detection(session, names, learners)
                alerts = self._open_alerts(session, names)
        except Exception as error:  # a scrape must not fail over these; /ready reports the database
            log.warning("detection state and open alerts not read for /metrics: %s", type(error).__name__)
            return
        yield from detection
        yield alerts

    def _last_stored_seqs(self) -> dict[int, int]:
        with self.session_factory() as session:
            rows = session.execute(select(Reading.device_id, func.max(Reading.seq)).group_by(Reading.device_id))
            stored = {device_id: seq for device_id, seq in rows}
        # The ingest side knows a newer top than a query that raced a commit.
        for device_id in list(stored):
            top = self.stored_top(device_id)
            if top is not None:
                stored[device_id] = max(stored[device_id], top)
        return stored

    def _detection(self, session: Session, names: dict[int, str], learners: dict[int, Any]) -> list:
        """Per device: the newest snapshot's statistic and threshold (none while its baseline warms
        up), whether a baseline is active and its version (as GET .../baseline-status says)."""
        labels = ["device_id", "device"]
        statistic = GaugeMetricFamily("hordewatch_device_statistic", "The detector's device statistic at the "
                                      "newest step-size snapshot (absent while warming up).", labels=labels)
        threshold = GaugeMetricFamily("hordewatch_device_threshold", "The detector's threshold at the newest "
                                      "step-size snapshot; |statistic| above it raises an alert.", labels=labels)
        active = GaugeMetricFamily("hordewatch_device_baseline_active", "1 if the device's detector has an "
                                   "active healthy baseline, 0 while warming up or with no learner.", labels=labels)
        version = GaugeMetricFamily("hordewatch_device_baseline_version", "The active baseline's version "
                                    "(absent while warming up).", labels=labels)
        for device_id, name in names.items():
            label = [str(device_id), name]
            newest = session.execute(select(StepSizeSnapshot.device_statistic, StepSizeSnapshot.threshold)
                                     .where(StepSizeSnapshot.device_id == device_id)
                                     .order_by(StepSizeSnapshot.step.desc()).limit(1)).first()
            if newest is not None and newest.device_statistic is not None:
                statistic.add_metric(label, float(newest.device_statistic))
                if newest.threshold is not None:
                    threshold.add_metric(label, float(newest.threshold))
            policy = getattr(learners.get(device_id), "policy", None)
            baseline_version = getattr(policy, "baseline_version", None)
            active.add_metric(label, 1.0 if baseline_version else 0.0)
            if baseline_version:
                version.add_metric(label, float(baseline_version))
        return [statistic, threshold, active, version]

    def _open_alerts(self, session: Session, names: dict[int, str]) -> GaugeMetricFamily:
        """Open alerts per device, kind, severity and state (zeros included, so that a
        Grafana panel sees a series go back to 0)."""
        family = GaugeMetricFamily("hordewatch_alerts_open", "Open (pending or firing) alerts.",
                                   labels=["device_id", "device", "kind", "severity", "state"])
        rows = session.execute(select(Alert.device_id, Alert.kind, Alert.severity, Alert.state, func.count())
                               .where(Alert.state.in_(OPEN_ALERT_STATES))
                               .group_by(Alert.device_id, Alert.kind, Alert.severity, Alert.state)).all()
        counts = {(device_id, kind, severity, state): n for device_id, kind, severity, state, n in rows}
        for device_id, name in names.items():
            for kind in ALERT_KINDS:
                for severity in SEVERITIES:
                    for state in OPEN_ALERT_STATES:
                        family.add_metric([str(device_id), name, kind, severity, state],
                                          float(counts.get((device_id, kind, severity, state), 0)))
        return family
