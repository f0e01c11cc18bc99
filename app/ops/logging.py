"""Structured logs: text or JSON lines, and no secret in either.

Configured at app start-up (after uvicorn has set up its own loggers), for uvicorn's
loggers and hordewatch's. Every handler gets a filter that redacts bearer tokens,
``token=`` query values (a device may authenticate with ``?token=``, and uvicorn logs
the request line), the value of any ``"token"`` key of a JSON text (at debug level the
WebSocket layer logs each frame, and the dashboard socket's first message is
``{"token": ...}``: an admin, viewer or, by mistake, a device's ingest token; the frame is
logged cut short, so the value may lack its closing quote) and the configured admin/viewer
tokens wherever they appear.
"""

from __future__ import annotations

import json
import logging
import re
from datetime import datetime, timezone

REDACTED = "[redacted]"
_BEARER = re.compile(r"(?i)(bearer\s+)[^\s'\",]+")
_TOKEN_QUERY = re.compile(r"(?i)([?&](?:token|access_token)=)[^&\s'\"]+")
# "token", "ingest_token", "access_token" ... as a JSON (or Python repr) key, quoted value: the
# value up to its closing quote, or to the end of a line cut short ("...'" of a logged frame).
_TOKEN_KEY = re.compile(r"""(?i)(["']?[a-z_]*token["']?\s*:\s*\\?["'])(?:\\.|[^"'\\\s])*""")
LOGGERS = ("uvicorn", "uvicorn.error", "uvicorn.access", "hordewatch")


def redact(text: str, secrets: tuple[str, ...] = ()) -> str:
    text = _TOKEN_QUERY.sub(r"\1" + REDACTED, _BEARER.sub(r"\1" + REDACTED, text))
    text = _TOKEN_KEY.sub(r"\1" + REDACTED, text)
    for secret in secrets:
        if secret:
            text = text.replace(secret, REDACTED)
    return text


class RedactingFilter(logging.Filter):
    """Rewrites a record's message (and exception text) with secrets removed."""

    def __init__(self, secrets: tuple[str, ...] = ()):
        super().__init__()
        self.secrets = tuple(secret for secret in secrets if secret)

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            message = record.getMessage()
        except Exception:  # a broken format string: keep the record as it is
            return True
        record.msg, record.args = redact(message, self.secrets), None
        if record.exc_info and not record.exc_text:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
        if record.exc_text:
            record.exc_text = redact(record.exc_text, self.secrets)
        return True


class JsonLinesFormatter(logging.Formatter):
    """One JSON object per line: time (UTC, ISO 8601), level, logger, message (+ exception)."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "time": datetime.fromtimestamp(record.created, timezone.utc).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(), "logger": record.name, "message": record.getMessage(),
        }
        if record.exc_info and not record.exc_text:
            record.exc_text = self.formatException(record.exc_info)
        if record.exc_text:
            entry["exception"] = record.exc_text
        return json.dumps(entry, ensure_ascii=False)


TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure_logging(log_level: str, log_format: str, secrets: tuple[str | None, ...]) -> None:
    """Put every hordewatch and uvicorn log line through one handler on stderr."""
    secrets = tuple(secret for secret in secrets if secret)
    handler = logging.StreamHandler()
    handler.setFormatter(JsonLinesFormatter() if log_format == "json" else logging.Formatter(TEXT_FORMAT))
    handler.addFilter(RedactingFilter(secrets))
    level = logging.getLevelName(log_level.upper())
    for name in LOGGERS:
        logger = logging.getLogger(name)
        for old in list(logger.handlers):
            logger.removeHandler(old)
        logger.setLevel(level)
        # uvicorn.error and uvicorn.access propagate to "uvicorn"; only the tops get the handler.
        if name in ("uvicorn", "hordewatch", "uvicorn.access"):
            logger.addHandler(handler)
            logger.propagate = False
    # Libraries that log connection details at debug level (websockets' handshake headers).
    for name in ("websockets", "httpx", "httpcore", "sqlalchemy"):
        for existing in logging.getLogger(name).handlers:
            existing.addFilter(RedactingFilter(secrets))
    root = logging.getLogger()
    for existing in root.handlers:
        existing.addFilter(RedactingFilter(secrets))
