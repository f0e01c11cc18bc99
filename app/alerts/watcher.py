"""The no-data watcher: a thread that raises a no_data alert for a device gone silent.

Silence is wall-clock time: the readings log's ``received_at`` (the server's clock when a
reading arrived), never the device's own ``t``. A device that has never streamed is not
silent; one whose last reading arrived ``no_data_seconds`` ago is. After a server start the
silence is counted from the start, so that devices get the time to reconnect. The alert
resolves as soon as a reading received after it was raised is in the log.
"""

from __future__ import annotations

import logging
import threading
from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.models import OPEN_STATES, Alert
from app.alerts.service import AlertTransition, clear_no_data, raise_no_data
from app.alerts.webhooks import WebhookNotifier
from app.database import utc_now
from app.devices.models import Device
from app.ingest.models import Reading

log = logging.getLogger("hordewatch.alerts")


def last_readings(session: Session) -> list[tuple[int, float, datetime]]:
    """(device id, t, received_at) of every device's newest reading by seq, in device order; a
    device that never streamed (or whose readings were all pruned) is absent.

    One query for the fleet, not one per device (at 400 devices those held the server's GIL for
    about 0.1 s every check): per device, the top of the primary key's index (``max(seq)`` where
    ``device_id`` is given: an index lookup on SQLite and Postgres alike, never a scan of the log),
    then the row it names.
    """
    newest_seq = (select(func.max(Reading.seq)).where(Reading.device_id == Device.id)
                  .correlate(Device).scalar_subquery())
    return [tuple(row) for row in session.execute(
        select(Device.id, Reading.t, Reading.received_at)
        .join(Reading, (Reading.device_id == Device.id) & (Reading.seq == newest_seq))
        .order_by(Device.id))]


def check_no_data(session: Session, now: datetime, no_data_seconds: float,
                  watching_since: datetime) -> list[AlertTransition]:
    """Raise and clear no_data alerts of every device as of ``now``; flush, do not commit."""
    open_since = dict(session.execute(
        select(Alert.device_id, Alert.started_at).where(Alert.kind == "no_data", Alert.state.in_(OPEN_STATES))).all())
    transitions = []
    for device_id, last_t, last_received_at in last_readings(session):
        if device_id in open_since:
            if last_received_at > open_since[device_id]:
                transition = clear_no_data(session, device_id, now, last_t)
                if transition is not None:
                    transitions.append(transition)
            continue
        silent_for = (now - max(last_received_at, watching_since)).total_seconds()
        if silent_for >= no_data_seconds:
            transition = raise_no_data(session, device_id, now, (now - last_received_at).total_seconds(),
                                       no_data_seconds, last_t)
            if transition is not None:
                transitions.append(transition)
    return transitions


class NoDataWatcher:
    """Runs ``check_no_data`` every ``check_seconds`` and notifies what changed."""

    def __init__(self, session_factory: sessionmaker[Session], notifier: WebhookNotifier,
                 no_data_seconds: float, check_seconds: float):
        self.session_factory = session_factory
        self.notifier = notifier
        self.no_data_seconds = no_data_seconds
        self.check_seconds = check_seconds
        self.watching_since: datetime | None = None
        self.last_error: str | None = None
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="no-data-watcher", daemon=True)

    def start(self) -> None:
        self.watching_since = utc_now()
        self._thread.start()

    def stop(self) -> None:
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join()

    def check(self) -> list[AlertTransition]:
        with self.session_factory() as session:
            transitions = check_no_data(session, utc_now(), self.no_data_seconds, self.watching_since)
            session.commit()
        self.notifier.notify(transitions)
        return transitions

    def _run(self) -> None:
        while not self._stopping.wait(self.check_seconds):
            try:
                self.check()
                self.last_error = None
            except Exception as error:  # the database may be away for a while: try again next time
                if self.last_error is None:
                    log.warning("no-data check failed: %s", error)
                self.last_error = f"{type(error).__name__}: {error}"
