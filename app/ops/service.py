"""Readiness: can this process serve, not only is it alive."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import text
from sqlalchemy.engine import Engine

from app.migrations import current_revision, head_revision


@dataclass
class Readiness:
    ready: bool
    database: str  # "ok" or why not
    revision: str | None
    head: str


def readiness(engine: Engine) -> Readiness:
    head = head_revision()
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
        revision = current_revision(engine)
    except Exception as error:
        # The exception's class, not its text: a driver's message may hold the URL.
        return Readiness(False, f"unreachable ({type(error).__name__})", None, head)
    return Readiness(revision == head, "ok", revision, head)
