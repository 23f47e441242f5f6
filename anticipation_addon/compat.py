"""Differences between the Blender versions we support (4.2 LTS to 5.0).

Actions changed shape in that range:

* 4.2 and 4.3: legacy actions, F-Curves directly in ``action.fcurves`` (``fcurves.new(...,
  action_group=)``).
* 4.4 and 4.5: slotted, layered actions (``action.slots``, ``action.layers[i].strips[j]``,
  ``strip.channelbag(slot)``) next to a legacy ``action.fcurves`` proxy; ``bpy_extras.anim_utils`` has
  no ``action_ensure_channelbag_for_slot`` yet, so the layer, strip and channelbag are made by hand.
* 5.0: slotted actions only; ``Action.fcurves`` is gone.

Everything else in the add-on goes through the few functions here.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import bpy

#: Whether this Blender has slotted, layered actions (4.4+).
HAS_SLOTTED_ACTIONS: bool = "slots" in bpy.types.Action.bl_rna.properties
#: Whether this Blender still has the legacy ``Action.fcurves`` (4.2 to 4.5).
HAS_LEGACY_FCURVES: bool = "fcurves" in bpy.types.Action.bl_rna.properties


def is_layered(action: bpy.types.Action) -> bool:
    """True when ``action``'s keys live in layers/strips/channelbags (always on 5.0)."""
    if not HAS_SLOTTED_ACTIONS:
        return False
    if not HAS_LEGACY_FCURVES:
        return True
    return len(action.layers) > 0 or len(action.slots) > 0


def object_slot(action: bpy.types.Action, obj: bpy.types.Object | None):
    """The slot of ``action`` that animates ``obj`` (None on 4.2 or when there is none).

    The object's assigned slot when ``action`` is its active action; else the slot named after the
    object or after the object's last assigned slot; else the first slot for objects.
    """
    if not HAS_SLOTTED_ACTIONS or not len(action.slots):
        return None
    ad = getattr(obj, "animation_data", None)
    if ad is not None and ad.action == action and ad.action_slot is not None:
        return ad.action_slot
    wanted = []
    if obj is not None:
        wanted.append("OB" + obj.name)
        if ad is not None and ad.last_slot_identifier:
            wanted.append(ad.last_slot_identifier)
    for ident in wanted:
        slot = action.slots.get(ident)
        if slot is not None:
            return slot
    for slot in action.slots:
        if slot.target_id_type in ("OBJECT", "UNSPECIFIED"):
            return slot
    return None


def channelbag_for_slot(action: bpy.types.Action, slot):
    """The first channelbag of ``slot`` in ``action``'s layers and strips, or None."""
    if slot is None:
        return None
    for layer in action.layers:
        for strip in layer.strips:
            bag = strip.channelbag(slot)
            if bag is not None:
                return bag
    return None


def fcurves_of(action: bpy.types.Action, obj: bpy.types.Object | None = None) -> list:
    """The F-Curves of ``action`` that animate ``obj`` (its slot on 4.4+/5.0, all of them on 4.2)."""
    if is_layered(action):
        bag = channelbag_for_slot(action, object_slot(action, obj))
        return [] if bag is None else list(bag.fcurves)
    return list(action.fcurves)


#: The data path of the template curve :meth:`FCurveWriter.keyed` copies (removed before it returns).
_TEMPLATE_PATH = "__anticipation_template__"


