"""Bake Anticipation / Clear Bake (Sections V-A and V-B): the anticipation written as a new action.

Both run from the UI and from a ``blender -b`` Python script through ``bpy.ops`` (no window, area or
region is needed: they read only ``context.scene`` and the active object).  See :mod:`..adapters.bake`.
"""

from __future__ import annotations

import bpy
from bpy.props import EnumProperty, StringProperty

from ..adapters.bake import BakeError, bake_all, clear_bake, results_of
from ..adapters.reaction import ReactionError, check_library
from ..adapters.source import SourceError, source_of
from ..adapters.threat_object import is_threat, scene_threats


def _active(context) -> bpy.types.Object | None:
    obj = getattr(context, "active_object", None)
    if obj is None and getattr(context, "view_layer", None) is not None:
        obj = context.view_layer.objects.active
    return obj


def armature_of(context) -> bpy.types.Object | None:
    """The active armature, or the active threat's target armature."""
    obj = _active(context)
    if obj is None:
        return None
    if obj.type == "ARMATURE":
        return obj
    if is_threat(obj):
        arm = obj.anticipation_threat.target
        return arm if arm is not None and arm.type == "ARMATURE" else None
    return None


class _Progress:
    """The window manager's progress cursor, when there is a window to show it in."""

    def __init__(self, context, total: int) -> None:
        wm = getattr(context, "window_manager", None)
        self.wm = wm if (wm is not None and getattr(context, "window", None) is not None
                         and not bpy.app.background) else None
        if self.wm is not None:
            self.wm.progress_begin(0, max(1, total))

    def __call__(self, done: int, total: int) -> None:
        if self.wm is not None:
            self.wm.progress_update(done)

    def end(self) -> None:
        if self.wm is not None:
            self.wm.progress_end()


def check_reactions(threats: list) -> None:
    """BakeError, before anything is baked, for a threat whose transition needs a reaction library it
    cannot use (Search without one; a library naming no action, empty, or of another rig)."""
    for obj in threats:
        pg = obj.anticipation_threat
        needs = pg.transition == "search" or (pg.transition == "auto" and pg.reaction_library)
        if not pg.physics or not needs:
            continue
        if pg.target is None or pg.target.type != "ARMATURE":
            continue   # the bake says what is wrong with the target
        try:
            check_library(pg.target, pg.reaction_library)
        except ReactionError as exc:
            raise BakeError(f"threat {obj.name!r}: {exc}") from None


def _phases(rep: dict) -> str:
    return ", ".join(f"{p} {f}" for p, f in rep["frames"].items() if f is not None)


class ANTICIPATION_OT_bake(bpy.types.Operator):
    """Bake the anticipation of the active threat (or of every threat aimed at the active armature) into
    a new action; the character's own action is kept untouched"""

    bl_idname = "anticipation.bake"
    bl_label = "Bake Anticipation"
    bl_options = {"REGISTER", "UNDO"}

    threat: StringProperty(
        name="Threat", default="", options={"SKIP_SAVE"},
        description="Bake only the threat Empty of this name (empty: the active threat, or every threat "
        "aimed at the active armature)")
    startle: EnumProperty(
        name="Startle", default="THREAT",
        items=[("THREAT", "As Set", "Each threat's own Startle setting"),
               ("ON", "Startle", "Flinch first, before the sustained pose"),
               ("OFF", "No Startle", "Go straight to the sustained pose")],
        description="Whether the character startles first")

    @classmethod
    def poll(cls, context) -> bool:
        scene = getattr(context, "scene", None)
        if scene is None or not scene_threats(scene):
            cls.poll_message_set("The scene has no threat: add one with Add Threat")
            return False
        return True

    def _threats(self, context) -> tuple[bpy.types.Object | None, list | None]:
        """(armature or None, threats or None for every threat aimed at the armature)."""
        if self.threat:
            obj = bpy.data.objects.get(self.threat)
            if obj is None:
                raise BakeError(f"no object named {self.threat!r}")
            return None, [obj]
        obj = _active(context)
        if is_threat(obj):
            return None, [obj]
        if obj is not None and obj.type == "ARMATURE":
            return obj, None
        raise BakeError("select a threat Empty or the armature it aims at")

    def execute(self, context):
        scene = context.scene
        startle = {"THREAT": None, "ON": True, "OFF": False}[self.startle]
        try:
            armature, threats = self._threats(context)
            count = len(threats) if threats is not None else sum(
                1 for t in scene_threats(scene) if t.anticipation_threat.target == armature)
            check_reactions(threats if threats is not None else [
                t for t in scene_threats(scene) if t.anticipation_threat.target == armature])
            progress = _Progress(context, count)
            try:
                results = bake_all(scene, armature=armature, threats=threats, startle=startle,
                                   physics=None, progress=progress)
            finally:
                progress.end()
        except BakeError as exc:
            self.report({"ERROR"}, f"Bake Anticipation: {exc}")
            return {"CANCELLED"}
        for r in results:
            for w in r.warnings:
                self.report({"WARNING"}, f"{r.threat_obj.name}: {w}")
            rep = r.report
            self.report({"INFO"}, f"{r.threat_obj.name}: baked into {r.action.name!r} ({_phases(rep)}) in "
                                  f"{rep['timings_s']['total']:.2f} s")
            imp = rep.get("impact")
            if imp is not None:
                reaction = imp.get("reaction")
                after = (f"back on the motion capture from frame {imp['return_frame']}" if not reaction else
                         f"into the reaction {reaction['action']!r} (its frame {reaction['frame']:g}) from "
                         f"frame {rep['frames'].get('reaction')}")
                self.report({"INFO"}, f"{r.threat_obj.name}: " + (
                    "the ball touches nothing" if imp["contact_frame"] is None else
                    f"the ball hits the {imp['first_touched']} at frame {imp['contact_frame']}, {after}"))
        return {"FINISHED"}


class ANTICIPATION_OT_clear_bake(bpy.types.Operator):
    """Remove the baked anticipation: give the armature its own action back and delete the baked actions,
    their markers and the threats' paths"""

    bl_idname = "anticipation.clear_bake"
    bl_label = "Clear Bake"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context) -> bool:
        arm = armature_of(context)
        if arm is None:
            cls.poll_message_set("Select a baked armature or one of its threats")
            return False
        try:
            source = source_of(arm).action
        except SourceError:
            cls.poll_message_set(f"{arm.name} has no action")
            return False
        if not results_of(source, arm):
            cls.poll_message_set(f"{arm.name} has no baked anticipation")
            return False
        return True

    def execute(self, context):
        arm = armature_of(context)
        try:
            out = clear_bake(arm, context.scene)
        except BakeError as exc:
            self.report({"ERROR"}, f"Clear Bake: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"{arm.name}: back to its action {out['action']!r}; removed "
                              f"{', '.join(out['removed'])}")
        return {"FINISHED"}


CLASSES: tuple[type, ...] = (ANTICIPATION_OT_bake, ANTICIPATION_OT_clear_bake)
