"""Checkpoints: a learner's exact saved form, their rows, and the pruning they allow.

A checkpoint's ``state`` is the ``np.savez`` of the Horde's ``state_dict`` arrays, plus
``last_active`` (the last reading's features, absent before the first reading) and
``learned_seq`` (-1 before the first); ``state_sha256`` is
:func:`engine.pipeline.state_digest` of the Horde's state and ``last_active``, so that the
digest a restored learner reports is the one the running learner had.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from datetime import timedelta

import numpy as np
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session, sessionmaker

from app.database import utc_now
from app.ingest.models import Reading
from app.learning.models import Checkpoint
from app.learning.schemas import CheckpointRead
from app.monitoring import service as monitoring
from engine.pipeline import LAST_ACTIVE_KEY, HordePipeline, state_digest

#: The checkpoint entry that is not the pipeline's: the seq of the last reading learned.
LEARNED_SEQ_KEY = "learned_seq"


@dataclass
class CheckpointInfo:
    id: int
    seq: int
    steps: int
    state_sha256: str
    size_bytes: int


def encode_state(pipeline: HordePipeline, learned_seq: int | None) -> tuple[bytes, str]:
    """The ``np.savez`` bytes of the pipeline's learning state after ``learned_seq``, and its digest."""
    state = pipeline.horde.state_dict()
    arrays = {key: np.asarray(value) for key, value in state.items()}
    if pipeline.last_active is not None:
        arrays[LAST_ACTIVE_KEY] = pipeline.last_active
    arrays[LEARNED_SEQ_KEY] = np.asarray(-1 if learned_seq is None else learned_seq)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue(), state_digest(state, pipeline.last_active)


def restore_state(pipeline: HordePipeline, blob: bytes, expected_digest: str) -> int | None:
    """Load a checkpoint's learning state into a fresh ``pipeline``; returns the learned seq.

    Raises ValueError if the loaded state's digest is not the stored one (the pipeline is
    then to be discarded)."""
    with np.load(io.BytesIO(blob), allow_pickle=False) as saved:
        arrays = {key: saved[key] for key in saved.files}
    learned_seq = int(arrays.pop(LEARNED_SEQ_KEY))
    last_active = arrays.pop(LAST_ACTIVE_KEY, None)
    pipeline.load_learning_state(arrays, last_active)
    found = pipeline.digest()
    if found != expected_digest:
        raise ValueError(f"checkpoint digest mismatch: stored {expected_digest}, loaded {found}")
    return None if learned_seq < 0 else learned_seq


def newest_checkpoint(session: Session, device_id: int) -> Checkpoint | None:
    return session.scalars(select(Checkpoint).where(Checkpoint.device_id == device_id)
                           .order_by(Checkpoint.seq.desc()).limit(1)).first()


def save_checkpoint(session_factory: sessionmaker[Session], device_id: int, seq: int, steps: int, blob: bytes,
                    digest: str, detector_state: dict, kept: int) -> CheckpointInfo:
    """Store a checkpoint and keep only the device's ``kept`` newest."""
    with session_factory() as session:
        checkpoint = Checkpoint(device_id=device_id, seq=seq, steps=steps, state=blob, state_sha256=digest,
                                detector_state=detector_state, created_at=utc_now())
        session.add(checkpoint)
        session.flush()
        newest = select(Checkpoint.id).where(Checkpoint.device_id == device_id) \
            .order_by(Checkpoint.seq.desc(), Checkpoint.id.desc()).limit(kept)
        session.execute(delete(Checkpoint).where(Checkpoint.device_id == device_id,
                                                 Checkpoint.id.not_in(newest.scalar_subquery())))
        session.commit()
        return CheckpointInfo(checkpoint.id, seq, steps, digest, len(blob))


def list_checkpoints(session: Session, device_id: int) -> list[CheckpointRead]:
    rows = session.execute(
        select(Checkpoint.id, Checkpoint.seq, Checkpoint.steps, Checkpoint.state_sha256, Checkpoint.created_at,
               func.length(Checkpoint.state).label("size_bytes"))
        .where(Checkpoint.device_id == device_id).order_by(Checkpoint.seq.desc())
    ).all()
    return [CheckpointRead(**row._mapping) for row in rows]


def prune_readings(session_factory: sessionmaker[Session], device_id: int, retention_seconds: float) -> int:
    """Delete readings older than the retention window and covered by the oldest kept checkpoint.

    The oldest, not the newest: should the newest checkpoint fail to load, the one before it
    still has every reading it needs. Predictions go with their readings.
    """
    with session_factory() as session:
        covered = session.scalar(select(func.min(Checkpoint.seq)).where(Checkpoint.device_id == device_id))
        if covered is None:
            return 0
        cutoff = utc_now() - timedelta(seconds=retention_seconds)
        pruned = session.execute(delete(Reading).where(
            Reading.device_id == device_id, Reading.seq <= covered, Reading.received_at < cutoff)).rowcount
        first_kept = session.scalar(select(func.min(Reading.seq)).where(Reading.device_id == device_id))
        monitoring.prune_predictions(session, device_id, covered,
                                     first_kept if first_kept is not None else covered + 1)
        session.commit()
        return pruned
