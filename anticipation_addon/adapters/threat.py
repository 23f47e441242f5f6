"""Reading and placing threat Empties (``Object.anticipation_threat``) for the core (Section III-A).

Convention (drawn by :mod:`..overlay`): a threat is an Empty object with ``anticipation_threat.is_threat``
set.  Its **world location at the impact frame is the collision point** (the threat's centre at impact)
and its **local +Y axis is the direction of travel at impact**; local +Z is kept as close to world up as
the direction allows (:func:`..core.threat.travel_basis`).  The Empty is displayed as a sphere whose
size is the threat's radius converted to Blender units with the target rig's metres per unit.  The
Empty is not meant to be animated: its transform is read as it is now.

The aim controls (azimuth, elevation, distance) place the Empty relative to the target armature's
facing and target point at the impact frame.  Those two come from :data:`HOOKS`, which the rig model
replaces (:mod:`.hooks`); until then facing is the armature object's -Y axis.  The property group
itself, its update callbacks and its registration are in :mod:`..properties.threat`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import bpy
import numpy as np

from ..core import threat as core_threat
from ..core.threat import Threat, ThreatCheck

UP = np.array([0.0, 0.0, 1.0])


class ThreatError(ValueError):
    """A threat that cannot be aimed or evaluated; the message says what is wrong and how to fix it."""


# ---------------------------------------------------------------------------------------------------
# Rig queries (replaceable hooks)
# ---------------------------------------------------------------------------------------------------

def _bone_world(arm: bpy.types.Object, scene: bpy.types.Scene, frame: int,
                names: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World (head, tail) of pose bones ``names`` at scene ``frame``; the current frame is restored."""
    cur, sub = scene.frame_current, scene.frame_subframe
    moved = frame != cur or sub != 0.0
    if moved:
        scene.frame_set(int(frame))
    try:
        mw = np.array(arm.matrix_world, float)
        out = {}
        for n in names:
            pb = arm.pose.bones[n]
            h = mw @ np.array([*pb.head, 1.0])
            t = mw @ np.array([*pb.tail, 1.0])
            out[n] = (h[:3], t[:3])
        return out
    finally:
        if moved:
            scene.frame_set(cur, subframe=sub)


def _world_scale(obj: bpy.types.Object) -> float:
    """Mean scale of ``obj``'s world matrix (the factor from its local units to world units)."""
    m = np.array(obj.matrix_world, float)[:3, :3]
    s = float(np.mean(np.linalg.norm(m, axis=0)))
    return s if s > 0.0 and math.isfinite(s) else 1.0


def _character_height(arm: bpy.types.Object) -> float:
    props = getattr(arm, "anticipation_rig", None)
    return float(props.character_height) if props is not None else 1.75


def _role_bones(arm: bpy.types.Object) -> dict[str, list[str]]:
    """The armature's role map: the stored one, else the automatic one, else {} (see fallbacks)."""
    try:
        from ..adapters.rig import stored_role_map

        stored = stored_role_map(arm)
        if stored:
            return stored
    except Exception:  # the rig adapter may be unfinished; fall back below
        pass
    try:
        from ..adapters.armature import skeleton_from_armature
        from ..core.mapping import auto_map

        return auto_map(skeleton_from_armature(arm))
    except Exception:  # auto_map raises MappingError on rigs it cannot read
        return {}


def _highest_bone(arm: bpy.types.Object) -> str:
    """The bone reaching highest in the rest pose (the head of a standing rig), armature space."""
    return max(arm.data.bones, key=lambda b: max(b.head_local.z, b.tail_local.z)).name


def _root_bone(arm: bpy.types.Object) -> str:
    return next(b.name for b in arm.data.bones if b.parent is None)


