"""Small bounded caches shared by the core and the adapters (most recently used entries kept)."""

from __future__ import annotations

from typing import TypeVar

V = TypeVar("V")


def remember(cache: dict, key, value: V, limit: int) -> V:
    """Store ``value`` under ``key`` as ``cache``'s most recent entry, dropping the oldest entries so that
    at most ``limit`` remain (dicts keep insertion order), and return it."""
    cache.pop(key, None)
    while len(cache) >= limit:
        cache.pop(next(iter(cache)))
    cache[key] = value
    return value
