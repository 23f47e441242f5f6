"""Read a Blender armature object into a pure :class:`~..core.skeleton.Skeleton`."""

from __future__ import annotations

import bpy
import numpy as np

from ..core.skeleton import Skeleton


def _topological(bones) -> list:
    """Bones ordered parents first (Blender's own order already is, but do not rely on it)."""
    out, seen = [], set()

    def visit(b) -> None:
        if b.name in seen:
            return
        if b.parent is not None:
            visit(b.parent)
        seen.add(b.name)
        out.append(b)

    for b in bones:
        visit(b)
    return out


def skeleton_from_armature(obj: bpy.types.Object) -> Skeleton:
    """The rest skeleton of armature object ``obj``, with its pose bones' rotation modes.

    Raises ValueError with a clear message if ``obj`` is not an armature or has no bones.
    """
    if obj is None or obj.type != "ARMATURE":
        raise ValueError(f"{getattr(obj, 'name', 'nothing')!r} is not an armature")
    bones = _topological(obj.data.bones)
    if not bones:
        raise ValueError(f"armature {obj.name!r} has no bones")
    names = [b.name for b in bones]
    index = {n: i for i, n in enumerate(names)}
    parents = np.array([index[b.parent.name] if b.parent else -1 for b in bones], dtype=int)
    rest = np.array([np.array(b.matrix_local) for b in bones], dtype=float)
    tails = np.array([tuple(b.tail_local) for b in bones], dtype=float)
    modes = [obj.pose.bones[n].rotation_mode for n in names]
    return Skeleton(
        names=names,
        parents=parents,
        rest=rest,
        tails=tails,
        rotation_modes=modes,
        connected=np.array([b.use_connect for b in bones], dtype=bool),
        inherit_rotation=np.array([b.use_inherit_rotation for b in bones], dtype=bool),
        inherit_scale=[b.inherit_scale for b in bones],
        local_location=np.array([b.use_local_location for b in bones], dtype=bool),
        object_matrix=np.array(obj.matrix_world, dtype=float),
    )
