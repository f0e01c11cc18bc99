"""Silences: Alertmanager-style maintenance windows that mark alerts silenced and mute their
webhook notifications.

A silence has matchers (``{"name", "value", "is_regex"}`` on the labels ``device`` (the
device's name), ``device_id``, ``sensor``, ``kind``, ``severity``), a start and an end. It is
*active* while ``starts_at <= now < ends_at``. An alert matches a silence when every matcher
matches it; a ``sensor`` matcher matches if any of the alert's sensors matches (a no_data
alert, with no sensors, never matches a sensor matcher). A regex must match the whole label.

Silenced now: REST alerts and the dashboard feed carry ``silenced`` and ``silenced_by`` (the
ids of the active silences matching), computed when read, against the silences active then.
Notifications: :class:`SilenceFilter` sits between the learners / the no-data watcher and the
webhook notifier and drops the transitions of alerts silenced at that moment (firing and
resolved alike), counting them; :class:`UnsilencedFiringAlerts` gives the notifier's repeat
thread only the firing alerts not silenced, so repeats skip them too (once a silence ends, the
next look notifies the alert again, as Alertmanager does). If the silences cannot be read, the
notification is sent (a missed silence is better than a missed alert).
"""

from __future__ import annotations

import functools
import logging
import re
import threading
from collections.abc import Iterable
from datetime import datetime, timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.alerts.models import Silence
from app.alerts.schemas import Alert as AlertRead
from app.alerts.schemas import SilenceCreate, SilenceRead
from app.alerts.service import MAX_ID, AlertTransition
from app.alerts.webhooks import FiringAlerts, notified
from app.database import utc_now
from app.devices.models import Device
from app.errors import Invalid, NotFound

log = logging.getLogger("hordewatch.alerts.silences")


# ----------------------------------------------------------------------- matching
def alert_labels(device_id: int, device_name: str, kind: str, severity: str, sensors: Iterable[str]) -> dict:
    """What matchers are matched against: one value per label, ``sensor`` a list."""
    return {"device": device_name, "device_id": str(device_id), "kind": kind, "severity": severity,
            "sensor": list(sensors)}


@functools.lru_cache(maxsize=1024)
def _pattern(value: str) -> re.Pattern:
    return re.compile(value)


def _risky(items, in_repeat: bool = False) -> str | None:
    """Why a parsed pattern could backtrack exponentially, or None. Matching runs in the
    learners' and the notifier's threads with no timeout, so the constructs behind
    catastrophic backtracking are refused: a repetition inside an unbounded repetition
    (``(a+)+``, ``(.*)*``), an alternation inside one (``(a|aa)*``), and backreferences."""
    for op, av in items:
        name = str(op)
        if name in ("MAX_REPEAT", "MIN_REPEAT", "POSSESSIVE_REPEAT"):
            low, high, sub = av
            if in_repeat and high > 1:
                return "a repetition inside a repetition"
            why = _risky(sub, in_repeat or high > 1)
            if why:
                return why
        elif name == "BRANCH":
            if in_repeat:
                return "an alternation inside a repetition"
            for branch in av[1]:
                why = _risky(branch, in_repeat)
                if why:
                    return why
        elif name in ("GROUPREF", "GROUPREF_EXISTS"):
            return "a backreference"
        elif name == "SUBPATTERN":
            why = _risky(av[3], in_repeat)
            if why:
                return why
        elif name in ("ASSERT", "ASSERT_NOT", "ATOMIC_GROUP"):
            why = _risky(av[1] if name != "ATOMIC_GROUP" else av, in_repeat)
            if why:
                return why
    return None


#: Even unnested, k unbounded repetitions can take (label length)^k steps on a near miss.
MAX_UNBOUNDED_REPEATS = 3


def _unbounded_repeats(items) -> int:
    count = 0
    for op, av in items:
        if str(op) in ("MAX_REPEAT", "MIN_REPEAT", "POSSESSIVE_REPEAT"):
            count += (av[1] == re._constants.MAXREPEAT) + _unbounded_repeats(av[2])
        elif str(op) == "SUBPATTERN":
            count += _unbounded_repeats(av[3])
        elif str(op) == "BRANCH":
            count += sum(_unbounded_repeats(branch) for branch in av[1])
        elif str(op) in ("ASSERT", "ASSERT_NOT"):
            count += _unbounded_repeats(av[1])
        elif str(op) == "ATOMIC_GROUP":
            count += _unbounded_repeats(av)
    return count


