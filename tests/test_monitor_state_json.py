"""The monitor's saved state is JSON: numbers as numbers, NaN as null, infinities as strings."""

from __future__ import annotations

import json
import math

import numpy as np

from engine.monitoring import _array, _jsonable


def test_finite_and_non_finite_arrays_encode_to_the_same_json_as_number_by_number():
    rng = np.random.default_rng(0)
    finite = rng.random((3, 4))
    assert _jsonable(finite) == finite.tolist()
    mixed = np.array([1.5, math.nan, math.inf, -math.inf, np.float32(0.1)], dtype=np.float64)
    assert _jsonable(mixed) == [1.5, None, "inf", "-inf", float(np.float32(0.1))]
    assert _jsonable(np.array([[1.0, math.nan]])) == [[1.0, None]]
    assert _jsonable(np.arange(3)) == [0, 1, 2] and _jsonable(np.array([True, False])) == [True, False]
    assert _jsonable({"a": np.ones(2, np.float32), "b": [np.float64(2.5), np.int64(3), None]}) == {
        "a": [1.0, 1.0], "b": [2.5, 3, None]}
    json.dumps(_jsonable([finite, mixed]), allow_nan=False)  # strict JSON: no NaN literal anywhere


def test_arrays_round_trip_through_json_with_their_non_finite_values():
    values = np.array([[0.25, math.nan], [math.inf, -math.inf]])
    back = _array(json.loads(json.dumps(_jsonable(values))))
    assert np.array_equal(back, values, equal_nan=True)
