"""What a running server holds besides its routes: the database, the log writer, the learners.

Only the routers and :mod:`app.deps` see the :class:`Runtime`; the services take the parts
they need (a session factory, the settings, the learner pool, the ingest hub).
"""

from __future__ import annotations

import gc
import logging
import sys

from sqlalchemy import select

from app.alerts.silences import SilenceFilter, UnsilencedFiringAlerts
from app.alerts.watcher import NoDataWatcher
from app.alerts.webhooks import WebhookNotifier
from app.config import Settings
from app.database import make_engine, make_session_factory
from app.devices.models import Device
from app.fleet.service import notify_devices_changed
from app.ingest.service import IngestHub, ReadingLogWriter
from app.learning.pool import LearnerPool, warm_up_engine
from app.migrations import current_revision, head_revision
from app.ops.metrics import StateCollector
from app.ops.stages import StageCollector, start_dump_from_environment

log = logging.getLogger("hordewatch")


class SchemaNotCurrent(RuntimeError):
    pass


def resolve_admin_token(settings: Settings) -> str | None:
    if settings.admin_token is not None:
        return settings.admin_token.get_secret_value()
    if settings.admin_token_file.is_file():
        return settings.admin_token_file.read_text().strip() or None
    return None


class Runtime:
    def __init__(self, settings: Settings):
        self.settings = settings
        self.admin_token = resolve_admin_token(settings)
        self.viewer_token = settings.viewer_token.get_secret_value() if settings.viewer_token else None
        self.engine = make_engine(settings)
        self.session_factory = make_session_factory(self.engine)
        # Alert notifications: learners and the no-data watcher hand transitions to the silence
        # filter, which drops those of silenced alerts and passes the rest to notifier.notify(...),
        # which only queues them (own thread per webhook receiver). The notifier's repeats read
        # the firing alerts without the silenced ones.
        self.notifier = WebhookNotifier.from_settings(settings)
        self.silence_filter = SilenceFilter(self.session_factory, self.notifier)
        if self.notifier.firing_alerts is not None:
            self.notifier.firing_alerts = UnsilencedFiringAlerts(settings)
        self.no_data_watcher = NoDataWatcher(self.session_factory, self.silence_filter, settings.no_data_seconds,
                                             settings.no_data_check_seconds)
        self.learners = LearnerPool(settings, self.session_factory, on_alert_transitions=self.silence_filter.notify)
        self.log_writer = ReadingLogWriter(self.session_factory, settings.log_write_batch,
                                           on_committed=self.learners.notify,
                                           gather_seconds=settings.log_gather_seconds)
        self.ingest = IngestHub(self.session_factory, self.log_writer)
        self.ingest.metrics.collect_state(StateCollector(
            self.session_factory, self.learners.all, self._stored_top,
            silenced_total=lambda: self.silence_filter.silenced_total))
        self.ingest.metrics.registry.register(StageCollector())

    def start(self) -> None:
        # Learner threads run numpy in many short GIL-releasing calls; with Python's default
        # 5 ms switch interval the event loop and the log writer, which need the GIL back
        # after every socket or database call, queue behind them and acks wait. A shorter
        # interval hands the GIL back to them sooner.
        sys.setswitchinterval(self.settings.gil_switch_interval_s)
        found, head = current_revision(self.engine), head_revision()
        if found != head:
            raise SchemaNotCurrent(
                f"database schema is at revision {found}, the code needs {head}: run `hordewatch migrate`"
            )
        self.notifier.start()
        self.log_writer.start()
        start_dump_from_environment("server")  # the benchmarks' per-stage costs (nothing unless asked)
        if self.external_learners:
            # `hordewatch worker` processes learn, holding leases (app.fleet); this server only
            # stores and serves, and its learner pool stays empty.
            self.no_data_watcher.start()
            log.info("started without learners (HORDEWATCH_LEARNERS=external): workers learn; %d start-up "
                     "objects frozen out of the collector's walks", gc.get_freeze_count())
            return
        warm_up_engine()
        with self.session_factory() as session:
            devices = session.scalars(select(Device).order_by(Device.id)).all()
        for device in devices:
            self.start_learner(device)
        self.no_data_watcher.start()
        log.info("started: %d device learners; %d start-up objects frozen out of the collector's walks",
                 len(devices), gc.get_freeze_count())

    @property
    def external_learners(self) -> bool:
        return self.settings.learners == "external"

    def start_learner(self, device: Device) -> None:
        """Start a device's learner (the same as ``self.learners.start_device(device)``); with
        external learners, wake the workers instead (Postgres NOTIFY; they poll anyway)."""
        if self.external_learners:
            try:
                with self.session_factory() as session:
                    notify_devices_changed(session)
                    session.commit()
            except Exception as error:  # only a wake-up: the workers' next poll finds the device
                log.warning("could not notify the workers of device %s: %s", device.id, error)
            return
        self.learners.start_device(device)

    def _stored_top(self, device_id: int) -> int | None:
        state = self.ingest.peek(device_id)
        return state.last_stored_seq if state is not None else None

    def stop(self) -> None:
        # Learners last-learn and checkpoint after the writer has stored what was accepted.
        self.no_data_watcher.stop()
        self.log_writer.stop()
        self.learners.stop_all()
        self.notifier.stop()  # after the learners: their last transitions are still sent
        self.engine.dispose()
