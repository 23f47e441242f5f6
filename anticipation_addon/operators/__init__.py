"""Operators of the Anticipation add-on (``anticipation.*``)."""

from __future__ import annotations

from .rig import CLASSES as _RIG

CLASSES: tuple[type, ...] = _RIG
