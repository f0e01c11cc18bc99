"""The ingest wire protocol: parsing and checking a WebSocket message into frames.

Text messages are JSON: one frame ``{"seq": int, "t": float, "values": [float, ...]}``, a
batch ``{"frames": [frame, ...]}``, or a JSON list of frames. Binary messages are whole
records of little-endian ``int64 seq, float64 t, float64 values[n_sensors]``.
A message is accepted or refused whole; a refusal names the problem and the frame.

Missing values: a sensor that did not report is ``null`` in a JSON frame's ``values`` and
NaN (any NaN bit pattern) in a binary record. Either becomes NaN in :attr:`Frames.values`,
always the one quiet NaN ``0x7FF8000000000000`` (:data:`MISSING`), so that the stored bytes
of a reading do not depend on the form it came in (a resend in the other form is the same
reading). A frame may have every value missing (the learner counts and skips it). Other
non-finite values stay refused (``non_finite_value``): the JSON literals ``NaN``,
``Infinity`` and ``-Infinity``, numbers beyond float64 (``1e400``), and +-inf in a binary
record. ``t`` is never missing: it must be a finite number.

What a frame must be (besides its shape): every key at most once in an object; ``seq`` a
non-negative 64-bit integer, increasing within a message, and no more than ``max_seq_gap``
above the previous frame's (or the last stored seq; :mod:`app.ingest.service` checks that);
``t`` the device's time in seconds, finite, ``0 <= t <= MAX_T`` and non-decreasing: within a
message, and (the service checks) not below the device's last stored ``t``.
"""

from __future__ import annotations

import functools
import json
import math
import struct
from dataclasses import dataclass

import numpy as np
import pydantic_core

FRAME_FIELDS = ("seq", "t", "values")
#: The largest device time accepted, in seconds (~317 years: Unix time in seconds fits, in
#: milliseconds does not). Alert timers and time-range queries read ``t`` as seconds.
MAX_T = 1e10
#: What a missing value is stored as: the standard quiet NaN, whatever NaN a frame carried.
MISSING = float(np.frombuffer(np.array([0x7FF8000000000000], dtype="<u8").tobytes(), dtype="<f8")[0])


class ErrorCode:
    MALFORMED_JSON = "malformed_json"
    MALFORMED_BINARY = "malformed_binary"
    MESSAGE_TOO_LARGE = "message_too_large"
    TOO_MANY_FRAMES = "too_many_frames"
    UNKNOWN_FIELD = "unknown_field"
    MISSING_FIELD = "missing_field"
    INVALID_FRAME = "invalid_frame"
    WRONG_VALUE_COUNT = "wrong_value_count"
    NON_FINITE_VALUE = "non_finite_value"
    SEQ_NOT_INCREASING = "seq_not_increasing"
    SEQ_CONFLICT = "seq_conflict"
    SEQ_GAP_TOO_LARGE = "seq_gap_too_large"
    DUPLICATE_KEY = "duplicate_key"
    T_OUT_OF_RANGE = "t_out_of_range"
    T_DECREASING = "t_decreasing"
    STORAGE_UNAVAILABLE = "storage_unavailable"
    RATE_LIMITED = "rate_limited"


class FrameError(Exception):
    """A refused message: ``code`` is stable for programs, ``detail`` is for people."""

    def __init__(self, code: str, detail: str, seq: int | None = None):
        super().__init__(detail)
        self.code = code
        self.detail = detail
        self.seq = seq

    def as_message(self) -> dict:
        return {"type": "error", "seq": self.seq, "code": self.code, "detail": self.detail}


@dataclass
class Frames:
    """The frames of one message, in message order."""

    seqs: np.ndarray  # int64
    times: np.ndarray  # float64
    values: np.ndarray  # float64, n_frames x n_sensors


@functools.lru_cache(maxsize=256)
def binary_record_dtype(n_sensors: int) -> np.dtype:
    return np.dtype([("seq", "<i8"), ("t", "<f8"), ("values", "<f8", (n_sensors,))])


_RECORD_HEAD = struct.Struct("<qd")  # a binary record's seq and t


def encode_binary(seqs, times, values) -> bytes:
    """The binary form of frames (what a compact client sends)."""
    values = np.asarray(values, dtype=np.float64)
    records = np.empty(len(values), dtype=binary_record_dtype(values.shape[1]))
    records["seq"], records["t"], records["values"] = seqs, times, values
    return records.tobytes()


_SEQ_AND_T = struct.Struct("<qd")


