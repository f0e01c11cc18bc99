from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field

from app.alerts.models import MATCHER_NAMES, STATES
from engine.alerting import ALERT_KINDS, SEVERITIES

# Literal of a tuple is the Literal of its members: the kinds and severities are
# engine.alerting's, the states the table's.
AlertKind = Literal[ALERT_KINDS]
AlertSeverity = Literal[SEVERITIES]
AlertState = Literal[STATES]
AlertSort = Literal["started_at", "last_seen_at", "severity", "statistic", "id"]


class Alert(BaseModel):
    """One alert, from when its condition started until it cleared."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    device_id: int
    kind: AlertKind = Field(description="What the detectors saw. Step sizes: rising (stuck-like), falling "
                                        "(broken or noise-like). Prediction-error residuals: biased (drifting or "
                                        "biased), noisy (noisy or broken), flat (residuals too quiet: stuck). "
                                        "Readings: stuck (a reading constant), missing (a sensor not reporting), "
                                        "out_of_range (readings beyond the registered range). no_data: the device "
                                        "went silent.")
    severity: AlertSeverity = Field(description="The highest severity seen while the alert was open.")
    state: AlertState
    sensors: list[str] = Field(description="The implicated sensors, sorted; empty for no_data.")
    sensors_key: str
    statistic: float = Field(description="The detector's statistic at the last observation "
                                         "(no_data: seconds of silence when raised).")
    threshold: float
    p_value: float | None
    baseline_version: int | None
    started_t: float = Field(description="Device time the condition was first observed.")
    last_seen_t: float = Field(description="Device time the condition was last observed.")
    resolved_t: float | None = Field(description="Device time the alert resolved.")
    started_at: datetime
    last_seen_at: datetime
    fired_at: datetime | None
    resolved_at: datetime | None
    acknowledged_at: datetime | None
    acknowledged_by: str | None = Field(None, description="The name of the API token that acknowledged it.")
    acknowledge_comment: str | None = Field(None, description="The comment given when acknowledging.")
    summary: str
    evidence: str | None = Field(None, description="What the detector saw, in an operator's words (e.g. "
                                 "'reading constant for 180 s', 'noise 12x its healthy level'): the latest while "
                                 "the alert was open; null when the detector gives none.")
    silenced: bool = Field(False, description="A silence active now matches the alert.")
    silenced_by: list[int] = Field(default_factory=list, description="The ids of the active silences matching it.")


class AcknowledgeRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    comment: str | None = Field(None, max_length=500, pattern=r"^[^\x00]*$",
                                description="Why, or what is being done (optional).")


class AlertsPage(BaseModel):
    total: int = Field(description="Alerts matching the filters, over all pages.")
    items: list[Alert]
    limit: int
    offset: int


class SeverityCounts(BaseModel):
    warning: int = 0
    critical: int = 0


class AlertCounts(BaseModel):
    pending: int = 0
    firing: int = 0
    resolved: int = 0
    acknowledged_open: int = Field(0, description="Open (pending or firing) alerts already acknowledged.")
    by_severity: SeverityCounts = Field(default_factory=SeverityCounts, description="Open alerts by severity.")


MatcherName = Literal[MATCHER_NAMES]
SilenceState = Literal["pending", "active", "expired"]


class Matcher(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: MatcherName = Field(description="The alert label matched: device (its name), device_id, sensor "
                                          "(matches if any of the alert's sensors does), kind, severity.")
    value: str = Field(max_length=200, pattern=r"^[^\x00]*$",
                       description="Equal to the label, or with is_regex a Python regular expression that must "
                                   "match the whole label (anchored, as Alertmanager's).")
    is_regex: bool = False


class SilenceCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    matchers: list[Matcher] = Field(min_length=1, max_length=20,
                                    description="An alert is silenced when EVERY matcher matches it.")
    starts_at: AwareDatetime | None = Field(None, description="Default: now.")
    ends_at: AwareDatetime = Field(description="After starts_at (and after now).")
    comment: str = Field("", max_length=500, pattern=r"^[^\x00]*$")


class SilenceRead(BaseModel):
    id: int
    matchers: list[Matcher]
    starts_at: datetime
    ends_at: datetime
    comment: str
    created_by: str = Field(description="The name of the API token that created it.")
    created_at: datetime
    state: SilenceState = Field(description="pending: starts later; active: now within [starts_at, ends_at); "
                                            "expired: ended (or expired by DELETE).")
