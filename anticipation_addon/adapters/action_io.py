"""Read an armature's action into :class:`~..core.skeleton.PoseChannels`, write channels to a new action.

The skeleton of Section III-B is driven by the rig's keys.  Reading evaluates the action's F-Curves on
the requested frames, in each bone's own rotation mode, and converts rotations to quaternions; channels
with no keys take the pose bone's current value, as Blender's own evaluation does.  Writing creates a new
action (never touching existing ones) with one key per frame per channel, fast: ``keyframe_points.add``
then ``foreach_set``.  Works on 4.2 (legacy ``action.fcurves``) and 4.4+/5.0 (slotted, layered actions)
through :mod:`..compat`.

Not evaluated: NLA strips and tracks, drivers, constraints, the action's influence and blend mode.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import bpy
import numpy as np

from .. import compat
from ..core.rotations import from_quaternions, to_quaternions
from ..core.skeleton import EULER_MODES, PoseChannels, Skeleton
from .armature import skeleton_from_armature

#: The rotation property Blender animates for each rotation mode, and its width.
_ROTATION_PROP = {"QUATERNION": ("rotation_quaternion", 4), "AXIS_ANGLE": ("rotation_axis_angle", 4)}
_ROTATION_PROP.update({m: ("rotation_euler", 3) for m in EULER_MODES})

_PATH = re.compile(r'^pose\.bones\["((?:[^"\\]|\\.)*)"\]\.(location|rotation_quaternion|rotation_euler|'
                   r'rotation_axis_angle|scale)$')
_FRAME_TOL = 1e-4


def _unescape(name: str) -> str:
    return re.sub(r"\\(.)", r"\1", name)


def _bone_path(bone: str, prop: str) -> str:
    return f'pose.bones["{bpy.utils.escape_identifier(bone)}"].{prop}'


def action_fcurves(action: bpy.types.Action, obj: bpy.types.Object | None = None) -> list:
    """The F-Curves of ``action`` for ``obj``'s slot (4.4+/5.0), or ``action.fcurves`` (4.2)."""
    if action is None:
        raise ValueError("no action given")
    return compat.fcurves_of(action, obj)


def _linear_enum() -> int:
    return bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value


#: Keyframe enums (``interpolation``, ``type``) are one byte in Blender's BezTriple: ``foreach_get`` and
#: ``foreach_set`` with a uint8 buffer copy them directly, ten times faster than an int32 buffer.
_ENUM_DTYPE = np.uint8


def _default_frames(action: bpy.types.Action) -> np.ndarray:
    start, end = action.frame_range
    first, last = int(np.ceil(start - _FRAME_TOL)), int(np.floor(end + _FRAME_TOL))
    return np.arange(first, max(first, last) + 1, dtype=float)


def _fcurve_values(fc, frames: np.ndarray) -> np.ndarray | None:
    """The curve's values on ``frames`` (None when the curve does nothing: muted or without keys).

    Fast paths: keys on every requested frame (the key values are the curve's values there, whatever
    the interpolation), or an all-linear curve with constant extrapolation (``np.interp``); otherwise
    Blender's own ``fcurve.evaluate``.
    """
    if fc.mute:
        return None
    points = fc.keyframe_points
    n = len(points)
    if n == 0:
        return None if not len(fc.modifiers) else np.array([fc.evaluate(f) for f in frames])
    if len(fc.modifiers):
        return np.array([fc.evaluate(f) for f in frames])
    co = np.empty(2 * n, dtype=np.float32)
    points.foreach_get("co", co)
    kx, ky = co[0::2].astype(float), co[1::2].astype(float)
    if n == len(frames) and np.array_equal(kx, frames) and np.all(kx[1:] > kx[:-1]):
        return ky  # one key on each frame read, in order (a whole clip read)
    pos = np.clip(np.searchsorted(kx, frames - _FRAME_TOL), 0, n - 1)
    if np.all(np.abs(kx[pos] - frames) <= _FRAME_TOL) and np.all(np.diff(kx) > 0):
        return ky[pos]
    interp = np.empty(n, dtype=_ENUM_DTYPE)
    points.foreach_get("interpolation", interp)
    if fc.extrapolation == "CONSTANT" and np.all(interp == _linear_enum()) and np.all(np.diff(kx) > 0):
        return np.interp(frames, kx, ky)
    return np.array([fc.evaluate(f) for f in frames])


