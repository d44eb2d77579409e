"""Structured, timestamped logging to stderr: one ``key=value`` line per event.

Every process of the lab logs the same way, so the daemon's stderr (and journald under systemd)
reads as one timeline: ``2026-12-12T11:20:03.123Z level=info node=driver event=link_down robot=3``.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Any


class KeyValueFormatter(logging.Formatter):
    def __init__(self, node: str) -> None:
        super().__init__()
        self.node = node

    def format(self, record: logging.LogRecord) -> str:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        fields: dict[str, Any] = {
            "level": record.levelname.lower(),
            "node": self.node,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        fields.update(getattr(record, "fields", {}))
        line = f"{stamp}.{int(record.msecs):03d}Z " + " ".join(
            f"{k}={_quote(v)}" for k, v in fields.items()
        )
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


def _quote(value: Any) -> str:
    text = f"{value:.6g}" if isinstance(value, float) else str(value)
    return f'"{text}"' if (" " in text or "=" in text or not text) else text


def setup_logging(node: str, level: int | str = logging.INFO) -> logging.Logger:
    """Route the root logger to stderr in the key=value form, tagged with the node name."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(KeyValueFormatter(node))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    return logging.getLogger(f"nsblab.{node}")


def event(logger: logging.Logger, msg: str, level: int = logging.INFO, **fields: Any) -> None:
    """Log one event with structured fields: ``event(log, "link_down", robot=3, url=...)``."""
    logger.log(level, msg, extra={"fields": fields})
