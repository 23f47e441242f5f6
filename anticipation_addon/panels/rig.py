"""The Rig panel: height, mass and the role map of the active armature, editable role by role."""

from __future__ import annotations

import bpy

from ..core.roles import LABELS, REQUIRED
from .common import SidebarPanel


class ANTICIPATION_UL_roles(bpy.types.UIList):
    """One row per role: its label and the bone that plays it (searchable among the armature's bones)."""

    bl_idname = "ANTICIPATION_UL_roles"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        obj = context.active_object
        row = layout.row(align=True)
        label = LABELS.get(item.role, item.role) + ("" if item.role in REQUIRED else " (opt.)")
        icon = "BONE_DATA" if item.bone else "ERROR" if item.role in REQUIRED else "BLANK1"
        row.label(text=label, icon=icon)
        row.prop_search(item, "bone", obj.data, "bones", text="")


class ANTICIPATION_PT_rig(SidebarPanel, bpy.types.Panel):
    """Rig: which bones play the paper's roles, and the character's height and mass."""

    bl_idname = "ANTICIPATION_PT_rig"
    bl_label = "Rig"

    @classmethod
    def poll(cls, context) -> bool:
        obj = context.active_object
        return obj is not None and obj.type == "ARMATURE"

    def draw(self, context):
        layout = self.layout
        obj = context.active_object
        props = obj.anticipation_rig
        col = layout.column(align=True)
        col.prop(props, "character_height")
        col.prop(props, "total_mass")
        row = layout.row(align=True)
        row.operator("anticipation.map_rig", icon="ARMATURE_DATA")
        row.operator("anticipation.check_rig", icon="CHECKMARK")
        if props.mapped:
            layout.template_list("ANTICIPATION_UL_roles", "", props, "roles", props, "active_role", rows=6)
            item = props.roles[props.active_role] if 0 <= props.active_role < len(props.roles) else None
            if item is not None and item.extra:
                layout.label(text=f"Shares rotation with: {item.extra}")
        else:
            layout.label(text="Not mapped yet", icon="INFO")


CLASSES: tuple[type, ...] = (ANTICIPATION_UL_roles, ANTICIPATION_PT_rig)
