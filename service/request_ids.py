"""Request ids: one per call, taken from the caller's ``X-Request-ID`` (HTTP header or gRPC
metadata) when it sends a sane one, else made here; sent back with the answer, and on every
log line written while the call is handled (``RequestIdFilter``), in text or JSON logs."""

from __future__ import annotations

import contextvars
import json
import logging
import re
import uuid

HEADER = "x-request-id"
CURRENT: contextvars.ContextVar[str] = contextvars.ContextVar("request_id", default="-")
SANE = re.compile(r"[A-Za-z0-9._:/+=-]{1,128}")


def begin(given: str | bytes | None) -> str:
    """The call's id (the caller's, when it is 1-128 plain characters), made current."""
    if isinstance(given, bytes):
        given = given.decode("latin-1")
    rid = given if given and SANE.fullmatch(given) else uuid.uuid4().hex
    CURRENT.set(rid)
    return rid


class RequestIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = CURRENT.get()
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message, request_id (and the
    exception's traceback, when there is one)."""

    def format(self, record: logging.LogRecord) -> str:
        out = {"time": self.formatTime(record), "level": record.levelname,
               "logger": record.name, "message": record.getMessage(),
               "request_id": getattr(record, "request_id", "-")}
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s"


def configure_logging(level: str, fmt: str) -> None:
    """The root logger's one handler: text or JSON, every record with its request id."""
    handler = logging.StreamHandler()
    handler.addFilter(RequestIdFilter())
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
