"""Operators of the Anticipation add-on (``anticipation.*``)."""

from __future__ import annotations

from .rig import CLASSES as _RIG
from .threat import CLASSES as _THREAT

CLASSES: tuple[type, ...] = _RIG + _THREAT
