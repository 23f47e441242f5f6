"""The rig map stored on an armature object: role -> bone, character height and mass (Section III-B)."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, CollectionProperty, FloatProperty, IntProperty, StringProperty


class ANTICIPATION_PG_role(bpy.types.PropertyGroup):
    """One role of the paper's skeleton and the bone that plays it."""

    role: StringProperty(name="Role", description="Role in the paper's skeleton (Fig. 3)")
    bone: StringProperty(name="Bone", description="The armature bone that plays this role")
    extra: StringProperty(
        name="Extra Bones",
        description="Bones between this role and the next one up the chain; they share this role's "
        "rotation in proportion to their length (comma separated)",
    )


class ANTICIPATION_PG_rig(bpy.types.PropertyGroup):
    """How Anticipation reads this armature."""

    character_height: FloatProperty(
        name="Character Height (m)",
        description="Standing height of the character in metres, measured on the rest pose; sets how many "
        "metres one unit of this rig is, so speeds, distances and masses are physical whatever the units",
        default=1.75, min=0.3, max=4.0, soft_min=1.0, soft_max=2.2, precision=3,
    )
    total_mass: FloatProperty(
        name="Mass (kg)", description="Total body mass, split over segments by de Leva (1996)",
        default=70.0, min=1.0, max=1000.0, soft_min=20.0, soft_max=150.0,
    )
    roles: CollectionProperty(type=ANTICIPATION_PG_role, name="Roles")
    active_role: IntProperty(name="Active Role", default=0)
    mapped: BoolProperty(name="Mapped", default=False, description="The roles have been mapped")
