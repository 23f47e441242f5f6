"""Connect the threat layer to the rig model: facing, floor and scale from the character itself.

The threat properties (:mod:`..properties.threat`) ask :data:`.threat.HOOKS` for the
character's facing at the impact frame, the floor height and the metres per unit.  Their defaults are
rig-agnostic (the armature object's -Y axis, world Z = 0); these read the mapped rig instead: the facing
from hips, shoulders and feet on that frame (Section III-B), the floor from the feet over the clip.
"""

from __future__ import annotations

import bpy
import numpy as np

from . import threat as threat_props
from .analysis import cached_analysis
from .rig import RigError


def _frame_index(analysis, frame: float) -> int:
    return int(np.argmin(np.abs(analysis.data.frames - frame)))


def rig_facing(arm: bpy.types.Object, scene: bpy.types.Scene, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(facing, left) of the character on ``frame``, from its hips, shoulders and feet (Section III-B)."""
    try:
        a = cached_analysis(arm, scene)
    except RigError:
        return threat_props.default_facing(arm, scene, frame)
    i = _frame_index(a, frame)
    facing, left = a.model.frame(a.world[i:i + 1])
    return facing[0], left[0]


def rig_floor(arm: bpy.types.Object | None, scene: bpy.types.Scene) -> float:
    """Floor height (world units) under the character's feet over its clip; world Z = 0 without a rig."""
    if arm is None:
        return threat_props.default_floor(arm, scene)
    try:
        return float(cached_analysis(arm, scene).support.ground)
    except RigError:
        return threat_props.default_floor(arm, scene)


def rig_metres_per_unit(arm: bpy.types.Object) -> float:
    """Metres per world unit of the mapped rig (its character height over its rest height)."""
    try:
        return float(cached_analysis(arm, bpy.context.scene).model.metres_per_unit)
    except RigError:
        return threat_props.default_metres_per_unit(arm)


def rig_target_point(arm: bpy.types.Object, scene: bpy.types.Scene, frame: int,
                     region: str) -> tuple[np.ndarray, str]:
    """(world point, bone) a threat is aimed at on ``frame``, read from the character's own motion.

    The same regions as :func:`.threat.default_target_point`, but from the clip's forward
    kinematics rather than the evaluated pose bones, so that a pose preview or a baked result on the
    armature does not move the target.
    """
    from ..core import threat as core_threat
    from ..core.fk import heads_tails

    try:
        a = cached_analysis(arm, scene)
    except RigError:
        return threat_props.default_target_point(arm, scene, frame, region)
    i = _frame_index(a, frame)
    skel, rm = a.model.skeleton, a.model.role_map
    heads, tails = heads_tails(a.world[i:i + 1], skel)
    region = "head" if region == "auto" else region
    if region == "pelvis":
        b = rm["pelvis"][0]
        return heads[0, skel.index(b)], b
    if region == "chest" and "back" in rm:
        b = rm["back"][0]
        j = skel.index(b)
        return 0.5 * (heads[0, j] + tails[0, j]), b
    b = rm["head"][0]
    j = skel.index(b)
    return core_threat.head_centre(heads[0, j], tails[0, j], a.model.metres_per_unit, a.model.height_m), b


def install() -> None:
    """Point the threat layer's hooks at the rig model."""
    threat_props.HOOKS.facing = rig_facing
    threat_props.HOOKS.floor = rig_floor
    threat_props.HOOKS.target_point = rig_target_point
    threat_props.HOOKS.metres_per_unit = rig_metres_per_unit


def uninstall() -> None:
    """Restore the threat layer's defaults."""
    threat_props.HOOKS.facing = threat_props.default_facing
    threat_props.HOOKS.floor = threat_props.default_floor
    threat_props.HOOKS.target_point = threat_props.default_target_point
    threat_props.HOOKS.metres_per_unit = threat_props.default_metres_per_unit