def _current(obj: bpy.types.Object, names: list[str], prop: str, width: int) -> np.ndarray:
    """(B, width) the pose bones' current values of ``prop``, in ``names`` order."""
    bones = obj.pose.bones
    buf = np.empty(len(bones) * width, dtype=np.float32)
    bones.foreach_get(prop, buf)
    order = {pb.name: i for i, pb in enumerate(bones)}
    return buf.reshape(-1, width)[[order[n] for n in names]].astype(float)


def _rest_values(n: int, prop: str, width: int) -> np.ndarray:
    """(B, width) the rest value of ``prop``: zero location, unit scale, identity rotation."""
    out = np.zeros((n, width))
    if prop == "scale":
        out[:] = 1.0
    elif prop == "rotation_quaternion":
        out[:, 0] = 1.0
    elif prop == "rotation_axis_angle":
        out[:, 2] = 1.0  # angle 0 about +Y, Blender's default
    return out


@dataclass
class SampledChannels:
    """An action's animated properties sampled on frames, before any conversion (rotations as keyed).

    ``values[prop]`` is (F, B, width) for ``location``, ``scale`` and the rotation property of each
    rotation mode in use, bones in :func:`skeleton_from_armature` order, unkeyed channels filled (rest
    or current values); ``keyed[prop]`` (B,) says which bones have a curve for it.  Everything
    :func:`read_pose_channels` returns is computed from this and the skeleton, so two samplings that
    are :meth:`same` read the same channels.
    """

    frames: np.ndarray
    values: dict[str, np.ndarray]
    keyed: dict[str, np.ndarray]

    def same(self, other: SampledChannels) -> bool:
        """Exactly the same frames, values and keyed channels."""
        return (np.array_equal(self.frames, other.frames) and self.values.keys() == other.values.keys()
                and all(np.array_equal(v, other.values[k]) for k, v in self.values.items())
                and all(np.array_equal(v, other.keyed[k]) for k, v in self.keyed.items()))


def sample_pose_channels(obj: bpy.types.Object, action: bpy.types.Action | None = None, frames=None,
                         unkeyed: str = "current", skel: Skeleton | None = None) -> SampledChannels:
    """The first half of :func:`read_pose_channels` (same arguments): every animated property of every
    bone sampled on ``frames``.  Each F-Curve is read once (``keyframe_points.foreach_get('co')``):
    when its keys sit on the frames read those are the values, else see :func:`_fcurve_values`."""
    skel = skeleton_from_armature(obj) if skel is None else skel
    if action is None:
        ad = obj.animation_data
        action = ad.action if ad is not None else None
        if action is None:
            raise ValueError(f"armature {obj.name!r} has no action to read")
    frames = _default_frames(action) if frames is None else np.atleast_1d(np.asarray(frames, dtype=float))
    if frames.ndim != 1 or len(frames) == 0:
        raise ValueError("frames must be a non-empty list of frame numbers")

    names = skel.names
    index = {n: i for i, n in enumerate(names)}
    curves: dict[str, list[tuple[int, int, object]]] = {}   # prop -> (bone, array index, curve)
    for fc in action_fcurves(action, obj):
        m = _PATH.match(fc.data_path)
        if m is None:
            continue
        bone = index.get(_unescape(m.group(1)))
        if bone is not None:
            curves.setdefault(m.group(2), []).append((bone, fc.array_index, fc))

    n_frames, n_bones = len(frames), len(names)
    props = {"location": 3, "scale": 3}
    props.update(_ROTATION_PROP[mode] for mode in sorted(set(skel.rotation_modes)))
    values, keyed = {}, {}
    for prop, width in props.items():
        base = _rest_values(n_bones, prop, width) if unkeyed == "rest" else _current(obj, names, prop, width)
        vals = np.repeat(base[None], n_frames, axis=0)
        kd = np.zeros(n_bones, dtype=bool)
        latest: dict[tuple[int, int], object] = {}   # a duplicated (path, index) curve: the last one counts
        for bone, k, fc in curves.get(prop, ()):
            if 0 <= k < width:
                latest[bone, k] = fc
        for (bone, k), fc in latest.items():
            v = _fcurve_values(fc, frames)
            if v is not None:
                vals[:, bone, k] = v
                kd[bone] = True
        values[prop], keyed[prop] = vals, kd
    return SampledChannels(frames=frames, values=values, keyed=keyed)


