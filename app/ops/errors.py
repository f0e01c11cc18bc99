"""Safety nets for input no route's validation caught, answered 422 with a detail, not a 500.

- Numbers outside what the database can hold (an id beyond int64: SQLite raises
  OverflowError, Postgres "out of range") are the caller's error. Nothing was changed: the
  statement failed and its transaction is rolled back when the request's session closes.
- A request body with a NaN or Infinity literal (which FastAPI's JSON parser accepts): its
  422 echoes the input, and standard JSON cannot hold a non-finite number, so FastAPI's own
  handler failed to encode it and answered 500. Every 422 goes through
  :func:`validation_error_response`, which writes non-finite numbers as the text ``"NaN"``,
  ``"Infinity"`` or ``"-Infinity"`` wherever they appear in the detail.
"""

from __future__ import annotations

import math

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, StatementError

OUT_OF_RANGE = "a number in the request is outside the range the database can hold (64-bit integers)"


def _out_of_range(error: BaseException) -> bool:
    if isinstance(error, OverflowError):
        return True
    original = getattr(error, "orig", None)
    if isinstance(error, DataError):
        return "out of range" in str(original).lower() or isinstance(original, OverflowError)
    return isinstance(error, StatementError) and isinstance(original, OverflowError)


def finite_json(value):
    """``value`` with every non-finite float replaced by its name as text (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    if isinstance(value, dict):
        return {key: finite_json(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(item) for item in value]
    return value


def validation_error_response(error: RequestValidationError) -> JSONResponse:
    """FastAPI's 422 (``{"detail": [{"type", "loc", "msg", "input", ...}]}``), always encodable."""
    return JSONResponse({"detail": finite_json(jsonable_encoder(error.errors()))}, status_code=422)


def install_error_handlers(app: FastAPI) -> None:
    async def handle_validation(request: Request, error: RequestValidationError) -> JSONResponse:
        return validation_error_response(error)

    app.add_exception_handler(RequestValidationError, handle_validation)

    async def handle(request: Request, error: Exception) -> JSONResponse:
        if _out_of_range(error):
            # FastAPI's own 422 shape (what the OpenAPI description promises for 422).
            return JSONResponse({"detail": [{"type": "out_of_range", "loc": ["request"], "msg": OUT_OF_RANGE}]},
                                status_code=422)
        raise error

    for kind in (OverflowError, DataError, StatementError):
        app.add_exception_handler(kind, handle)
