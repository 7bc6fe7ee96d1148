"""Passwords out of what scope writes: a URL's user-info (`rtsp://admin:pass@camera/...`)
becomes `***` in every record, summary, log line and error message, so that sharing a
summary or a log never shares a camera's or a server's credentials. Only the source that
opens the stream holds the real URL, in memory."""

from __future__ import annotations

import re

USERINFO = re.compile(r"(?i)\b([a-z][a-z0-9+.-]*://)[^/?#@\s]+@")


def redact(text: str) -> str:
    """`text` with the user-info of every URL in it replaced by `***`."""
    return USERINFO.sub(r"\1***@", text)


def redact_all(value: object) -> object:
    """Strings anywhere in a record (dicts, lists) redacted; everything else as it is."""
    if isinstance(value, str):
        return redact(value)
    if isinstance(value, dict):
        return {k: redact_all(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [redact_all(v) for v in value]
    return value
