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
from app.ingest.models import Reading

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
    """Learner work, per-device lag and open alerts, read when scraped.

    ``learners()`` gives every learner by device id (objects with ``steps_learned_total``,
    ``learn_seconds_total`` and ``learned_seq``); ``stored_top(device_id)`` the ingest side's
    newest stored seq of a device, if it knows one.
    """

    def __init__(self, session_factory: sessionmaker[Session], learners: Callable[[], dict[int, Any]],
                 stored_top: Callable[[int], int | None]):
        self.session_factory = session_factory
        self.learners = learners
        self.stored_top = stored_top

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
        alerts = self._open_alerts()
        if alerts is not None:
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

    def _open_alerts(self) -> GaugeMetricFamily | None:
        family = GaugeMetricFamily("hordewatch_alerts_open", "Open (pending or firing) alerts.",
                                   labels=["state", "severity"])
        try:
            with self.session_factory() as session:
                rows = session.execute(select(Alert.state, Alert.severity, func.count())
                                       .where(Alert.state.in_(OPEN_ALERT_STATES))
                                       .group_by(Alert.state, Alert.severity)).all()
        except Exception as error:  # a scrape must not fail over one family; /ready reports the database
            log.warning("open alerts not counted for /metrics: %s", type(error).__name__)
            return None
        counts = {(state, severity): n for state, severity, n in rows}
        for state in OPEN_ALERT_STATES:
            for severity in ("warning", "critical"):
                family.add_metric([state, severity], float(counts.get((state, severity), 0)))
        return family
