"""The source of an armature's motion: which action and slot hold the user's own keys.

An armature may show the user's action, a pose preview (:mod:`.preview`) or a bake result
(:mod:`.bake`); the analysis, the threat's aim, the preview and the bake all read the user's motion
through :func:`source_of`, whatever is shown.  The custom properties that record a preview's and a bake's
origin, and the bake's marker names, are named here once for every module that writes or reads them.

What a preview or a bake was made from and for is stored as ID pointers (custom properties holding the
armature, the actions, the threat Empty), so renaming any of them keeps the link and deleting one leaves
an empty pointer; :func:`linked` reads them, and the names written by earlier versions of the add-on.
"""

from __future__ import annotations

from typing import NamedTuple

import bpy

from .. import compat
from .rig_read import RigError, no_action_message

#: Custom properties on a bake result action.  The three names are what earlier versions relied on
#: (and :mod:`.check` reads); the ``*_ID`` pointers, when present, are what the result is found by.
SOURCE = "anticipation_source"                  # the source (original) action's name when baked
SOURCE_SLOT = "anticipation_source_slot"        # the source's slot identifier on the armature ('' on 4.2)
SOURCE_FAKE_USER = "anticipation_source_fake_user"  # the source's use_fake_user before the first bake
RESULT_THREAT = "anticipation_bake_threat"      # the threat Empty's name when baked
RESULT_ARMATURE = "anticipation_bake_armature"  # the armature's name when baked
SOURCE_ID = "anticipation_source_id"            # the source action (ID pointer)
RESULT_THREAT_ID = "anticipation_bake_threat_id"      # the threat Empty (ID pointer)
RESULT_ARMATURE_ID = "anticipation_bake_armature_id"  # the armature (ID pointer)
RESULT_FLIGHT = "anticipation_bake_flight"      # the object that flies the threat's path (ID pointer)
RESULT_MARKERS = "anticipation_bake_markers"    # the names of the timeline markers the bake put
RESULT_INPUTS = "anticipation_bake_inputs"      # the threat's inputs when baked (see .preview.threat_inputs)
REPORT = "anticipation_bake_report"             # the bake's report (JSON text), for the panel

#: Custom properties on a previewing armature (``*_OF``, ``*_ACTION``, ``*_THREAT``: ID pointers; names
#: in files saved mid-preview by earlier versions).
PREVIEW_OF = "anticipation_preview_of"            # the action shown before the preview
PREVIEW_SLOT = "anticipation_preview_slot"        # its slot's identifier ('' without slots)
PREVIEW_FAKE_USER = "anticipation_preview_fake_user"  # its use_fake_user before the preview
PREVIEW_ACTION = "anticipation_preview_action"    # the preview action
PREVIEW_THREAT = "anticipation_preview_threat"    # the previewed threat Empty
PREVIEW_BASIS = "anticipation_preview_basis"      # the pose bones' channels before the preview
#: Custom property on a preview action: marks it; its value is the armature's name.
PREVIEW_TAG = "anticipation_preview"

#: The bake's phases that get a timeline marker ``<threat>:<phase>``, in time order.
PHASES: tuple[str, ...] = ("recognize", "startle", "sustain", "impact", "return")
#: Markers of later stages (the physics' release) are removed with the bake's on re-bake and clear.
ALL_MARKER_PHASES = PHASES + ("contact", "release", "reaction")


def marker_name(threat_name: str, phase: str) -> str:
    """The timeline marker of a threat's bake phase."""
    return f"{threat_name}:{phase}"


def linked(owner: bpy.types.ID, key: str, collection, pointer_key: str | None = None) -> bpy.types.ID | None:
    """The ID a custom property of ``owner`` refers to: the pointer stored under ``pointer_key`` (or under
    ``key`` itself when it holds one); else, for files of earlier versions, the ID of ``collection`` named
    by the text under ``key``.  None when it was deleted or never stored."""
    if pointer_key is not None and pointer_key in owner:
        return owner[pointer_key]
    value = owner.get(key)
    if value is None or isinstance(value, bpy.types.ID):
        return value
    return collection.get(str(value))


def stored_name(owner: bpy.types.ID, key: str) -> str:
    """The name under ``key``: the referred ID's current name, or the text an earlier version wrote."""
    value = owner.get(key)
    if isinstance(value, bpy.types.ID):
        return value.name
    return "" if value is None else str(value)


def result_source(action: bpy.types.Action) -> bpy.types.Action | None:
    """The source action of a bake result (None when it was deleted)."""
    return linked(action, SOURCE, bpy.data.actions, SOURCE_ID)