def pose_channels_from(sampled: SampledChannels, skel: Skeleton
                       ) -> tuple[PoseChannels, dict[str, list[str]]]:
    """The second half of :func:`read_pose_channels`: rotations to quaternions, the unkeyed channels."""
    frames, values, keyed = sampled.frames, sampled.values, sampled.keyed
    names = skel.names
    n_frames, n_bones = len(frames), len(names)
    location, loc_keyed = values["location"], keyed["location"]
    scale, scale_keyed = values["scale"], keyed["scale"]
    rotation = np.zeros((n_frames, n_bones, 4))
    rot_keyed = np.zeros(n_bones, dtype=bool)
    modes = skel.rotation_modes
    for mode in sorted(set(modes)):
        prop = _ROTATION_PROP[mode][0]
        idx = np.array([i for i, m in enumerate(modes) if m == mode])
        rotation[:, idx] = to_quaternions(values[prop][:, idx], mode)
        rot_keyed[idx] = keyed[prop][idx]

    missing: dict[str, list[str]] = {}
    for i, name in enumerate(names):
        gone = []
        if not loc_keyed[i] and not skel.connected[i]:
            gone.append("location")
        if not rot_keyed[i]:
            gone.append("rotation")
        if not scale_keyed[i]:
            gone.append("scale")
        if gone:
            missing[name] = gone
    return PoseChannels(frames, location, rotation, scale), missing


def read_pose_channels(obj: bpy.types.Object, action: bpy.types.Action | None = None, frames=None,
                       unkeyed: str = "current", skel: Skeleton | None = None
                       ) -> tuple[PoseChannels, dict[str, list[str]]]:
    """Channels of every bone of ``obj`` on ``frames``, from ``action`` (Section III-B skeleton pose).

    ``action`` defaults to the object's active action, ``frames`` to every integer frame of the
    action's frame range.  Returns the channels (bones in :func:`skeleton_from_armature` order) and a
    dict ``bone -> ['location' | 'rotation' | 'scale']`` of channels that have no keys in the action
    (they take the pose bone's current value, as Blender does).  A connected bone's location is never
    reported: Blender ignores it.  Rotations are read in each bone's own rotation mode.

    ``unkeyed="rest"`` gives unkeyed channels their rest values instead: the right reading of an action
    that is not the one on the armature now (the pose bones then hold another action's values).
    ``skel``: :func:`skeleton_from_armature` of ``obj`` when the caller already has it.
    (:func:`sample_pose_channels`, then :func:`pose_channels_from`.)
    """
    skel = skeleton_from_armature(obj) if skel is None else skel
    return pose_channels_from(sample_pose_channels(obj, action, frames, unkeyed, skel), skel)


def _rotation_values(pose: PoseChannels, bones: np.ndarray, mode: str, source: PoseChannels | None,
                     source_values: SampledChannels | None) -> np.ndarray:
    """(F, len(bones), width) rotation values in ``mode``: the source's own where the pose is the source's
    (see :func:`write_action`), converted from the pose's quaternions elsewhere."""
    prop = _ROTATION_PROP[mode][0]
    raw = None if source_values is None else source_values.values.get(prop)
    if (raw is None or source is None or mode == "AXIS_ANGLE" or len(source.frames) != len(pose.frames)
            or not np.array_equal(source.frames, pose.frames)):
        return from_quaternions(pose.rotation[:, bones], mode)
    vals = np.array(raw[:, bones], dtype=float)
    changed = np.any(pose.rotation[:, bones] != source.rotation[:, bones], axis=(1, 2))
    edges = np.flatnonzero(np.diff(np.concatenate([[0], changed.astype(np.int8), [0]])))
    whole = np.zeros(len(bones), bool)     # bones converted over the whole clip instead
    for a, b in zip(edges[::2], edges[1::2], strict=True):      # runs of changed frames [a, b)
        conv = from_quaternions(pose.rotation[a:b, bones], mode, previous=vals[a - 1] if a > 0 else None)
        if b < len(vals):   # the converted run must meet the source's values again (no wrap, no sign flip)
            meets = (np.all(np.abs(conv[-1] - vals[b]) <= np.pi, axis=-1) if mode in EULER_MODES
                     else np.sum(conv[-1] * vals[b], axis=-1) >= 0.0)
            whole |= ~meets
        vals[a:b] = conv
    if whole.any():   # where the source itself jumps right after the window: convert that bone throughout
        vals[:, whole] = from_quaternions(pose.rotation[:, bones[whole]], mode)
    return vals


