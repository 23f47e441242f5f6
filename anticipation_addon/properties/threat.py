"""The threat stored on an Empty (``Object.anticipation_threat``), and its Blender side (Section III-A).

The Empty's convention (location at impact = collision point, local +Y = travel) is described in
:mod:`..adapters.threat_object`, which reads, checks and aims threat Empties; this module holds the property
group, its update callbacks and registration.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from ..adapters.reaction import DEFAULT_IMPULSE_THRESHOLD_N_S
from ..adapters.threat_object import ThreatError, aim_object, update_display
from ..core import threat as core_threat
from ..core.threat import PRESETS


def _tag_redraw() -> None:
    wm = getattr(bpy.context, "window_manager", None)
    for win in getattr(wm, "windows", []):
        for area in win.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


# ---------------------------------------------------------------------------------------------------
# Update callbacks (guarded so that one setting another never loops)
# ---------------------------------------------------------------------------------------------------

_BUSY: set[int] = set()


def _tag_threat(pg) -> None:
    """Tag the threat Empty for the depsgraph: live preview (a depsgraph handler) then sees the change of
    any input the pose depends on (a property of the group alone tags nothing)."""
    obj = pg.id_data
    if pg.is_threat and isinstance(obj, bpy.types.Object):
        obj.update_tag()


def _guarded(fn: Callable) -> Callable:
    def update(self, context) -> None:
        key = self.as_pointer()
        if key in _BUSY:
            return
        _BUSY.add(key)
        try:
            fn(self, context)
        finally:
            _BUSY.discard(key)
        _tag_threat(self)
        _tag_redraw()

    update.__name__ = fn.__name__
    update.__doc__ = fn.__doc__
    return update


def _refresh_display(pg, context) -> None:
    obj = pg.id_data
    if pg.is_threat and isinstance(obj, bpy.types.Object) and obj.type == "EMPTY":
        update_display(obj, context.scene)


def _match_preset(pg) -> str:
    for key, pr in PRESETS.items():
        if abs(pr.radius - pg.radius) < 1e-6 and abs(pr.mass - pg.mass) < 1e-6:
            return key
    return "custom"


@_guarded
def _on_preset(pg, context) -> None:
    """A preset sets size, radius and mass."""
    pr = PRESETS.get(pg.preset)
    if pr is None:
        return
    pg.size = pr.size
    pg.radius = pr.radius
    pg.mass = pr.mass
    _refresh_display(pg, context)


@_guarded
def _on_size(pg, context) -> None:
    """Size sets mass (log scale) and radius (between presets); see :mod:`..core.threat`."""
    pg.mass = core_threat.mass_from_size(pg.size)
    pg.radius = core_threat.radius_from_size(pg.size)
    pg.preset = core_threat.preset_at_size(pg.size) or "custom"
    _refresh_display(pg, context)


@_guarded
def _on_radius(pg, context) -> None:
    pg.preset = _match_preset(pg)
    _refresh_display(pg, context)


@_guarded
def _on_mass(pg, context) -> None:
    pg.size = core_threat.size_from_mass(pg.mass)
    pg.preset = _match_preset(pg)


@_guarded
def _on_aim(pg, context) -> None:
    """Azimuth, elevation, distance, region, impact frame or target changed: re-aim if Keep Aimed."""
    obj = pg.id_data
    if not (pg.is_threat and pg.keep_aimed and isinstance(obj, bpy.types.Object)):
        return
    try:
        pg.status = aim_object(obj, context.scene)
    except ThreatError as exc:
        pg.status = str(exc)


@_guarded
def _on_target(pg, context) -> None:
    _refresh_display(pg, context)
    obj = pg.id_data
    if pg.is_threat and pg.keep_aimed and pg.target is not None and isinstance(obj, bpy.types.Object):
        try:
            pg.status = aim_object(obj, context.scene)
        except ThreatError as exc:
            pg.status = str(exc)


@_guarded
def _on_input(pg, context) -> None:
    """Speed, recognition time, startle or brace offset changed: only the tag (see :func:`_guarded`)."""


def _poll_armature(self, obj) -> bool:
    return obj is not None and obj.type == "ARMATURE"


_VB = PRESETS["volleyball"]
PRESET_ITEMS = [("custom", "Custom", "Radius and mass as entered")] + [
    (k, p.label, f"{p.label}: radius {p.radius * 100:.1f} cm, {p.mass:g} kg (size {p.size:.2f})")
    for k, p in PRESETS.items()
]
TRANSITION_ITEMS = [
    ("return", "Return", "Blend the simulated response back to the motion capture"),
    ("search", "Search", "Blend into the best-matching frame of the reaction library"),
    ("auto", "Auto", "Into the reaction library when the contact impulse exceeds the threshold, else "
     "back to the motion capture"),
]
REGION_ITEMS = [
    ("auto", "Auto", "The head (the rules are made for impacts to the head)"),
    ("head", "Head", "The head's centre"),
    ("chest", "Chest", "The middle of the back (chest) bone"),
    ("pelvis", "Pelvis", "The pelvis"),
]


class ANTICIPATION_PG_threat(bpy.types.PropertyGroup):
    """A threat (Section III-A) on an Empty: its location is the collision point, its +Y the travel."""

    is_threat: BoolProperty(name="Is Threat", default=False, options={"HIDDEN"},
                            description="This Empty is an Anticipation threat")
    target: PointerProperty(type=bpy.types.Object, name="Target", poll=_poll_armature, update=_on_target,
                            description="The armature the threat is thrown at")
    speed: FloatProperty(
        name="Speed (m/s)", default=core_threat.DEFAULT_SPEED, min=0.0, max=core_threat.SPEED_HARD_RANGE[1],
        soft_min=core_threat.SPEED_SOFT_RANGE[0], soft_max=core_threat.SPEED_SOFT_RANGE[1], update=_on_input,
        description="Speed at impact in metres per second; 23-30 m/s is a spiked volleyball",
    )
    preset: EnumProperty(name="Preset", items=PRESET_ITEMS, default="volleyball", update=_on_preset,
                         description="A real ball: sets size, radius and mass")
    size: FloatProperty(
        name="Size", default=_VB.size, min=0.0, max=1.0, subtype="FACTOR", update=_on_size,
        description="Relative size, 0 = beach ball (light) to 1 = medicine ball (heavy), on a log-mass "
        "scale; larger threats turn, recoil and pull the block in more",
    )
    radius: FloatProperty(name="Radius (m)", default=_VB.radius, min=0.005, max=2.0, soft_max=0.5,
                          precision=3, update=_on_radius, description="Radius of the threat in metres")
    mass: FloatProperty(name="Mass (kg)", default=_VB.mass, min=0.001, max=100.0, soft_max=10.0,
                        precision=3, update=_on_mass, description="Mass of the threat in kilograms")
    ttc: FloatProperty(
        name="Recognition Time (s)", default=core_threat.DEFAULT_TTC, min=0.0, max=5.0,
        soft_min=core_threat.TTC_RANGE[0], soft_max=core_threat.TTC_RANGE[1], precision=3, update=_on_input,
        description="Time to contact: how long before the impact the character sees the threat; "
        "0.25-1.0 s, values outside are clamped",
    )
    impact_frame: IntProperty(name="Impact Frame", default=1, update=_on_aim,
                              description="Scene frame at which the threat reaches the collision point")
    startle: BoolProperty(name="Startle", default=False, update=_on_input,
                          description="Flinch first, before the sustained pose")
    brace_offset: FloatProperty(
        name="Brace Offset (m)", default=core_threat.DEFAULT_BRACE_OFFSET, min=0.0, max=1.0, precision=3,
        update=_on_input,
        description="How far the desired centre of mass moves toward the threat to brace",
    )
    physics: BoolProperty(name="Physics", default=True,
                          description="Simulate the impact with Blender's rigid bodies after the "
                          "anticipation, then blend back to the motion capture or into a reaction")
    tension: FloatProperty(name="Tension", default=0.5, min=0.0, max=1.0, subtype="FACTOR",
                           description="How firmly the character holds its pose against the hit: 0 relaxed, "
                           "1 tense (the joint springs' stiffness)")
    physics_delay: FloatProperty(name="Delay (s)", default=0.05, min=0.0, max=0.5, precision=3,
                                 description="The least time simulated after the first contact, before the "
                                 "return to the motion capture")
    transition: EnumProperty(
        name="Transition", items=TRANSITION_ITEMS, default="return",
        description="What follows the simulated impact: the motion capture again, or a reaction clip")
    reaction_library: StringProperty(
        name="Reaction Library", default="",
        description="The reaction library: the actions whose custom property anticipation_reaction is "
        "this name (a stagger, a fall); Search and Auto blend into its best-matching frame")
    impulse_threshold: FloatProperty(
        name="Impulse Threshold (N s)", default=DEFAULT_IMPULSE_THRESHOLD_N_S, min=0.0, soft_max=200.0,
        precision=1,
        description="Auto: a contact impulse above this goes into the reaction library (a volleyball at "
        "26 m/s gives about 7 N s, a 5 kg medicine ball at 30 m/s about 60 N s)")
    target_region: EnumProperty(name="Target Region", items=REGION_ITEMS, default="auto", update=_on_aim,
                                description="The body region the threat is aimed at")
    azimuth: FloatProperty(
        name="Azimuth", default=0.0, subtype="ANGLE", min=-2 * math.pi, max=2 * math.pi,
        soft_min=-math.pi, soft_max=math.pi, update=_on_aim,
        description="Where the threat comes from, about the character at the impact frame: 0 = straight in "
        "front, +90 = from the character's left, 180 = from behind, -90 = from the right",
    )
    elevation: FloatProperty(
        name="Elevation", default=0.0, subtype="ANGLE", min=-math.pi / 2, max=math.pi / 2, update=_on_aim,
        description="Angle above the horizontal the threat comes from (positive = from above)",
    )
    distance: FloatProperty(
        name="Distance (m)", default=core_threat.DEFAULT_AIM_DISTANCE, min=0.0, max=10.0, soft_max=2.0,
        precision=3, update=_on_aim,
        description="Distance in metres from the target point to the threat's centre at impact",
    )
    keep_aimed: BoolProperty(
        name="Keep Aimed", default=True, update=_on_aim,
        description="Re-aim the threat whenever the aim, region, impact frame or target changes",
    )
    status: StringProperty(name="Status", default="", description="The last aim result")


CLASSES: tuple[type, ...] = (ANTICIPATION_PG_threat,)
