"""The Bake panel (3D View sidebar, tab "Anticipation"): Bake Anticipation, Clear Bake, the last bake."""

from __future__ import annotations

import bpy

from ..adapters.bake import is_out_of_date, last_report
from ..adapters.source import is_bake_result
from ..operators.bake import armature_of
from .common import SidebarPanel


class ANTICIPATION_PT_bake(SidebarPanel, bpy.types.Panel):
    """Bake (Sections V-A and V-B): the anticipation as a new action, markers and the threat's path."""

    bl_idname = "ANTICIPATION_PT_bake"
    bl_label = "Bake"


    def draw(self, context):
        layout = self.layout
        threat = context.active_object
        pg = getattr(threat, "anticipation_threat", None)
        if pg is not None and pg.is_threat:
            row = layout.row(align=True)
            row.prop(pg, "physics")
            sub = row.row(align=True)
            sub.active = pg.physics
            sub.prop(pg, "tension")
            sub.prop(pg, "physics_delay", text="Delay")
            col = layout.column(align=True)
            col.active = pg.physics
            col.row(align=True).prop(pg, "transition", expand=True)
            sub = col.column(align=True)
            sub.active = pg.physics and pg.transition != "return"
            sub.prop(pg, "reaction_library", text="Library", icon="ACTION")
            row = sub.row(align=True)
            row.active = pg.physics and pg.transition == "auto"
            row.prop(pg, "impulse_threshold", text="Threshold (N s)")
        row = layout.row(align=True)
        row.operator("anticipation.bake", icon="RENDER_ANIMATION")
        row.operator("anticipation.clear_bake", text="Clear", icon="X")
        arm = armature_of(context)
        ad = arm.animation_data if arm is not None else None
        action = ad.action if ad is not None else None
        if not is_bake_result(action):
            layout.label(text="Not baked", icon="INFO")
            return
        try:
            rep = last_report(action)
        except Exception as exc:  # the panel must draw whatever state the file is in
            layout.label(text=f"Cannot read the bake report: {exc}", icon="ERROR")
            return
        if not rep:
            layout.label(text=f"{action.name}: no report", icon="INFO")
            return
        if is_out_of_date(action):
            layout.label(text="The threat changed since this bake: Bake again to use it", icon="ERROR")
        box = layout.box()
        col = box.column(align=True)
        col.label(text=f"{rep.get('name', '?')} in {action.name}", icon="ACTION")
        for phase, frame in rep.get("frames", {}).items():
            if frame is not None:
                col.label(text=f"{phase.capitalize()}: frame {frame}")
        imp = rep.get("impact")
        if imp is not None:
            col.label(text="Physics: no contact" if imp.get("contact_frame") is None else
                      f"Physics: hits the {imp.get('first_touched')} at frame {imp.get('contact_frame')}")
            reaction = imp.get("reaction")
            if reaction:
                col.label(text=f"Reaction: {reaction.get('action')} from its frame "
                               f"{reaction.get('frame', 0):g}")
        bal = rep.get("balance", {})
        col.label(text=f"Balance: {bal.get('iterations', 0)} iterations"
                       + ("" if bal.get("converged", True) else ", NOT converged"))
        t = rep.get("timings_s", {})
        if t:
            col.label(text=f"Baked in {t.get('total', 0):.2f} s (synthesis {t.get('synthesis', 0):.2f} s)")
        for w in rep.get("warnings", [])[:3]:
            layout.label(text=w, icon="INFO")


CLASSES: tuple[type, ...] = (ANTICIPATION_PT_bake,)
