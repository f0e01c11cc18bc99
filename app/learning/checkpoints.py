"""Checkpoints: a learner's exact saved form, full or as a delta, their rows, and the pruning they allow.

A **full** checkpoint's ``state`` is the ``np.savez`` of the Horde's ``state_dict`` arrays,
plus ``last_active`` (the last reading's features, absent before the first reading),
``learned_seq`` (-1 before the first) and the pipeline's stream state
(:data:`engine.pipeline.STREAM_KEYS`: the missing-value hold, the last learned reading's
time and the gap count; absent from checkpoints written before it existed, which restore
to a new one). A **delta** checkpoint holds only the feature rows
that changed since the checkpoint it is based on (``base_id``, full or delta), as
:meth:`engine.pipeline.HordePipeline.changed_rows` counts them (invariant 4 of
:mod:`engine.pipeline`): ``delta_rows`` (the row indices), ``delta_row_keys`` (the names of
the row arrays), each row array's rows at those indices, and every other entry whole (the
scalars, the per-GVF arrays, ``last_active``, ``learned_seq``, the stream state: a few
values per sensor). A row array is an entry
whose first dimension is the Horde's ``n_features`` (derived from the state, not listed).

Why ``np.savez`` for deltas too: it stores the float bits exactly (restores are
bit-identical), it loads without pickle (``allow_pickle=False``: a blob from the database
cannot run code), a delta is one blob in the same column and read by the same loader as a
full checkpoint, and indices plus contiguous rows apply with one fancy-indexed assignment
per array. Not compressed: learned float64 weights compress poorly and zlib would cost
more CPU per checkpoint than the bytes it saves (``bench/checkpoints.py``).

``state_sha256`` is :func:`engine.pipeline.state_digest` of the whole state (for a delta
too: the state the chain restores to), so that the digest a restored learner reports is
the one the running learner had, and a row a delta missed fails the restore instead of
being accepted.

Restore is the newest checkpoint whose chain (the delta, its base, ... back to a full) is
complete and whose result has the stored digest; an older one is tried when it is not, and
the log is replayed from whichever was restored. Pruning keeps the ``kept`` newest
restorable checkpoints and every checkpoint their chains need, and readings only up to the
oldest restorable one.

The encoding and chain logic (``encode_*``, ``decode_checkpoint``, ``apply_delta``,
``state_from_chain``, ``chain_of``, ``checkpoints_to_keep``, ``oldest_restorable_seq``) is
pure; the functions taking a session or session factory do the database I/O.
"""

from __future__ import annotations

import io
import logging
import zipfile
from dataclasses import dataclass
from datetime import timedelta
from typing import Callable, Iterable, Sequence

import numpy as np
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session, sessionmaker

from app.database import utc_now
from app.ingest.models import Reading
from app.learning.models import Checkpoint
from app.learning.schemas import CheckpointRead
from app.monitoring import service as monitoring
from engine.pipeline import LAST_ACTIVE_KEY, STREAM_KEYS, HordePipeline, state_digest

log = logging.getLogger("hordewatch.checkpoints")

#: The checkpoint entry that is not the pipeline's: the seq of the last reading learned.
LEARNED_SEQ_KEY = "learned_seq"
#: A delta's entries that are not state: the changed rows' indices and the row arrays' names.
DELTA_ROWS_KEY = "delta_rows"
DELTA_ROW_KEYS_KEY = "delta_row_keys"
FULL, DELTA = "full", "delta"
KINDS = (FULL, DELTA)


class BrokenChain(ValueError):
    """A delta's base checkpoint is not there (or not a chain back to a full checkpoint)."""


@dataclass
class CheckpointInfo:
    id: int
    seq: int
    steps: int
    state_sha256: str
    size_bytes: int
    kind: str = FULL
    base_id: int | None = None


@dataclass(frozen=True)
class EncodedCheckpoint:
    """A checkpoint's bytes before they are stored: ``rows`` is how many feature rows it holds."""

    blob: bytes
    digest: str
    kind: str
    rows: int