def encode_one_binary(seq: int, t: float, values) -> bytes:
    """``encode_binary([seq], [t], [values])``, the same bytes, without a structured array
    (a streaming client sends one record per message)."""
    return _SEQ_AND_T.pack(seq, t) + np.asarray(values, dtype="<f8").tobytes()


def parse_message(message: str | bytes, sensor_names: list[str], max_bytes: int, max_frames: int,
                  max_seq_gap: int | None = None) -> Frames:
    if isinstance(message, str):  # the UTF-8 size (an ASCII text's is its length; isascii() is O(1))
        size = len(message) if message.isascii() else len(message.encode())
    else:
        size = len(message)
    if size > max_bytes:
        raise FrameError(ErrorCode.MESSAGE_TOO_LARGE,
                         f"message of {size} bytes is larger than the limit of {max_bytes} bytes")
    if isinstance(message, bytes):
        frames = _parse_binary(message, len(sensor_names))
    else:
        frames = _parse_json(message, sensor_names, max_frames)
    if len(frames.seqs) > max_frames:
        raise FrameError(ErrorCode.TOO_MANY_FRAMES,
                         f"message holds {len(frames.seqs)} frames, more than the limit of {max_frames}")
    _check_finite(frames, sensor_names)
    if len(frames.seqs) == 1:  # one frame: nothing to compare within the message
        return frames
    steps = np.diff(frames.seqs)
    if steps.size and np.any(steps <= 0):
        bad = int(np.argmax(steps <= 0)) + 1
        raise FrameError(ErrorCode.SEQ_NOT_INCREASING,
                         f"frame {bad} has seq {int(frames.seqs[bad])}, not above the previous frame's "
                         f"seq {int(frames.seqs[bad - 1])}", int(frames.seqs[bad]))
    if max_seq_gap is not None and steps.size and np.any(steps > max_seq_gap):
        bad = int(np.argmax(steps > max_seq_gap)) + 1
        raise FrameError(ErrorCode.SEQ_GAP_TOO_LARGE,
                         f"frame {bad} has seq {int(frames.seqs[bad])}, {int(steps[bad - 1])} above the previous "
                         f"frame's seq {int(frames.seqs[bad - 1])}; the largest gap accepted is max_seq_gap = "
                         f"{max_seq_gap}", int(frames.seqs[bad]))
    backwards = np.diff(frames.times) < 0
    if backwards.any():
        bad = int(np.argmax(backwards)) + 1
        raise FrameError(ErrorCode.T_DECREASING,
                         f"frame {bad} (seq {int(frames.seqs[bad])}) has t {float(frames.times[bad])!r}, below the previous "
                         f"frame's t {float(frames.times[bad - 1])!r}; t (device time) must not decrease",
                         int(frames.seqs[bad]))
    return frames


def _parse_binary(message: bytes, n_sensors: int) -> Frames:
    dtype = binary_record_dtype(n_sensors)
    if not message or len(message) % dtype.itemsize:
        raise FrameError(ErrorCode.MALFORMED_BINARY,
                         f"binary message of {len(message)} bytes is not a whole number of {dtype.itemsize}-byte "
                         f"records (little-endian int64 seq, float64 t, {n_sensors} float64 values)")
    if len(message) == dtype.itemsize:  # one record (a device at its pace): the same frames, fewer numpy calls
        seq, t = _RECORD_HEAD.unpack_from(message)
        if seq < 0:
            raise FrameError(ErrorCode.INVALID_FRAME, "frame 0: seq must be a non-negative integer", seq)
        values = np.frombuffer(message, dtype="<f8", count=n_sensors, offset=_RECORD_HEAD.size).astype(np.float64)
        if not math.isfinite(values.sum()):  # a missing value or an infinity somewhere: as below
            values[np.isnan(values)] = MISSING
        return Frames(np.array([seq], dtype=np.int64), np.array([t]), values.reshape(1, n_sensors))
    records = np.frombuffer(message, dtype=dtype)
    if np.any(records["seq"] < 0):
        bad = int(np.argmax(records["seq"] < 0))
        raise FrameError(ErrorCode.INVALID_FRAME, f"frame {bad}: seq must be a non-negative integer",
                         int(records["seq"][bad]))
    values = records["values"].astype(np.float64)  # a copy: writable
    missing = np.isnan(values)
    if missing.any():  # any NaN payload or sign is one missing value (see the module's docstring)
        values[missing] = MISSING
    return Frames(records["seq"].astype(np.int64), records["t"].astype(np.float64), values)


