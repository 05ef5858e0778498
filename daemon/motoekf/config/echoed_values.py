"""How a value from a config file is echoed in an error message: a short prefix, never the whole of it.

A config value can be megabytes (a 16 MiB string, a list of a million numbers); the error line
names it by its first 60 characters and an ellipsis.
"""

from __future__ import annotations

from typing import Any

LIMIT = 60


def short(value: Any, limit: int = LIMIT) -> str:
    """A value as echoed in an error message: its repr, cut to ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "…"


def short_key(key: Any) -> str:
    """A mapping key as part of a dotted key in an error message (str, cut like a value)."""
    text = str(key)
    return text if len(text) <= LIMIT else text[:LIMIT] + "…"