@dataclass(frozen=True)
class ChainPosition:
    """Where a learner's last stored (or restored) checkpoint sits: its id and the deltas
    between it and its full checkpoint (0 for a full one)."""

    checkpoint_id: int
    deltas_since_full: int


@dataclass(frozen=True)
class CheckpointMeta:
    """What the chain logic needs of a stored checkpoint (not its state)."""

    id: int
    seq: int
    kind: str
    base_id: int | None


# ------------------------------------------------------------------ pure: encoding
def row_array_keys(horde_state: dict) -> list[str] | None:
    """The entries of a Horde state indexed by feature row: first dimension ``n_features``.

    None when that test is ambiguous: with as many GVFs as features a per-GVF entry (the
    step-size scales, which change at every step) would look like a row array, so such a
    Horde is only ever checkpointed whole.
    """
    n_features = int(horde_state["n_features"])
    if n_features == int(horde_state["n_gvfs"]):
        return None
    return sorted(key for key, value in horde_state.items()
                  if np.ndim(value) >= 1 and np.shape(value)[0] == n_features)


def _common_entries(pipeline: HordePipeline, learned_seq: int | None) -> dict[str, np.ndarray]:
    entries = {}
    if pipeline.last_active is not None:
        entries[LAST_ACTIVE_KEY] = pipeline.last_active
    entries[LEARNED_SEQ_KEY] = np.asarray(-1 if learned_seq is None else learned_seq)
    entries.update(pipeline.stream_state())
    return entries


