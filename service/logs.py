"""Structured logs: one JSON object per line (or plain text), with per-event fields.

Call sites pass fields as `log.info("msg", extra={"fields": {...}})`.
"""
from __future__ import annotations

import json
import logging
import sys
import time


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        entry.update(getattr(record, "fields", None) or {})
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


class TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        fields = getattr(record, "fields", None) or {}
        extra = " ".join(f"{k}={v}" for k, v in fields.items())
        text = f"{self.formatTime(record)} {record.levelname:7s} {record.name}: {record.getMessage()} {extra}".rstrip()
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


def configure(level: str = "INFO", json_lines: bool = True) -> None:
    """Route the `matmap` loggers to stderr in the chosen format (idempotent)."""
    logger = logging.getLogger("matmap")
    logger.setLevel(level)
    for handler in list(logger.handlers):
        if getattr(handler, "_matmap", False):
            logger.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler._matmap = True  # type: ignore[attr-defined]
    handler.setFormatter(JsonFormatter() if json_lines else TextFormatter())
    logger.addHandler(handler)
    logger.propagate = False