def _parse_json(message: str, sensor_names: list[str], max_frames: int) -> Frames:
    try:
        document = pydantic_core.from_json(message)  # parses floats exactly, as Python's json does
    except ValueError as error:
        raise FrameError(ErrorCode.MALFORMED_JSON, f"message is not valid JSON: {error}") from None
    _refuse_duplicate_keys(message, document)
    if isinstance(document, dict) and "frames" in document:
        extra = sorted(set(document) - {"frames"})
        if extra:
            raise FrameError(ErrorCode.UNKNOWN_FIELD,
                             f"unknown field(s) {extra} in a batch; a batch is exactly {{\"frames\": [...]}}")
        document = document["frames"]
        if not isinstance(document, list):
            raise FrameError(ErrorCode.INVALID_FRAME, "'frames' must be a list of frames")
    if isinstance(document, dict):
        document = [document]
    elif not isinstance(document, list):
        raise FrameError(ErrorCode.INVALID_FRAME,
                         "a message must be a frame object, {\"frames\": [...]}, or a list of frames")
    if not document:
        raise FrameError(ErrorCode.INVALID_FRAME, "the batch holds no frames")
    if len(document) > max_frames:
        raise FrameError(ErrorCode.TOO_MANY_FRAMES,
                         f"message holds {len(document)} frames, more than the limit of {max_frames}")
    n_sensors = len(sensor_names)
    seqs = np.empty(len(document), dtype=np.int64)
    times = np.empty(len(document), dtype=np.float64)
    values = np.empty((len(document), n_sensors), dtype=np.float64)
    for index, frame in enumerate(document):
        seqs[index], times[index], values[index] = _check_frame(index, frame, sensor_names)
    return Frames(seqs, times, values)


class _DuplicateKey(ValueError):
    def __init__(self, key: str, pairs: list):
        super().__init__(key)
        self.key = key
        seq = dict(pairs).get("seq")
        self.seq = seq if type(seq) is int and 0 <= seq < 2**63 else None


def _unique_pairs(pairs: list) -> dict:
    seen = set()
    for key, _ in pairs:
        if key in seen:
            raise _DuplicateKey(key, pairs)
        seen.add(key)
    return dict(pairs)


def _refuse_duplicate_keys(message: str, document) -> None:
    """Refuse an object with a key twice (``{"seq": 1, "seq": 2}``; a JSON parser keeps one of them).

    Fast path: the parsed batch and frame objects hold K keys; the text has at least one colon
    per key it spells (more if a string holds a colon). If it has exactly K colons, no key was
    spelt twice anywhere. Otherwise the message is parsed again keeping every key, to know.
    """
    frames = document.get("frames") if isinstance(document, dict) else document
    counted = len(document) if isinstance(document, dict) and frames is not document else 0
    if isinstance(frames, dict):
        counted += len(frames)
    elif isinstance(frames, list):
        counted += sum(len(frame) for frame in frames if isinstance(frame, dict))
    if message.count(":") == counted:
        return
    try:
        json.loads(message, object_pairs_hook=_unique_pairs)
    except _DuplicateKey as duplicate:
        raise FrameError(ErrorCode.DUPLICATE_KEY,
                         f"key {duplicate.key!r} appears more than once in one object of the message; "
                         f"each key may appear once", duplicate.seq) from None
    except (ValueError, RecursionError):  # what the parser above accepted and this one does not
        pass


#: The types of a frame's values that the fast path of :func:`_check_frame` converts at once.
_PLAIN_VALUE_TYPES = frozenset({float, int, type(None)})


def _is_number(value) -> bool:
    return type(value) is float or type(value) is int  # not bool, not str