def _savez(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def encode_full(pipeline: HordePipeline, learned_seq: int | None) -> EncodedCheckpoint:
    """The whole learning state after ``learned_seq``, and its digest."""
    state = pipeline.horde.state_dict(copy=False)  # read only, under the learner's model lock
    arrays = {key: np.asarray(value) for key, value in state.items()}
    arrays.update(_common_entries(pipeline, learned_seq))
    digest = state_digest(state, pipeline.last_active, pipeline.stream_state())
    return EncodedCheckpoint(_savez(arrays), digest, FULL, int(state["n_features"]))


def encode_delta(pipeline: HordePipeline, learned_seq: int | None, rows: np.ndarray) -> EncodedCheckpoint:
    """The rows ``rows`` of every row array and every other entry whole; the digest is the
    whole state's (what applying this delta to its base must give).

    ``rows`` must hold every row that differs from the base (the pipeline's
    :meth:`~engine.pipeline.HordePipeline.changed_rows`); raises ValueError where the state
    has no unambiguous row arrays (:func:`row_array_keys`).
    """
    state = pipeline.horde.state_dict(copy=False)  # read only, under the learner's model lock
    row_keys = row_array_keys(state)
    if row_keys is None:
        raise ValueError("this Horde's state has no unambiguous row arrays (as many GVFs as features)")
    rows = np.asarray(rows, dtype=np.int64)
    arrays = {key: (np.asarray(value)[rows] if key in row_keys else np.asarray(value))
              for key, value in state.items()}
    arrays[DELTA_ROWS_KEY] = rows
    arrays[DELTA_ROW_KEYS_KEY] = np.array(row_keys, dtype=str)
    arrays.update(_common_entries(pipeline, learned_seq))
    digest = state_digest(state, pipeline.last_active, pipeline.stream_state())
    return EncodedCheckpoint(_savez(arrays), digest, DELTA, int(rows.size))


def encode_state(pipeline: HordePipeline, learned_seq: int | None) -> tuple[bytes, str]:
    """The ``np.savez`` bytes of the whole learning state after ``learned_seq``, and its digest."""
    encoded = encode_full(pipeline, learned_seq)
    return encoded.blob, encoded.digest


def choose_kind(pipeline: HordePipeline, base: ChainPosition | None,
                full_every: int) -> tuple[str, np.ndarray | None]:
    """Full or delta for the next checkpoint, and the rows a delta would hold.

    Full when ``full_every`` is 1, when there is no base to build on (the first checkpoint,
    a restart from an older checkpoint than the newest), when the pipeline cannot tell
    which rows changed, when the chain already has ``full_every - 1`` deltas, or when more
    than half the rows changed (such a delta saves less than half of a full one and
    lengthens the chain a restore must read).
    """
    rows = pipeline.changed_rows()
    n_features = pipeline.horde.n_features
    ambiguous = n_features == pipeline.horde.n_gvfs  # see row_array_keys
    if (full_every <= 1 or base is None or rows is None or ambiguous
            or base.deltas_since_full + 1 >= full_every or 2 * rows.size > n_features):
        return FULL, None
    return DELTA, rows


def encode_next(pipeline: HordePipeline, base: ChainPosition | None, full_every: int,
                learned_seq: int | None) -> EncodedCheckpoint:
    """The next checkpoint of a chain: a delta on ``base`` or a full one (:func:`choose_kind`)."""
    kind, rows = choose_kind(pipeline, base, full_every)
    if kind == DELTA:
        return encode_delta(pipeline, learned_seq, rows)
    return encode_full(pipeline, learned_seq)


# ------------------------------------------------------------------ pure: decoding
def decode_checkpoint(blob: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(blob), allow_pickle=False) as saved:
        return {key: saved[key] for key in saved.files}


def is_delta(arrays: dict[str, np.ndarray]) -> bool:
    return DELTA_ROWS_KEY in arrays


def apply_delta(state: dict[str, np.ndarray], delta: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The state ``delta`` describes, from its base's decoded ``state`` (whose row arrays
    are written in place). Raises ValueError if the two do not fit together."""
    if not is_delta(delta):
        raise ValueError("not a delta checkpoint")
    rows = delta[DELTA_ROWS_KEY]
    row_keys = [str(key) for key in delta[DELTA_ROW_KEYS_KEY]]
    result = {}
    for key in row_keys:
        if key not in state:
            raise ValueError(f"delta's row array {key!r} is not in its base")
        target = state[key]
        if target.shape[1:] != delta[key].shape[1:] or delta[key].shape[0] != rows.size:
            raise ValueError(f"delta's rows of {key!r} ({delta[key].shape}) do not fit its base ({target.shape})")
        if not target.flags.writeable:
            target = target.copy()
        target[rows] = delta[key]
        result[key] = target
    # Every other entry is whole in the delta (one its base had and it lacks, e.g.
    # ``last_active``, is absent from the state it describes).
    for key, value in delta.items():
        if key not in result and key not in (DELTA_ROWS_KEY, DELTA_ROW_KEYS_KEY):
            result[key] = value
    return result


def state_from_chain(blobs: Sequence[bytes]) -> dict[str, np.ndarray]:
    """The decoded state of the last checkpoint of a chain: a full one, then its deltas in order."""
    if not blobs:
        raise ValueError("an empty checkpoint chain")
    state = decode_checkpoint(blobs[0])
    if is_delta(state):
        raise BrokenChain("a checkpoint chain must start with a full checkpoint")
    for blob in blobs[1:]:
        state = apply_delta(state, decode_checkpoint(blob))
    return state


def load_into(pipeline: HordePipeline, state: dict[str, np.ndarray], expected_digest: str) -> int | None:
    """Load a decoded checkpoint state into ``pipeline``; returns the learned seq.

    Raises ValueError if the loaded state's digest is not the stored one (the pipeline's
    learning state is then not to be used; loading another state replaces all of it)."""
    arrays = dict(state)
    learned_seq = int(arrays.pop(LEARNED_SEQ_KEY))
    last_active = arrays.pop(LAST_ACTIVE_KEY, None)
    stream = {key: arrays.pop(key) for key in STREAM_KEYS if key in arrays} or None
    pipeline.load_learning_state(arrays, last_active, stream)
    found = pipeline.digest()
    if found != expected_digest:
        raise ValueError(f"checkpoint digest mismatch: stored {expected_digest}, loaded {found}")
    return None if learned_seq < 0 else learned_seq


def restore_chain(pipeline: HordePipeline, blobs: Sequence[bytes], expected_digest: str) -> int | None:
    """Load a chain (full, then deltas in order) into ``pipeline``, digest-checked; returns the learned seq."""
    return load_into(pipeline, state_from_chain(blobs), expected_digest)


def restore_state(pipeline: HordePipeline, blob: bytes, expected_digest: str) -> int | None:
    """Load a full checkpoint's learning state into ``pipeline``; returns the learned seq."""
    return restore_chain(pipeline, [blob], expected_digest)


