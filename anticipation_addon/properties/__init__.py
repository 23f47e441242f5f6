"""Properties of the Anticipation add-on, stored in the .blend with the objects they describe.

The rig map lives on the armature object (``Object.anticipation_rig``) so that it travels with the
character and the user can edit it role by role in the sidebar.
"""

from __future__ import annotations

import bpy

from .rig import ANTICIPATION_PG_rig, ANTICIPATION_PG_role
from .threat import ANTICIPATION_PG_threat

CLASSES: tuple[type, ...] = (ANTICIPATION_PG_role, ANTICIPATION_PG_rig, ANTICIPATION_PG_threat)


def register_properties() -> None:
    """Attach the add-on's pointer properties to Blender types (after CLASSES are registered)."""
    bpy.types.Object.anticipation_rig = bpy.props.PointerProperty(type=ANTICIPATION_PG_rig)
    bpy.types.Object.anticipation_threat = bpy.props.PointerProperty(type=ANTICIPATION_PG_threat)
    from ..adapters.preview import live_property

    bpy.types.Scene.anticipation_live = live_property()


def unregister_properties() -> None:
    """Remove what :func:`register_properties` attached."""
    del bpy.types.Scene.anticipation_live
    del bpy.types.Object.anticipation_threat
    del bpy.types.Object.anticipation_rig