def _check_frame(index: int, frame, sensor_names: list[str]):
    if not isinstance(frame, dict):
        raise FrameError(ErrorCode.INVALID_FRAME, f"frame {index} is a {type(frame).__name__}, not an object")
    seq = frame.get("seq")
    seq = seq if type(seq) is int else None
    extra = sorted(set(frame) - set(FRAME_FIELDS))
    if extra:
        raise FrameError(ErrorCode.UNKNOWN_FIELD,
                         f"unknown field(s) {extra} in frame {index}; a frame has exactly {list(FRAME_FIELDS)}", seq)
    missing = [name for name in FRAME_FIELDS if name not in frame]
    if missing:
        raise FrameError(ErrorCode.MISSING_FIELD, f"frame {index} lacks field(s) {missing}", seq)
    if seq is None or seq < 0 or seq >= 2**63:
        raise FrameError(ErrorCode.INVALID_FRAME,
                         f"frame {index}: seq must be a non-negative 64-bit integer, got {frame['seq']!r}")
    t = frame["t"]
    if not _is_number(t):
        raise FrameError(ErrorCode.INVALID_FRAME, f"frame {index}: t must be a number, got {t!r}", seq)
    raw_values = frame["values"]
    if not isinstance(raw_values, list):
        raise FrameError(ErrorCode.INVALID_FRAME, f"frame {index}: values must be a list of numbers", seq)
    if len(raw_values) != len(sensor_names):
        raise FrameError(ErrorCode.WRONG_VALUE_COUNT,
                         f"frame {index} (seq {seq}) has {len(raw_values)} values; this device has "
                         f"{len(sensor_names)} sensors, one value each", seq)
    if set(map(type, raw_values)) <= _PLAIN_VALUE_TYPES:
        # Fast path (every value a float, an int or null): numpy converts the list in C, null to
        # NaN. A NaN that is not a null is the JSON literal NaN: the loop below names it.
        try:
            array = np.array(raw_values, dtype=np.float64)
        except OverflowError:  # an integer beyond float64: the loop below says so
            array = None
        if array is not None:
            n_null = raw_values.count(None)
            if not n_null and math.isfinite(array.sum()):  # no NaN literal, no infinity (the common case)
                return seq, float(t), array
            missing = np.isnan(array)
            if int(missing.sum()) == n_null:
                if n_null:
                    array[missing] = MISSING
                return seq, float(t), array
    for position, value in enumerate(raw_values):
        if value is None:
            continue  # the sensor did not report: a missing value
        if not _is_number(value):
            raise FrameError(ErrorCode.INVALID_FRAME,
                             f"frame {index} (seq {seq}): values[{position}] ({sensor_names[position]}) "
                             f"must be a number or null (did not report), got {value!r}", seq)
        if type(value) is float and math.isnan(value):  # the JSON literal NaN: not how to say missing
            raise FrameError(ErrorCode.NON_FINITE_VALUE,
                             f"frame {index} (seq {seq}): values[{position}] ({sensor_names[position]}) is NaN, "
                             f"not finite; send null for a sensor that did not report", seq)
    try:
        return seq, float(t), np.array([MISSING if value is None else value for value in raw_values],
                                       dtype=np.float64)
    except OverflowError:  # an integer beyond float64: as unusable as an infinity
        raise FrameError(ErrorCode.NON_FINITE_VALUE,
                         f"frame {index} (seq {seq}) holds an integer too large for a float64", seq) from None


def _check_finite(frames: Frames, sensor_names: list[str]) -> None:
    if len(frames.times) == 1:  # one frame: Python floats, not three reductions
        t = float(frames.times[0])
        times_fine = math.isfinite(t) and 0 <= t <= MAX_T
    else:
        times_fine = math.isfinite(frames.times.sum()) and 0 <= frames.times.min() and frames.times.max() <= MAX_T
    bad_times = ~np.isfinite(frames.times) if not times_fine else None
    if bad_times is not None and bad_times.any():
        index = int(np.argmax(bad_times))
        raise FrameError(ErrorCode.NON_FINITE_VALUE,
                         f"frame {index} (seq {int(frames.seqs[index])}): t is {float(frames.times[index])!r}, not finite",
                         int(frames.seqs[index]))
    out_of_range = (frames.times < 0) | (frames.times > MAX_T) if not times_fine else None
    if out_of_range is not None and out_of_range.any():
        index = int(np.argmax(out_of_range))
        raise FrameError(ErrorCode.T_OUT_OF_RANGE,
                         f"frame {index} (seq {int(frames.seqs[index])}): t is {float(frames.times[index])!r}; t (device "
                         f"time in seconds) must be within 0 <= t <= {MAX_T:g}", int(frames.seqs[index]))
    if math.isfinite(frames.values.sum()):  # no infinity, no missing value: nothing to look for
        return
    bad_values = np.isinf(frames.values)  # NaN is a missing value (null in JSON), infinities are refused
    if bad_values.any():
        index, position = (int(i) for i in np.argwhere(bad_values)[0])
        value = frames.values[index, position]
        raise FrameError(ErrorCode.NON_FINITE_VALUE,
                         f"frame {index} (seq {int(frames.seqs[index])}): values[{position}] "
                         f"({sensor_names[position]}) is {float(value)!r}, not finite (a sensor that did not report "
                         f"is null in JSON, NaN in binary)", int(frames.seqs[index]))
