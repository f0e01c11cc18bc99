"""Malformed, oversized, truncated and out-of-order ingest messages, each with the error code
the server must answer it with (shared by tests/test_fuzz_ws.py and bench/fuzz.py)."""

from __future__ import annotations

import json
import random
import string

import numpy as np

from app.ingest.protocol import encode_binary


def _frame(seq, t, values):
    return {"seq": seq, "t": t, "values": values}


#: The server's default HORDEWATCH_MAX_SEQ_GAP (the fuzzed server keeps it).
MAX_SEQ_GAP = 1_000_000_000


def generate(rng: random.Random, n_sensors: int, last_seq: int, stored: dict, max_bytes: int,
             max_frames: int) -> tuple[str | bytes, str]:
    """One bad message and the error code it must get. ``stored``: seq -> (t, values) of stored
    readings (their t increasing with seq, the last one above 0)."""
    values = [rng.uniform(0, 1) for _ in range(n_sensors)]
    next_seq = last_seq + 1 + rng.randrange(5)
    kind = rng.randrange(19)
    last_t = stored[max(stored)][0]
    if kind == 14:  # a key twice: JSON parsers keep one, the server refuses
        text = json.dumps(_frame(next_seq, last_t, values))
        key = rng.choice(["seq", "t", "values"])
        again = {"seq": str(next_seq + 1), "t": "1.0", "values": "[]"}[key]
        return '{"%s": %s, ' % (key, again) + text[1:], "duplicate_key"
    if kind == 15:  # t outside 0 <= t <= 1e10, as JSON or binary
        t = rng.choice([-1.0, -1e-300, -1e300, 1e10 * (1 + 1e-9), 1e300])
        if rng.random() < 0.5:
            return encode_binary([next_seq], [t], [values]), "t_out_of_range"
        return json.dumps(_frame(next_seq, t, values)), "t_out_of_range"
    if kind == 16:  # t backwards inside one message
        t = last_t + 10.0
        return json.dumps({"frames": [_frame(next_seq, t, values), _frame(next_seq + 1, t - rng.uniform(1e-9, 5), values)]}), \
            "t_decreasing"
    if kind == 17:  # t below the last stored reading's
        return json.dumps(_frame(next_seq, last_t * rng.uniform(0, 0.999), values)), "t_decreasing"
    if kind == 18:  # a seq jump beyond max_seq_gap, from the log's top or inside a message
        jump = last_seq + MAX_SEQ_GAP + 1 + rng.randrange(2**62)
        if rng.random() < 0.5:
            return json.dumps(_frame(jump, last_t + 1, values)), "seq_gap_too_large"
        return json.dumps({"frames": [_frame(next_seq, last_t + 1, values),
                                      _frame(next_seq + MAX_SEQ_GAP + 1, last_t + 2, values)]}), "seq_gap_too_large"
    if kind == 0:
        text = "".join(rng.choice(string.printable) for _ in range(rng.randrange(1, 200)))
        try:
            json.loads(text)
        except ValueError:
            return text, "malformed_json"
        return "{" + text, "malformed_json"
    if kind == 1:
        whole = json.dumps(_frame(next_seq, 1.0, values))
        return whole[:rng.randrange(1, len(whole) - 1)], "malformed_json"
    if kind == 2:
        record = encode_binary([next_seq], [1.0], [values])
        cut = rng.randrange(0, len(record))
        return record[:cut], "malformed_binary"
    if kind == 3:
        return "[" + " " * (max_bytes + rng.randrange(1, max_bytes)) + "]", "message_too_large"
    if kind == 4:
        count = rng.choice([0, n_sensors - 1, n_sensors + 1, rng.randrange(n_sensors + 2, 3 * n_sensors)])
        return json.dumps(_frame(next_seq, 1.0, values[:1] * count)), "wrong_value_count"
    if kind == 5:
        position = rng.randrange(n_sensors)
        text = json.dumps(_frame(next_seq, 1.0, values))
        parts = text.split(", ")
        bad = list(values)
        bad[position] = 0.123456789
        text = json.dumps(_frame(next_seq, 1.0, bad)).replace("0.123456789", rng.choice(
            ["1e400", "-1e400", "NaN", "Infinity", "-Infinity"]))  # null is a missing value: accepted
        return text, "non_finite_value"
    if kind == 6:
        bad = np.array([values])
        bad[0, rng.randrange(n_sensors)] = rng.choice([np.inf, -np.inf])  # NaN is a missing value: accepted
        return encode_binary([next_seq], [1.0], bad), "non_finite_value"
    if kind == 7:
        frame = _frame(next_seq, 1.0, values)
        frame[rng.choice(["sequence", "extra", "v", "time"])] = 1
        return json.dumps(frame), "unknown_field"
    if kind == 8:
        frame = _frame(next_seq, 1.0, values)
        for name in rng.sample(["seq", "t", "values"], rng.randrange(1, 4)):
            del frame[name]
        return json.dumps(frame), "missing_field"
    if kind == 9:
        frame = _frame(next_seq, 1.0, values)
        field, bad = rng.choice([("seq", "7"), ("seq", -1), ("seq", True), ("seq", 1.5), ("seq", 2**64),
                                 ("t", "now"), ("t", None), ("values", "x"), ("values", {"a": 1})])
        frame[field] = bad
        return json.dumps(frame), "invalid_frame"
    if kind == 10:
        return json.dumps([{}] * (max_frames + 1 + rng.randrange(10))), "too_many_frames"
    if kind == 11:  # out of order inside one message
        first = next_seq + 5
        seqs = [first, first - rng.randrange(0, 5)]
        return json.dumps({"frames": [_frame(s, 1.0, values) for s in seqs]}), "seq_not_increasing"
    if kind == 12:  # a stored seq again, with other values
        seq = rng.choice(list(stored))
        t, stored_values = stored[seq]
        changed = list(stored_values)
        changed[rng.randrange(n_sensors)] += 1.0
        return json.dumps(_frame(seq, t, changed)), "seq_conflict"
    # kind 13: binary with a negative seq
    return encode_binary([-1 - rng.randrange(1000)], [1.0], [values]), "invalid_frame"