def result_armature(action: bpy.types.Action) -> bpy.types.Object | None:
    """The armature a bake result was made for (None when deleted or not recorded)."""
    return linked(action, RESULT_ARMATURE, bpy.data.objects, RESULT_ARMATURE_ID)


def result_threat(action: bpy.types.Action) -> bpy.types.Object | None:
    """The threat Empty a bake result was made for (None when deleted)."""
    return linked(action, RESULT_THREAT, bpy.data.objects, RESULT_THREAT_ID)


class SourceError(RigError):
    """An armature whose own motion cannot be found; the message says how to get it back."""


class Source(NamedTuple):
    """The user's own motion on an armature."""

    action: bpy.types.Action
    slot: str          # its slot identifier on the armature ('' on 4.2)
    fake_user: bool    # its use_fake_user before any preview or bake


def slot_identifier(obj: bpy.types.Object) -> str:
    """The identifier of ``obj``'s assigned action slot ('' on 4.2 or when none is assigned)."""
    ad = obj.animation_data
    if not compat.HAS_SLOTTED_ACTIONS or ad is None or ad.action_slot is None:
        return ""
    return ad.action_slot.identifier


def assign(obj: bpy.types.Object, action: bpy.types.Action | None, slot: str = "") -> None:
    """Show ``action`` (in its slot ``slot`` when given) on ``obj``; None unassigns.

    Assigning the action already shown does nothing: it would only make Blender evaluate it again.
    """
    if action is None:
        if obj.animation_data is not None:
            obj.animation_data.action = None
        return
    wanted = None
    if compat.HAS_SLOTTED_ACTIONS and slot:
        wanted = action.slots.get(slot)
    ad = obj.animation_data
    if (ad is not None and ad.action == action
            and (not compat.HAS_SLOTTED_ACTIONS
                 or (ad.action_slot is not None and (wanted is None or ad.action_slot == wanted)))):
        return
    compat.assign_action(obj, action, wanted)


def is_previewing(obj: bpy.types.Object | None) -> bool:
    """Whether ``obj`` shows a pose preview (it carries the preview's custom properties)."""
    return obj is not None and getattr(obj, "type", None) == "ARMATURE" and PREVIEW_OF in obj


def preview_action(obj: bpy.types.Object) -> bpy.types.Action | None:
    """The preview action of a previewing armature (None if it was removed or is not ours)."""
    if not is_previewing(obj):
        return None
    action = linked(obj, PREVIEW_ACTION, bpy.data.actions)
    return action if action is not None and action.get(PREVIEW_TAG) is not None else None


def original_action(obj: bpy.types.Object) -> bpy.types.Action | None:
    """The action a previewing armature will get back, the user's or a bake result (None if not
    previewing or deleted)."""
    if not is_previewing(obj):
        return None
    return linked(obj, PREVIEW_OF, bpy.data.actions)


def is_bake_result(action: bpy.types.Action | None) -> bool:
    """Whether ``action`` is a bake result (it carries :data:`SOURCE`)."""
    return action is not None and SOURCE in action


def shown(obj: bpy.types.Object) -> Source | None:
    """(action, slot, fake-user flag) of what ``obj`` shows, seen through a pose preview: while it
    previews, the preview's original with its flag from before the preview.  None without an action."""
    if is_previewing(obj):
        action = original_action(obj)
        if action is None:
            return None
        return Source(action, str(obj.get(PREVIEW_SLOT, "")),
                      bool(obj.get(PREVIEW_FAKE_USER, action.use_fake_user)))
    ad = obj.animation_data
    action = ad.action if ad is not None else None
    if action is None:
        return None
    return Source(action, slot_identifier(obj), bool(action.use_fake_user))


def source_of(obj: bpy.types.Object) -> Source:
    """The user's own motion on ``obj``: its active action, the original of a pose preview or the source
    of a bake result (with the slot and fake-user flag stored on the result).

    SourceError when there is none.
    """
    found = shown(obj)
    if found is None and is_previewing(obj):
        raise SourceError(f"armature {obj.name!r} previews a pose but its action "
                          f"{stored_name(obj, PREVIEW_OF) or '(deleted)'!r} is "
                          "gone: End Preview, then assign the motion again")
    if found is None:
        raise SourceError(no_action_message(obj, "bake on"))
    if is_bake_result(found.action):
        src = result_source(found.action)
        if src is None:
            name = stored_name(found.action, SOURCE)
            raise SourceError(f"armature {obj.name!r} shows the bake result {found.action.name!r} but its "
                              f"source action {name!r} is gone: assign the original motion again")
        return Source(src, str(found.action.get(SOURCE_SLOT, "")),
                      bool(found.action.get(SOURCE_FAKE_USER, False)))
    return found
