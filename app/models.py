"""Every table, imported in one place so that ``Base.metadata`` is complete (Alembic, tests)."""

from app.database import Base
from app.devices.models import Device
from app.ingest.models import Checkpoint, Reading
from app.monitoring.models import Prediction, StepSizeSnapshot

__all__ = ["Base", "Device", "Reading", "Checkpoint", "Prediction", "StepSizeSnapshot"]