def check_pattern(value: str) -> str | None:
    """Why ``value`` is refused as a matcher's regex, or None."""
    try:
        _pattern(value)
        parsed = re._parser.parse(value)
    except re.error as error:
        return f"not a regular expression: {error}"
    why = _risky(parsed.data)
    if why is None and _unbounded_repeats(parsed.data) > MAX_UNBOUNDED_REPEATS:
        why = f"more than {MAX_UNBOUNDED_REPEATS} unbounded repetitions (* + {{n,}})"
    return f"{why} could make matching very slow (catastrophic backtracking): not allowed in a silence" if why else None


def _matches_value(matcher: dict, value: str) -> bool:
    if matcher.get("is_regex"):
        return _pattern(matcher["value"]).fullmatch(value) is not None
    return value == matcher["value"]


def matches(matchers: list[dict], labels: dict) -> bool:
    """Every matcher matches (a ``sensor`` matcher: any of the sensors)."""
    for matcher in matchers:
        label = labels[matcher["name"]]
        values = label if isinstance(label, list) else [label]
        if not any(_matches_value(matcher, value) for value in values):
            return False
    return True


def silence_state(silence: Silence, now: datetime) -> str:
    if now < silence.starts_at:
        return "pending"
    return "active" if now < silence.ends_at else "expired"


def active_silences(session: Session, now: datetime | None = None) -> list[Silence]:
    now = now or utc_now()
    return list(session.scalars(select(Silence).where(Silence.starts_at <= now, Silence.ends_at > now)
                                .order_by(Silence.id)))


def silenced_by(labels: dict, silences: list[Silence]) -> list[int]:
    """The ids of the silences (of those given) that match these labels."""
    return [silence.id for silence in silences if matches(silence.matchers, labels)]


def mark_silenced(session: Session, alerts: list[AlertRead], now: datetime | None = None) -> list[AlertRead]:
    """Set ``silenced``/``silenced_by`` of these alerts against the silences active now (in place)."""
    silences = active_silences(session, now) if alerts else []
    if not silences:
        for alert in alerts:
            alert.silenced, alert.silenced_by = False, []
        return alerts
    ids = sorted({alert.device_id for alert in alerts})
    names = dict(session.execute(select(Device.id, Device.name).where(Device.id.in_(ids))).all())
    for alert in alerts:
        labels = alert_labels(alert.device_id, names.get(alert.device_id, ""), alert.kind, alert.severity,
                              alert.sensors)
        alert.silenced_by = silenced_by(labels, silences)
        alert.silenced = bool(alert.silenced_by)
    return alerts


def transition_labels(transition: AlertTransition) -> dict:
    return alert_labels(transition.device_id, transition.device_name, transition.kind, transition.severity,
                        transition.sensors)


# -------------------------------------------------------------------- REST services
def _read(silence: Silence, now: datetime) -> SilenceRead:
    return SilenceRead(id=silence.id, matchers=silence.matchers, starts_at=silence.starts_at,
                       ends_at=silence.ends_at, comment=silence.comment, created_by=silence.created_by,
                       created_at=silence.created_at, state=silence_state(silence, now))


def _invalid(loc: tuple, message: str, value) -> Invalid:
    return Invalid([{"type": "value_error", "loc": ("body", *loc), "msg": message,
                                    "input": value}])


def create_silence(session: Session, request: SilenceCreate, created_by: str,
                   now: datetime | None = None) -> SilenceRead:
    now = now or utc_now()
    for index, matcher in enumerate(request.matchers):
        why = check_pattern(matcher.value) if matcher.is_regex else None
        if why:
            raise _invalid(("matchers", index, "value"), why, matcher.value)
    starts_at = request.starts_at or now
    for name, moment in (("starts_at", starts_at), ("ends_at", request.ends_at)):
        if moment.year < 1971 or moment.year > 9998:
            raise _invalid((name,), f"{name} is out of the supported range of dates", moment.isoformat())
    if request.ends_at <= starts_at:
        raise _invalid(("ends_at",), "ends_at must be after starts_at", request.ends_at.isoformat())
    if request.ends_at <= now:
        raise _invalid(("ends_at",), "ends_at must be in the future", request.ends_at.isoformat())
    silence = Silence(matchers=[matcher.model_dump() for matcher in request.matchers], starts_at=starts_at,
                      ends_at=request.ends_at, comment=request.comment, created_by=created_by, created_at=now)
    session.add(silence)
    session.commit()
    return _read(silence, now)


