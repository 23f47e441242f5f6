"""Operators of the Anticipation add-on (``anticipation.*``)."""

from __future__ import annotations

from .bake import CLASSES as _BAKE
from .preview import CLASSES as _PREVIEW
from .rig import CLASSES as _RIG
from .threat import CLASSES as _THREAT

CLASSES: tuple[type, ...] = _RIG + _THREAT + _PREVIEW + _BAKE
