"""Every table, imported in one place so that ``Base.metadata`` is complete (Alembic, tests)."""

from app.alerts.models import Alert, Silence
from app.database import Base
from app.devices.models import Device
from app.fleet.models import LearnerRequest, Lease, Worker
from app.ingest.models import Reading
from app.learning.models import Checkpoint
from app.monitoring.models import Baseline, Prediction, StepSizeSnapshot
from app.tokens.models import ApiToken

__all__ = ["Alert", "ApiToken", "Baseline", "Base", "Device", "Reading", "Checkpoint", "LearnerRequest", "Lease",
           "Prediction", "Silence", "StepSizeSnapshot", "Worker"]