class FCurveWriter:
    """Creates F-Curves in a new action for one object, whatever the Blender version.

    On 4.4+/5.0 it makes a slot for the object, a layer, a keyframe strip and the slot's channelbag;
    on 4.2 it writes the legacy ``action.fcurves``.  ``new(data_path, index, group)`` returns the curve;
    :meth:`keyed` makes curves that come with their keys.
    """

    def __init__(self, action: bpy.types.Action, obj: bpy.types.Object) -> None:
        self.action = action
        self.slot = None
        try:
            action.id_root = "OBJECT"  # 4.2: bind the action to objects (gone from later versions)
        except (AttributeError, TypeError):
            pass
        if HAS_SLOTTED_ACTIONS:
            self.slot = action.slots.new(id_type="OBJECT", name=obj.name)
            self.bag = _ensure_channelbag(action, self.slot)
            self._curves = self.bag.fcurves
            self._groups = getattr(self.bag, "groups", None)
            self._group_kw = "group_name"
        else:
            self.bag = None
            self._curves = action.fcurves
            self._groups = action.groups
            self._group_kw = "action_group"
        # A channelbag's fcurves.new_from_fcurve copies a curve, keys and all, in C (checked on 5.0;
        # 4.4 and 4.5 keep making curves one by one).
        self._copy = (getattr(self._curves, "new_from_fcurve", None)
                      if self.bag is not None and bpy.app.version >= (5, 0, 0) else None)
        self._found_groups: dict = {}

    def new(self, data_path: str, index: int, group: str):
        try:
            return self._curves.new(data_path, index=index, **{self._group_kw: group})
        except TypeError:  # a version whose fcurves.new takes no group: attach it by hand
            curve = self._curves.new(data_path, index=index)
            if self._groups is not None:
                curve.group = self._group(group)
            return curve

    def _group(self, name: str):
        """The action group ``name``, found or made as ``fcurves.new(group_name=)`` does."""
        found = self._found_groups.get(name)
        if found is None:
            found = self._found_groups[name] = self._groups.get(name) or self._groups.new(name)
        return found

    @contextlib.contextmanager
    def keyed(self, count: int, settings: dict) -> Iterator[Callable]:
        """``make(data_path, index, group)``: a new curve (as :meth:`new` makes it) holding ``count`` keys
        with the per-key ``settings`` (``foreach_set`` name -> values, the same for every curve), the
        rest as ``keyframe_points.add`` leaves them; the caller sets their ``co``.

        Where the channelbag can copy curves (5.0), each is a copy (``fcurves.new_from_fcurve``) of one
        template curve keyed here with ``keyframe_points.add`` and ``foreach_set`` (removed on exit):
        Blender duplicates its keys instead of initialising them and setting every setting on every
        curve; the curves, keys and groups are the ones :meth:`new`, ``keyframe_points.add`` and
        ``foreach_set`` make one by one (elsewhere, what it does).
        """
        if self._copy is None or self._groups is None:
            def make(data_path: str, index: int, group: str):
                curve = self.new(data_path, index, group)
                points = curve.keyframe_points
                points.add(count)
                for name, values in settings.items():
                    points.foreach_set(name, values)
                return curve

            yield make
            return
        made: list = []   # the template, once made (on the first curve)
        copy = self._copy

        def make(data_path: str, index: int, group: str):
            if not made:
                made.append(self._curves.new(_TEMPLATE_PATH, index=0))
                points = made[0].keyframe_points
                points.add(count)
                for name, values in settings.items():
                    points.foreach_set(name, values)
            template = made[0]
            template.array_index = index   # the copy's index
            curve = copy(template, data_path=data_path)   # appended, in no group
            if group:
                curve.group = self._group(group)
            return curve

        try:
            yield make
        finally:
            if made:
                self._curves.remove(made[0])


def _ensure_channelbag(action: bpy.types.Action, slot):
    try:
        from bpy_extras.anim_utils import action_ensure_channelbag_for_slot
    except ImportError:  # 4.4 and 4.5: build the layer, strip and channelbag by hand
        action_ensure_channelbag_for_slot = None
    if action_ensure_channelbag_for_slot is not None:
        return action_ensure_channelbag_for_slot(action, slot)
    layer = action.layers[0] if len(action.layers) else action.layers.new("Layer")
    strip = layer.strips[0] if len(layer.strips) else layer.strips.new(type="KEYFRAME")
    bag = strip.channelbag(slot)
    return bag if bag is not None else strip.channelbags.new(slot)


def assign_action(obj: bpy.types.Object, action: bpy.types.Action, slot=None) -> None:
    """Make ``action`` (and ``slot`` on 4.4+/5.0) the active action of ``obj``."""
    ad = obj.animation_data or obj.animation_data_create()
    ad.action = action
    if HAS_SLOTTED_ACTIONS:
        if slot is None:
            slot = object_slot(action, obj)
        if slot is not None and ad.action_slot != slot:
            ad.action_slot = slot


def bake_options(**kwargs):
    """``bpy_extras.anim_utils.BakeOptions`` with every field given (defaults False), on all versions."""
    import dataclasses

    from bpy_extras.anim_utils import BakeOptions

    fields = {f.name: False for f in dataclasses.fields(BakeOptions)}
    fields.update({k: v for k, v in kwargs.items() if k in fields})
    return BakeOptions(**fields)
