"""A safety net for input no route's validation caught: numbers outside what the database
can hold (an id beyond int64: SQLite raises OverflowError, Postgres "out of range") are the
caller's error, answered 422 with a detail, not a 500. Nothing was changed: the statement
failed and its transaction is rolled back when the request's session closes."""

from __future__ import annotations

from fastapi import FastAPI, Request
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


def install_error_handlers(app: FastAPI) -> None:
    async def handle(request: Request, error: Exception) -> JSONResponse:
        if _out_of_range(error):
            # FastAPI's own 422 shape (what the OpenAPI description promises for 422).
            return JSONResponse({"detail": [{"type": "out_of_range", "loc": ["request"], "msg": OUT_OF_RANGE}]},
                                status_code=422)
        raise error

    for kind in (OverflowError, DataError, StatementError):
        app.add_exception_handler(kind, handle)