# ------------------------------------------------------------------ pure: chains
def chain_of(checkpoint_id: int, by_id: dict[int, CheckpointMeta]) -> list[int] | None:
    """The ids a checkpoint's restore reads, full first; None if a base is missing (a
    broken chain), newer than its delta, or the bases loop."""
    chain = []
    current = by_id.get(checkpoint_id)
    while current is not None:
        chain.append(current.id)
        if current.kind == FULL:
            return chain[::-1]
        base = by_id.get(current.base_id) if current.base_id is not None else None
        if base is None or base.seq > current.seq or len(chain) > len(by_id):
            return None
        current = base
    return None


def restorable_newest_first(metas: Iterable[CheckpointMeta]) -> list[tuple[CheckpointMeta, list[int]]]:
    """Every checkpoint whose chain is complete, with its chain, newest (seq, then id) first."""
    metas = list(metas)
    by_id = {meta.id: meta for meta in metas}
    found = []
    for meta in sorted(metas, key=lambda m: (m.seq, m.id), reverse=True):
        chain = chain_of(meta.id, by_id)
        if chain is not None:
            found.append((meta, chain))
    return found


def checkpoints_to_keep(metas: Iterable[CheckpointMeta], kept: int) -> set[int]:
    """The ``kept`` newest restorable checkpoints and every checkpoint their chains read."""
    keep: set[int] = set()
    for _meta, chain in restorable_newest_first(metas)[:kept]:
        keep.update(chain)
    return keep


def oldest_restorable_seq(metas: Iterable[CheckpointMeta]) -> int | None:
    """The lowest seq a restorable checkpoint covers: readings up to it are never needed again."""
    restorable = restorable_newest_first(metas)
    return min(meta.seq for meta, _chain in restorable) if restorable else None


# ------------------------------------------------------------------ database
def _metas(session: Session, device_id: int) -> list[CheckpointMeta]:
    rows = session.execute(select(Checkpoint.id, Checkpoint.seq, Checkpoint.kind, Checkpoint.base_id)
                           .where(Checkpoint.device_id == device_id)).all()
    return [CheckpointMeta(*row) for row in rows]


def newest_checkpoint(session: Session, device_id: int) -> Checkpoint | None:
    return session.scalars(select(Checkpoint).where(Checkpoint.device_id == device_id)
                           .order_by(Checkpoint.seq.desc(), Checkpoint.id.desc()).limit(1)).first()


@dataclass
class RestoredCheckpoint:
    """The checkpoint a learner continues from: its seq and detector state, the seq it
    learned up to, its place in its chain, and whether it is the device's newest checkpoint
    (else newer ones did not restore)."""

    seq: int
    detector_state: dict | None
    learned_seq: int | None
    position: ChainPosition
    newest: bool


class NoRestorableCheckpoint(ValueError):
    """Restorable chains exist, but none gives its stored digest: the log may have been
    pruned up to them, so starting from nothing could silently miss readings."""


