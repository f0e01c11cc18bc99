"""The alert lifecycle as pure computation: conditions in, state changes out, in device time.

A detector condition that holds opens an alert (``pending``); it becomes ``firing`` once it
has held for ``pending_seconds`` of device time, and ``resolved`` once it has been absent
for ``resolve_seconds`` of device time (a pending alert that clears never fires). Device
time, the readings' ``t``, decides, so that a learner replaying its log after a crash takes
the same decisions again: an observation at or before the device time an alert already
covers changes nothing (replay is idempotent).

:func:`plan_changes` is the one place these rules live. The service applies its changes to
the ``alerts`` table (``app.alerts.service.observe_conditions``); :class:`AlertBook` applies
them in memory (the detection benchmark, ``hordewatch calibrate``). A test streams one
recording through both and gets the same transitions.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

__all__ = ["ALERT_KINDS", "SEVERITIES", "SEVERITY_RANK", "Condition", "OpenAlert", "Change", "Transition",
           "AlertBook", "sensors_key", "strongest_conditions", "plan_changes"]

#: Every alert kind: the step-size detector's (``rising``: step sizes rising, stuck-like;
#: ``falling``: noise-like), the TD-error residuals' (``biased``: drifting/biased; ``noisy``:
#: noisy/broken; ``flat``: flat/stuck prediction error), the reading checks' (``stuck``: a reading
#: constant for too long; ``missing``: a sensor not reporting; ``out_of_range``: a reading outside
#: its registered range) and the service's ``no_data`` (no readings at all).
ALERT_KINDS = ("rising", "falling", "biased", "noisy", "flat", "stuck", "missing", "out_of_range", "no_data")
SEVERITIES = ("warning", "critical")
SEVERITY_RANK = {"warning": 1, "critical": 2}
#: Longest sensors key stored as the plain joined names (longer: "sha256:<hex>" of them).
SENSORS_KEY_MAX_CHARS = 600

AlertKey = tuple[str, str]  # (kind, sensors key)


@dataclass(frozen=True)
class Condition:
    """What a detector says holds now, for one (kind, sensors).

    ``evidence``: one line an engineer reads without knowing the detector ("Current_J2 constant
    at 0.412 for 3.2 min (longest while healthy: 40 s)"); empty when a detector gives none.
    """

    kind: str                 # one of ALERT_KINDS
    sensors: tuple[str, ...]  # sensor names implicated
    severity: str             # "warning" | "critical"
    statistic: float
    threshold: float
    p_value: float | None = None
    baseline_version: int | None = None
    evidence: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ALERT_KINDS:
            raise ValueError(f"unknown alert kind {self.kind!r}; kinds: {list(ALERT_KINDS)}")
        if self.severity not in SEVERITIES:
            raise ValueError(f"unknown severity {self.severity!r}; severities: {list(SEVERITIES)}")

    @property
    def key(self) -> AlertKey:
        return self.kind, sensors_key(self.sensors)


def sensors_key(sensors: Iterable[str]) -> str:
    """The sorted, distinct names joined by ","; over SENSORS_KEY_MAX_CHARS, "sha256:" of that."""
    joined = ",".join(sorted(set(sensors)))
    if len(joined) > SENSORS_KEY_MAX_CHARS:
        return "sha256:" + hashlib.sha256(joined.encode()).hexdigest()
    return joined


@dataclass
class OpenAlert:
    """What the lifecycle needs to know of an open (pending or firing) alert."""

    state: str
    started_t: float
    last_seen_t: float


@dataclass(frozen=True)
class Change:
    """One decision of :func:`plan_changes` for the alert of ``key``.

    ``action``: ``"open"`` (a new alert, in state ``new_state``), ``"update"`` (the open alert
    saw its condition again at a later device time; ``new_state`` "firing" when it fires now)
    or ``"resolve"``.
    """

    action: str
    key: AlertKey
    new_state: str
    old_state: str | None = None
    condition: Condition | None = None


def strongest_conditions(conditions: Iterable[Condition], kinds: Iterable[str]) -> dict[AlertKey, Condition]:
    """At most one condition per (kind, sensors): the most severe, then the largest statistic.

    Every condition's kind must be one of ``kinds``, the kinds the evaluation decides on.
    """
    kinds = set(kinds)
    unknown = kinds - set(ALERT_KINDS)
    if unknown:
        raise ValueError(f"unknown alert kinds {sorted(unknown)}; kinds: {list(ALERT_KINDS)}")
    wanted: dict[AlertKey, Condition] = {}
    for condition in conditions:
        if condition.kind not in kinds:
            raise ValueError(f"a {condition.kind!r} condition was given, but kinds is {sorted(kinds)}")
        held = wanted.get(condition.key)
        if held is None or (SEVERITY_RANK[condition.severity], condition.statistic) > (
                SEVERITY_RANK[held.severity], held.statistic):
            wanted[condition.key] = condition
    return wanted


def advance(alert: OpenAlert, device_t: float, pending_seconds: float) -> str | None:
    """The open alert's condition was seen again at ``device_t``: its new state, or None if this
    observation is not newer than what the alert has seen (a replay: nothing changes)."""
    if device_t <= alert.last_seen_t:
        return None
    if alert.state == "pending" and device_t - alert.started_t >= pending_seconds:
        return "firing"
    return alert.state


def plan_changes(open_alerts: Mapping[AlertKey, OpenAlert], wanted: Mapping[AlertKey, Condition],
                 device_t: float, pending_seconds: float, resolve_seconds: float,
                 covered_until: Callable[[AlertKey], float | None]) -> list[Change]:
    """The changes one evaluation at ``device_t`` makes to a device's alerts of the evaluated kinds.

    Parameters
    ----------
    open_alerts
        The open alerts of the kinds this evaluation decides on, by key.
    wanted
        What holds now (:func:`strongest_conditions`).
    device_t
        Device time of the evaluation (the t of the last reading it saw).
    pending_seconds, resolve_seconds
        Device time a condition must hold before its alert fires, and be absent before it
        resolves.
    covered_until
        The latest device time the closed alerts of a key already account for (None: none):
        a condition at or before it is a replay and opens nothing.

    Examples
    --------
    >>> rising = Condition("rising", ("elbow",), "warning", 9.0, 8.0)
    >>> wanted = strongest_conditions([rising], {"rising", "falling"})
    >>> [c.action + ":" + c.new_state for c in plan_changes({}, wanted, 10.0, 60.0, 120.0, lambda key: None)]
    ['open:pending']
    >>> opened = {rising.key: OpenAlert("pending", started_t=10.0, last_seen_t=10.0)}
    >>> [c.new_state for c in plan_changes(opened, wanted, 70.0, 60.0, 120.0, lambda key: None)]
    ['firing']
    >>> [c.action for c in plan_changes(opened, {}, 130.0, 60.0, 120.0, lambda key: None)]
    ['resolve']
    """
    changes: list[Change] = []
    for key, condition in wanted.items():
        alert = open_alerts.get(key)
        if alert is None:
            covered = covered_until(key)
            if covered is not None and device_t <= covered:
                continue  # a replay of what an existing alert already accounts for
            state = "firing" if pending_seconds <= 0 else "pending"
            changes.append(Change("open", key, state, None, condition))
            continue
        new_state = advance(alert, device_t, pending_seconds)
        if new_state is not None:
            changes.append(Change("update", key, new_state, alert.state, condition))
    for key, alert in open_alerts.items():
        if key not in wanted and device_t - alert.last_seen_t >= resolve_seconds:
            changes.append(Change("resolve", key, "resolved", alert.state))
    return changes


@dataclass(frozen=True)
class Transition:
    """An alert changing state (``old_state`` None: just opened), in device time."""

    kind: str
    sensors: tuple[str, ...]
    old_state: str | None
    new_state: str
    device_t: float
    statistic: float


@dataclass
class _HeldAlert:
    alert: OpenAlert
    sensors: tuple[str, ...]
    statistic: float


@dataclass
class AlertBook:
    """One device's alerts in memory, under the same lifecycle as the service's table.

    Examples
    --------
    >>> book = AlertBook(pending_seconds=60.0, resolve_seconds=120.0)
    >>> stuck = Condition("rising", ("elbow",), "warning", 9.0, 8.0)
    >>> for t in (0.0, 30.0, 60.0):
    ...     changes = book.observe([stuck], {"rising", "falling"}, t)
    >>> [(c.old_state, c.new_state) for c in changes], sorted(book.states().values())
    ([('pending', 'firing')], ['firing'])
    >>> [c.new_state for c in book.observe([], {"rising", "falling"}, 180.0)]
    ['resolved']
    """

    pending_seconds: float
    resolve_seconds: float
    open: dict[AlertKey, _HeldAlert] = field(default_factory=dict)
    covered: dict[AlertKey, float] = field(default_factory=dict)
    transitions: list[Transition] = field(default_factory=list)

    def observe(self, conditions: Iterable[Condition], kinds: Iterable[str], device_t: float) -> list[Transition]:
        """One evaluation; returns (and records) the transitions it made."""
        kinds = set(kinds)
        wanted = strongest_conditions(conditions, kinds)
        decided = {key: held.alert for key, held in self.open.items() if key[0] in kinds}
        made = []
        for change in plan_changes(decided, wanted, device_t, self.pending_seconds, self.resolve_seconds,
                                   self.covered.get):
            if change.action == "open":
                self.open[change.key] = _HeldAlert(OpenAlert(change.new_state, device_t, device_t),
                                                   tuple(sorted(set(change.condition.sensors))),
                                                   float(change.condition.statistic))
                made.append(self._transition(change, device_t))
            elif change.action == "update":
                held = self.open[change.key]
                held.alert.last_seen_t, held.statistic = device_t, float(change.condition.statistic)
                if change.new_state != held.alert.state:
                    held.alert.state = change.new_state
                    made.append(self._transition(change, device_t))
            else:
                made.append(self._transition(change, device_t))
                del self.open[change.key]
                self.covered[change.key] = device_t
        self.transitions.extend(made)
        return made

    def _transition(self, change: Change, device_t: float) -> Transition:
        held = self.open[change.key]
        return Transition(change.key[0], held.sensors, change.old_state, change.new_state, device_t, held.statistic)

    def states(self) -> dict[AlertKey, str]:
        """The open alerts' states by key."""
        return {key: held.alert.state for key, held in self.open.items()}