def default_facing(arm: bpy.types.Object, scene: bpy.types.Scene,
                   frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(facing, left): the character's horizontal forward and left axes in world coordinates at ``frame``.

    Blender rigs usually face -Y, so the default is the armature object's -Y axis made horizontal.
    """
    # TODO(lead): use core.frame.character_frame (facing from hips, shoulders and feet at ``frame``).
    m = np.array(arm.matrix_world, float)[:3, :3]
    f = -m[:, 1]
    f[2] = 0.0
    n = float(np.linalg.norm(f))
    if n < 1e-9:
        raise ThreatError(f"armature {arm.name!r} is tipped over (its -Y axis is vertical): cannot tell "
                          "which way the character faces")
    f = f / n
    return f, np.cross(UP, f)


def default_metres_per_unit(arm: bpy.types.Object) -> float:
    """Metres per *world* unit at the armature: the rig model's scale, else a rest-pose estimate.

    The rig model measures its rest height in world space (object scale included), so its
    ``metres_per_unit`` is per world unit, as the threat needs.  Without a rig model (a rig that cannot
    be mapped) the fallback divides the character height (``anticipation_rig.character_height``, 1.75 m
    by default) by the world-space height of the rest pose's bones.
    """
    rig = getattr(arm, "anticipation_rig", None)
    roles = tuple((r.role, r.bone, r.extra) for r in rig.roles) if rig is not None and rig.mapped else ()
    key = (arm.as_pointer(), _character_height(arm), tuple(np.array(arm.matrix_world, float).ravel()),
           len(arm.data.bones), roles)
    hit = _MPU_CACHE.get(key)
    if hit is not None:
        return hit
    mpu = None
    try:
        from ..adapters.rig import rig_model

        mpu = float(rig_model(arm).metres_per_unit)
    except Exception:  # the rig cannot be mapped: estimate below
        mpu = None
    if mpu is None or not (mpu > 0.0 and math.isfinite(mpu)):
        mw = np.array(arm.matrix_world, float)
        bones = arm.data.bones
        pts = np.array([tuple(b.head_local) for b in bones] + [tuple(b.tail_local) for b in bones])
        zs = (pts @ mw[:3, :3].T)[:, 2]
        height = float(zs.max() - zs.min())
        if not height > 0.0:
            raise ThreatError(f"armature {arm.name!r} has no height: cannot tell its units")
        mpu = _character_height(arm) / height
    if len(_MPU_CACHE) > 64:
        _MPU_CACHE.clear()
    _MPU_CACHE[key] = mpu
    return mpu


_MPU_CACHE: dict[tuple, float] = {}


def default_target_point(arm: bpy.types.Object, scene: bpy.types.Scene, frame: int,
                         region: str) -> tuple[np.ndarray, str]:
    """(point in world units, description) of the body region a threat is aimed at, at ``frame``.

    'head' (and 'auto': the paper's rules are defined for the head, Section III) is the head's centre
    (:func:`..core.threat.head_centre` from the head bone); 'chest' the middle of the back bone;
    'pelvis' the pelvis bone's head.  Bones come from the role map (stored, else automatic); without
    one, the rest pose's highest bone stands for the head and the root bone for the pelvis.
    """
    roles = _role_bones(arm)
    region = "head" if region == "auto" else region
    if region == "head":
        bone = roles.get("head", [None])[0] or _highest_bone(arm)
        h, t = _bone_world(arm, scene, frame, [bone])[bone]
        return core_threat.head_centre(h, t, HOOKS.metres_per_unit(arm), _character_height(arm)), bone
    if region == "pelvis":
        bone = roles.get("pelvis", [None])[0] or _root_bone(arm)
        return _bone_world(arm, scene, frame, [bone])[bone][0], bone
    if region == "chest":
        bone = roles.get("back", [None])[0]
        if bone:
            h, t = _bone_world(arm, scene, frame, [bone])[bone]
            return 0.5 * (h + t), bone
        hb, pb = _highest_bone(arm), _root_bone(arm)
        w = _bone_world(arm, scene, frame, [hb, pb])
        return 0.6 * w[hb][0] + 0.4 * w[pb][0], f"between {hb} and {pb}"
    raise ThreatError(f"unknown target region {region!r}")


def default_floor(arm: bpy.types.Object | None, scene: bpy.types.Scene) -> float:
    """Floor height in world units (world Z = 0)."""
    return 0.0


@dataclass
class RigHooks:
    """How the threat asks the rig for its frame, target point, scale and floor; the lead may replace them.

    facing(arm, scene, frame) -> (facing, left) horizontal world unit vectors;
    target_point(arm, scene, frame, region) -> (world point in units, bone description);
    metres_per_unit(arm) -> metres per world unit; floor(arm_or_None, scene) -> floor Z in world units.
    """

    facing: Callable = default_facing
    target_point: Callable = default_target_point
    metres_per_unit: Callable = default_metres_per_unit
    floor: Callable = default_floor


HOOKS = RigHooks()


# ---------------------------------------------------------------------------------------------------
# Reading and placing threat Empties
# ---------------------------------------------------------------------------------------------------

def is_threat(obj: bpy.types.Object | None) -> bool:
    """Whether ``obj`` is a threat Empty."""
    return obj is not None and obj.type == "EMPTY" and getattr(obj, "anticipation_threat", None) is not None \
        and obj.anticipation_threat.is_threat


def scene_threats(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    """Every threat Empty in ``scene``."""
    return [o for o in scene.objects if is_threat(o)]


def target_armature(obj: bpy.types.Object, scene: bpy.types.Scene) -> bpy.types.Object:
    """The threat's target armature, or a ThreatError saying why there is none."""
    arm = obj.anticipation_threat.target
    if arm is None:
        raise ThreatError(f"threat {obj.name!r} has no target armature: pick one in the Threat panel")
    if arm.type != "ARMATURE":
        raise ThreatError(f"threat {obj.name!r}: target {arm.name!r} is not an armature")
    if scene is not None and scene.objects.get(arm.name) is not arm:
        raise ThreatError(f"threat {obj.name!r}: target armature {arm.name!r} is not in scene "
                          f"{scene.name!r} (was it deleted?)")
    if not arm.data.bones:
        raise ThreatError(f"threat {obj.name!r}: target armature {arm.name!r} has no bones")
    return arm


def threat_metres_per_unit(obj: bpy.types.Object, scene: bpy.types.Scene | None) -> tuple[float, str | None]:
    """(metres per world unit, warning): the target rig's scale, else the scene unit scale + warning."""
    try:
        return float(HOOKS.metres_per_unit(target_armature(obj, scene))), None
    except ThreatError as exc:
        scale = float(scene.unit_settings.scale_length) if scene is not None else 1.0
        return scale, f"{exc}; using the scene's unit scale (1 unit = {scale:g} m)"


def threat_from_object(obj: bpy.types.Object, scene: bpy.types.Scene | None = None) -> Threat:
    """The pure :class:`~..core.threat.Threat` of a threat Empty (unvalidated, values as entered)."""
    scene = scene or bpy.context.scene
    p = obj.anticipation_threat
    mw = np.array(obj.matrix_world, float)
    mpu, _ = threat_metres_per_unit(obj, scene)
    return Threat(
        collision_point=mw[:3, 3], direction=mw[:3, 1], speed=p.speed, radius=p.radius, mass=p.mass,
        ttc=p.ttc, impact_frame=p.impact_frame, startle=p.startle, brace_offset=p.brace_offset,
        target_region=p.target_region, size=p.size, metres_per_unit=mpu,
    )


def check_object(obj: bpy.types.Object, scene: bpy.types.Scene | None = None) -> ThreatCheck:
    """Validate a threat Empty: the core checks plus a usable target armature."""
    scene = scene or bpy.context.scene
    threat = threat_from_object(obj, scene)
    floor = None
    extra: list[str] = []
    try:
        arm = target_armature(obj, scene)
        floor = HOOKS.floor(arm, scene)
    except ThreatError as exc:
        extra.append(str(exc))
        floor = HOOKS.floor(None, scene)
    check = core_threat.validate(threat, floor_z=floor)
    if not extra:
        extra = _timing_errors(obj, scene, check)
    if extra:
        check.errors[:0] = extra
        check.threat = None
    return check


def _timing_errors(obj: bpy.types.Object, scene: bpy.types.Scene, check: ThreatCheck) -> list[str]:
    """The impact must fall inside the target's action; a recognition before its start is a warning."""
    arm = obj.anticipation_threat.target
    ad = arm.animation_data
    if ad is None or ad.action is None:
        return []
    start, end = (float(f) for f in ad.action.frame_range)
    frame = obj.anticipation_threat.impact_frame
    if not start <= frame <= end:
        return [f"impact frame {frame} is outside the action {ad.action.name!r} of {arm.name!r} "
                f"(frames {start:g}-{end:g})"]
    if check.threat is not None:
        fps = scene.render.fps / scene.render.fps_base
        seen = check.threat.recognition_frame(fps)
        if seen < start:
            check.warnings.append(f"the threat is seen at frame {seen:.1f}, before the action starts "
                                  f"(frame {start:g}): the character has less than the TTC to react")
    return []


def set_travel(obj: bpy.types.Object, point: np.ndarray, travel: np.ndarray) -> None:
    """Place the Empty: world location ``point`` (units), local +Y along ``travel``; its scale is kept."""
    from mathutils import Matrix

    scale = np.linalg.norm(np.array(obj.matrix_world, float)[:3, :3], axis=0)
    scale = np.where(scale > 0.0, scale, 1.0)
    m = np.eye(4)
    m[:3, :3] = core_threat.travel_basis(travel) * scale
    m[:3, 3] = point
    obj.matrix_world = Matrix(m.tolist())


def update_display(obj: bpy.types.Object, scene: bpy.types.Scene | None = None) -> None:
    """Show the Empty as a sphere of the threat's radius (metres converted to the rig's units)."""
    scene = scene or bpy.context.scene
    mpu, _ = threat_metres_per_unit(obj, scene)
    obj.empty_display_type = "SPHERE"
    size = obj.anticipation_threat.radius / mpu / _world_scale(obj)
    if size > 0.0 and math.isfinite(size):
        obj.empty_display_size = size


def aim_object(obj: bpy.types.Object, scene: bpy.types.Scene | None = None) -> str:
    """Re-aim a threat Empty from its azimuth, elevation and distance; returns a one-line summary.

    The collision point is ``distance`` metres from the target region's point at the impact frame, in
    the direction given by azimuth/elevation relative to the character's facing at that frame
    (:func:`..core.threat.aim_collision_point`); the threat travels toward the target.  Raises
    ThreatError (and changes nothing) on a missing target or bad aim values.
    """
    scene = scene or bpy.context.scene
    p = obj.anticipation_threat
    arm = target_armature(obj, scene)
    values = {"azimuth": p.azimuth, "elevation": p.elevation, "distance": p.distance}
    for name, v in values.items():
        if not math.isfinite(v):
            raise ThreatError(f"threat {obj.name!r}: {name} is not a number")
    if p.distance < 0.0:
        raise ThreatError(f"threat {obj.name!r}: distance {p.distance:g} m must not be negative")
    frame = int(p.impact_frame)
    try:
        facing, left = HOOKS.facing(arm, scene, frame)
        target, bone = HOOKS.target_point(arm, scene, frame, p.target_region)
        mpu = float(HOOKS.metres_per_unit(arm))
    except ThreatError:
        raise
    except (KeyError, ValueError, IndexError) as exc:  # a stale role map, a rig the hooks cannot read
        raise ThreatError(f"threat {obj.name!r}: cannot find the target on {arm.name!r}: {exc}") from None
    point, travel = core_threat.aim_collision_point(
        target, math.degrees(p.azimuth), math.degrees(p.elevation), p.distance, facing, left, mpu)
    if not (np.all(np.isfinite(point)) and np.all(np.isfinite(travel))):
        raise ThreatError(f"threat {obj.name!r}: the aim gave no finite position (check the rig's pose "
                          f"at frame {frame})")
    set_travel(obj, point, travel)
    update_display(obj, scene)
    return (f"{obj.name}: aimed at {bone} of {arm.name} at frame {frame} from azimuth "
            f"{math.degrees(p.azimuth):.0f} deg, elevation {math.degrees(p.elevation):.0f} deg, "
            f"{p.distance:.2f} m away (1 unit = {mpu:.4g} m)")