def restore_newest(session: Session, pipeline: HordePipeline, device_id: int) -> RestoredCheckpoint | None:
    """Load the newest checkpoint that restores with its digest into ``pipeline``.

    A checkpoint whose chain is broken, or whose chain's result is not its digest, is
    skipped (logged) for the next older one; the caller replays the log from the one
    restored. None when the device has no restorable chain at all (readings are pruned only
    up to a restorable checkpoint, so none were pruned: the whole log is there to replay).
    Raises :class:`NoRestorableCheckpoint` when chains exist and none restores.
    """
    metas = _metas(session, device_id)
    restorable = restorable_newest_first(metas)
    newest_id = max(metas, key=lambda m: (m.seq, m.id)).id if metas else None
    if len(restorable) < len(metas):
        broken = sorted(set(m.id for m in metas) - {meta.id for meta, _ in restorable})
        log.warning("device %s: checkpoints %s have a broken chain (a base is missing)", device_id, broken)
    failures = []
    for meta, chain in restorable:
        blobs = dict(session.execute(select(Checkpoint.id, Checkpoint.state).where(Checkpoint.id.in_(chain))).all())
        digest, detector_state = session.execute(select(Checkpoint.state_sha256, Checkpoint.detector_state)
                                                 .where(Checkpoint.id == meta.id)).one()
        try:
            learned_seq = restore_chain(pipeline, [blobs[checkpoint_id] for checkpoint_id in chain], digest)
        except (ValueError, KeyError, OSError, zipfile.BadZipFile) as error:  # a corrupt blob too
            log.warning("device %s: checkpoint %s (seq %s) does not restore, trying an older one: %s",
                        device_id, meta.id, meta.seq, error)
            failures.append(f"{meta.id}: {error}")
            continue
        return RestoredCheckpoint(meta.seq, detector_state, learned_seq, ChainPosition(meta.id, len(chain) - 1),
                                  meta.id == newest_id)
    if restorable:
        raise NoRestorableCheckpoint(f"no checkpoint of device {device_id} restores: {'; '.join(failures)}")
    return None


def save_checkpoint(session_factory: sessionmaker[Session], device_id: int, seq: int, steps: int,
                    encoded: EncodedCheckpoint, base_id: int | None, detector_state: dict,
                    kept: int, fence: Callable[[Session], None] | None = None) -> CheckpointInfo:
    """Store a checkpoint (a delta on ``base_id``), then keep the ``kept`` newest restorable
    checkpoints and the chains they need.

    Raises :class:`BrokenChain` (storing nothing) if a delta's base is not there; whatever
    ``fence`` raises (called first in the transaction: a worker's lease check), storing nothing.
    """
    if (encoded.kind == DELTA) != (base_id is not None):
        raise ValueError(f"a {encoded.kind} checkpoint with base {base_id}")
    with session_factory() as session:
        if fence is not None:
            fence(session)
        if base_id is not None and session.scalar(select(Checkpoint.id).where(
                Checkpoint.id == base_id, Checkpoint.device_id == device_id)) is None:
            raise BrokenChain(f"base checkpoint {base_id} of device {device_id} is gone")
        checkpoint = Checkpoint(device_id=device_id, seq=seq, steps=steps, state=encoded.blob,
                                state_sha256=encoded.digest, kind=encoded.kind, base_id=base_id,
                                detector_state=detector_state, created_at=utc_now())
        session.add(checkpoint)
        session.flush()
        metas = _metas(session, device_id)
        keep = checkpoints_to_keep(metas, kept) | {checkpoint.id}
        dropped = [meta.id for meta in metas if meta.id not in keep]
        if dropped:
            session.execute(delete(Checkpoint).where(Checkpoint.device_id == device_id,
                                                     Checkpoint.id.in_(dropped)))
        session.commit()
        return CheckpointInfo(checkpoint.id, seq, steps, encoded.digest, len(encoded.blob), encoded.kind, base_id)


def list_checkpoints(session: Session, device_id: int) -> list[CheckpointRead]:
    rows = session.execute(
        select(Checkpoint.id, Checkpoint.seq, Checkpoint.steps, Checkpoint.state_sha256, Checkpoint.created_at,
               Checkpoint.kind, Checkpoint.base_id, func.length(Checkpoint.state).label("size_bytes"))
        .where(Checkpoint.device_id == device_id).order_by(Checkpoint.seq.desc(), Checkpoint.id.desc())
    ).all()
    return [CheckpointRead(**row._mapping) for row in rows]


def prune_readings(session_factory: sessionmaker[Session], device_id: int, retention_seconds: float,
                   fence: Callable[[Session], None] | None = None) -> int:
    """Delete readings older than the retention window and covered by the oldest restorable checkpoint.

    The oldest, not the newest: should the newest checkpoint fail to load, an older one
    still has every reading it needs. Restorable: a delta whose chain is broken covers
    nothing. Predictions go with their readings.
    """
    with session_factory() as session:
        if fence is not None:
            fence(session)
        covered = oldest_restorable_seq(_metas(session, device_id))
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