def write_action(obj: bpy.types.Object, name: str, pose: PoseChannels, bones: list[str] | None = None,
                 assign: bool = False, key_types: np.ndarray | None = None,
                 skel: Skeleton | None = None, unkeyed: dict[str, list[str]] | None = None,
                 source: PoseChannels | None = None,
                 source_values: SampledChannels | None = None) -> bpy.types.Action:
    """A NEW action named ``name`` (Blender adds ``.001`` if taken) holding ``pose`` for ``bones``.

    One linear key per frame per channel, written with ``keyframe_points.add`` + ``foreach_set``
    (``fcurve.update()`` only when ``pose.frames`` are not strictly increasing, as Blender's own
    ``KeyframesCo`` does): location (not for connected bones, which ignore it), rotation in each
    bone's own rotation mode (Euler continuous from frame to frame, quaternions sign continuous) and
    scale, F-Curves grouped by bone name.  On 4.4+/5.0 the action gets a slot for ``obj``, a layer, a
    keyframe strip and the slot's channelbag.  Existing actions are never modified; ``assign`` makes
    the new action (and its slot) ``obj``'s active one.  ``pose`` holds every bone of
    :func:`skeleton_from_armature` (as :func:`read_pose_channels` returns it).  ``key_types``: the
    keyframe type (``Keyframe.type`` enum values) of each frame's keys, on every curve (default
    'KEYFRAME').  ``skel``: the armature's skeleton when the caller already has it.  ``unkeyed``
    (bone -> channels, as :func:`read_pose_channels` reports them missing) and ``source`` (the pose read
    from the source action on the same frames): a channel the source does not key, that ``pose`` leaves
    as the source reads it (to float rounding) and that the pose bone holds now is not written, so the
    new action animates what the source animates and what the caller changed, and Blender shows the
    rest as it did (a BVH clip's constant scale and non-root location curves are left out).
    ``source_values``: the source's sampled values (:func:`sample_pose_channels`) on the same frames as
    ``source``; on the frames where ``pose``
    equals ``source`` the rotation keys then take the source's own values (byte for byte what it keyed,
    and no conversion), and only the frames in between are converted, continuous with them.
    Section III-B.
    """
    skel = skeleton_from_armature(obj) if skel is None else skel
    n_bones = len(skel)
    if pose.rotation.shape[1:] != (n_bones, 4) or pose.location.shape[1:] != (n_bones, 3):
        raise ValueError(f"pose has {pose.rotation.shape[1]} bones, armature {obj.name!r} has {n_bones}")
    if len(pose.frames) == 0:
        raise ValueError("pose has no frames")
    names = list(skel.names) if bones is None else list(bones)
    known = set(skel.names)
    unknown = [b for b in names if b not in known]
    if unknown:
        raise ValueError(f"no bone named {', '.join(map(repr, unknown))} in armature {obj.name!r}")
    frames = np.asarray(pose.frames, dtype=np.float32)
    n = len(frames)
    types = None
    if key_types is not None:
        key_types = np.asarray(key_types)
        if key_types.shape != (n,):
            raise ValueError(f"key_types has shape {key_types.shape}, the pose has {n} frames")
        types = key_types.astype(_ENUM_DTYPE)
    idx = np.array([skel.index(b) for b in names], dtype=int)

    pose_bones = obj.pose.bones
    modes = [pose_bones[b].rotation_mode for b in names]
    # Every curve's values, (F, C) float32, in writing order: per bone location, rotation, scale.
    blocks: list[np.ndarray] = []
    curves: list[tuple[str, int, str]] = []   # (data path, index, group)
    rot_values: dict[int, np.ndarray] = {}
    for mode in sorted(set(modes)):
        sel = [j for j, m in enumerate(modes) if m == mode]
        vals = _rotation_values(pose, idx[sel], mode, source, source_values)
        for k, j in enumerate(sel):
            rot_values[j] = vals[:, k]
    # Locations agree to float rounding of the armature's size (keys are float32 anyway).
    loc_tol = 1e-6 * max(1.0, float(np.abs(skel.rest[:, :3, 3]).max()), float(np.abs(skel.tails).max()))
    same: dict[str, np.ndarray] = {}
    if unkeyed is not None and source is not None and len(source.frames) == len(pose.frames):
        # Per bone: does the pose leave each channel as the source reads it (on every frame)?
        same["rotation"] = np.all(np.abs(np.einsum("fbi,fbi->fb", pose.rotation, source.rotation))
                                  >= 1.0 - 1e-12, axis=0)
        same["location"] = np.all(np.abs(pose.location - source.location) <= loc_tol, axis=(0, 2))
        same["scale"] = np.all(np.abs(pose.scale - source.scale) <= 1e-6, axis=(0, 2))

    def shows(bone: str, i: int, channel: str) -> bool:
        """Does the pose bone hold the source's value now (what Blender shows for an unkeyed channel)?"""
        pb = obj.pose.bones[bone]
        if channel == "rotation":
            mode = pb.rotation_mode
            cur = to_quaternions(np.array(getattr(pb, _ROTATION_PROP[mode][0]), float), mode)
            return bool(abs(float(np.dot(cur, source.rotation[0, i]))) >= 1.0 - 1e-9)
        tol = 1e-6 if channel == "scale" else loc_tol
        now = np.array(getattr(pb, channel), float)
        return bool(np.all(np.abs(now - getattr(source, channel)[0, i]) <= tol))

    def unchanged(bone: str, i: int, channel: str) -> bool:
        return (bool(same) and channel in unkeyed.get(bone, ()) and bool(same[channel][i])
                and shows(bone, i, channel))

    if source is not None and len(source.frames) != len(pose.frames):
        raise ValueError("source and pose must be read on the same frames")
    for j, bone in enumerate(names):
        i = idx[j]
        parts = [] if skel.connected[i] else [("location", "location", pose.location[:, i])]
        parts += [("rotation", _ROTATION_PROP[modes[j]][0], rot_values[j]),
                  ("scale", "scale", pose.scale[:, i])]
        for channel, prop, values in parts:
            if unchanged(bone, i, channel):
                continue
            path = _bone_path(bone, prop)
            curves += [(path, k, bone) for k in range(values.shape[1])]
            blocks.append(values)
    values = np.ascontiguousarray(np.concatenate(blocks, axis=1).T, dtype=np.float32)  # (C, F)

    action = bpy.data.actions.new(name)
    writer = compat.FCurveWriter(action, obj)
    co = np.empty((n, 2), dtype=np.float32)
    co[:, 0] = frames
    flat = co.reshape(-1)
    interp = np.full(n, _linear_enum(), dtype=_ENUM_DTYPE)
    new = writer.new
    # Like Blender's own KeyframesCo, skip fcurve.update() (sorting, handles) when the keys already are
    # in order with no duplicate frames and linear: it is a third of the writing time.
    needs_update = not bool(np.all(np.diff(frames) > 0))
    for (path, k, group), v in zip(curves, values, strict=True):
        fc = new(path, k, group)
        points = fc.keyframe_points
        points.add(n)
        co[:, 1] = v
        points.foreach_set("co", flat)
        points.foreach_set("interpolation", interp)
        if types is not None:
            points.foreach_set("type", types)
        if needs_update:
            fc.update()
    if assign:
        compat.assign_action(obj, action, writer.slot)
    return action


__all__ = ["SampledChannels", "action_fcurves", "pose_channels_from", "read_pose_channels",
           "sample_pose_channels", "write_action"]