def list_silences(session: Session, state: str | None = None, now: datetime | None = None) -> list[SilenceRead]:
    """Silences, newest first; ``state`` keeps only pending, active or expired ones."""
    now = now or utc_now()
    query = select(Silence)
    if state == "pending":
        query = query.where(Silence.starts_at > now)
    elif state == "active":
        query = query.where(Silence.starts_at <= now, Silence.ends_at > now)
    elif state == "expired":
        query = query.where(Silence.ends_at <= now)
    return [_read(silence, now) for silence in session.scalars(query.order_by(Silence.id.desc()))]


def _get(session: Session, silence_id: int) -> Silence:
    silence = session.get(Silence, silence_id) if 0 < silence_id <= MAX_ID else None
    if silence is None:
        raise NotFound(f"no silence with id {silence_id}")
    return silence


def get_silence(session: Session, silence_id: int, now: datetime | None = None) -> SilenceRead:
    return _read(_get(session, silence_id), now or utc_now())


def expire_silence(session: Session, silence_id: int, now: datetime | None = None) -> SilenceRead:
    """End the silence now (an expired one is unchanged). A pending one's start moves to just
    before now, so that the row keeps ends_at > starts_at."""
    now = now or utc_now()
    silence = _get(session, silence_id)
    if silence.ends_at > now:
        silence.starts_at = min(silence.starts_at, now - timedelta(microseconds=1))
        silence.ends_at = now
        session.commit()
    return _read(silence, now)


# ---------------------------------------------------------------- notifications
class SilenceFilter:
    """What the learners and the no-data watcher hand transitions to: it drops those of
    silenced alerts and passes the rest to ``notifier.notify``.

    ``silenced_total``: notifications not sent because of a silence (transitions and repeats).
    """

    def __init__(self, session_factory: sessionmaker[Session], notifier):
        self.session_factory = session_factory
        self.notifier = notifier
        self._lock = threading.Lock()
        self.silenced_total = 0

    def count(self, n: int = 1) -> None:
        with self._lock:
            self.silenced_total += n

    def _silences(self) -> list[Silence] | None:
        try:
            with self.session_factory() as session:
                return active_silences(session)
        except Exception as error:  # fail open: notify rather than lose an alert
            log.warning("silences not read, notifying anyway: %s", type(error).__name__)
            return None

    def should_send(self, transition: AlertTransition) -> bool:
        """False if a silence active now matches the transition's alert (for a notifier's own
        sends, e.g. its repeats)."""
        silences = self._silences()
        if silences and silenced_by(transition_labels(transition), silences):
            self.count()
            return False
        return True

    def notify(self, transitions: Iterable[AlertTransition]) -> None:
        transitions = list(transitions)
        firing, resolved = notified(transitions)
        sent = {id(transition) for transition in firing + resolved}
        if not sent:
            self.notifier.notify(transitions)  # nothing a receiver would hear of: no query
            return
        silences = self._silences()
        if not silences:
            self.notifier.notify(transitions)
            return
        kept = []
        for transition in transitions:
            if id(transition) in sent and silenced_by(transition_labels(transition), silences):
                self.count()
                continue
            kept.append(transition)
        self.notifier.notify(kept)


class UnsilencedFiringAlerts(FiringAlerts):
    """The notifier's source of firing alerts for repeats, without the silenced ones (not
    counted in ``silenced_total``: they are looked at every few seconds, not due each time).
    A FiringAlerts, so that the notifier closes it at stop."""

    def __call__(self) -> list[AlertTransition]:
        firing = super().__call__()
        if not firing:
            return firing
        with self._session_factory() as session:
            silences = active_silences(session)
        if not silences:
            return firing
        return [transition for transition in firing if not silenced_by(transition_labels(transition), silences)]
