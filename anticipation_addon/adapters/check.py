"""The ``check`` command's reading half: a baked result and its source, evaluated by Blender.

:func:`check_result` finds, for one bake result action, its armature, its source action, the threat's
phase markers and the threat Empty, makes Blender evaluate the armature on every frame of the clip with
the source (every frame of the clip) and then with the result (the frames the measures look at: the
window from recognition to return and :data:`..core.quality.READ_PAD` frames either side), through
``scene.frame_set`` and each pose bone's pose-space ``matrix``, ``head`` and ``tail`` and the object's
``matrix_world``, and the Empty's keyed path with the result; then restores the active action, slot and
frame.  The measures and bounds are
:func:`..core.quality.evaluate`'s; this module only reads.
"""

from __future__ import annotations

import json
import math

import bpy
import numpy as np

from .. import compat
from ..core import quality
from ..core.quality import Motion, QualityError

# The bake's names for its result's properties and markers: imported in this one place only.
from .source import (
    REPORT,
    RESULT_FLIGHT,
    RESULT_THREAT,
    SOURCE,
    SOURCE_SLOT,
    result_armature,
    result_source,
    result_threat,
)


class CheckError(ValueError):
    """A file or result that cannot be checked; the message says why in one line."""


#: The phases the check needs, as the bake marks them ``<threat>:<phase>`` (startle is optional).
PHASES: tuple[str, ...] = ("recognize", "startle", "sustain", "impact", "return")


def bake_results() -> list[bpy.types.Action]:
    """Every bake result action in the file (those that name their source)."""
    return [a for a in bpy.data.actions if a.get(SOURCE) is not None]


def find_result(threat: str | None) -> bpy.types.Action:
    """The bake result of threat ``threat``, or the file's only one; CheckError otherwise."""
    results = bake_results()
    if not results:
        raise CheckError("the file has no baked anticipation: bake a threat first (the bake command or "
                         "the Bake panel), then check the saved file")
    baked = sorted({str(a.get(RESULT_THREAT, "")) for a in results})
    if threat is not None:
        mine = [a for a in results if a.get(RESULT_THREAT) == threat]
        if not mine:
            raise CheckError(f"no bake result for threat {threat!r} in the file (baked: {', '.join(baked)})")
        return mine[0]
    if len(results) > 1:
        raise CheckError(f"the file has {len(results)} bake results (threats {', '.join(baked)}): choose one "
                         f"with --threat NAME")
    return results[0]


def _slot(action: bpy.types.Action, identifier: str):
    if not compat.HAS_SLOTTED_ACTIONS or not identifier:
        return None
    return action.slots.get(identifier)


def _parents(arm: bpy.types.Object) -> tuple[list[str], list[int]]:
    bones = arm.pose.bones
    names = [b.name for b in bones]
    index = {n: i for i, n in enumerate(names)}
    return names, [index[b.parent.name] if b.parent is not None else -1 for b in bones]


def read_motion(arm: bpy.types.Object, scene: bpy.types.Scene, frames: np.ndarray,
                follow: bpy.types.Object | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The armature's current action as Blender evaluates it on ``frames``: (F, 2B, 3) bone heads then
    tails and (F, B, 4, 4) bone matrices, world space; and ``follow``'s world location (F, 3) or None."""
    pb = arm.pose.bones
    nb = len(pb)
    mat = np.empty(16 * nb, np.float32)
    hd = np.empty(3 * nb, np.float32)
    tl = np.empty(3 * nb, np.float32)
    nf = len(frames)
    mats = np.empty((nf, nb, 4, 4))
    pts = np.empty((nf, 2 * nb, 3))
    where = np.empty((nf, 3)) if follow is not None else None
    for i, f in enumerate(frames):
        scene.frame_set(int(f))
        pb.foreach_get("matrix", mat)
        pb.foreach_get("head", hd)
        pb.foreach_get("tail", tl)
        mw = np.array(arm.matrix_world, float)
        mats[i] = mw @ np.swapaxes(mat.reshape(nb, 4, 4), -1, -2)   # foreach_get flattens column by column
        p = np.concatenate([hd.reshape(nb, 3), tl.reshape(nb, 3)])
        pts[i] = p @ mw[:3, :3].T + mw[:3, 3]
        if where is not None:
            where[i] = np.array(follow.matrix_world.translation, float)
    return pts, mats, where


class Capture:
    """A source action read once (its frames, motion, body map and scale), to check several bakes of it.

    The body map is taken on the capture's most upright frame with both feet low (the head top highest
    above the higher foot's lowest point), where the heels are attached to the feet.
    """

    def __init__(self, arm: bpy.types.Object, source: bpy.types.Action, slot: str, scene: bpy.types.Scene):
        self.arm, self.source, self.slot = arm, source, slot
        self.names, self.parents = _parents(arm)
        start, end = source.frame_range
        self.frames = np.arange(math.ceil(start - 1e-4), math.floor(end + 1e-4) + 1, dtype=float)
        with _Restore(arm, scene):
            compat.assign_action(arm, source, _slot(source, slot))
            pts, mats, _ = read_motion(arm, scene, self.frames)
        try:
            bm = quality.body_map(self.names, self.parents, pts[0])
            up = pts[:, bm.joints["head_top"], 2] - np.maximum(*(pts[:, bm.feet[s], 2].min(1)
                                                                  for s in quality.SIDES))
            self.ref = int(np.argmax(up))
            bm = quality.body_map(self.names, self.parents, pts[self.ref])
            self.heels = quality.heel_offsets(bm, pts[self.ref], mats[self.ref])
            self.body = quality.with_heels(bm)
            height_units = quality.stature_units(bm, pts[self.ref])
        except QualityError as exc:
            raise CheckError(f"armature {arm.name!r}: {exc}") from None
        props = getattr(arm, "anticipation_rig", None)
        self.stature_m = float(props.character_height) if props is not None else 1.75
        self.metres_per_unit = self.stature_m / height_units
        self.motion = self.motion_of(pts, mats)

    def motion_of(self, pts: np.ndarray, mats: np.ndarray, frames: np.ndarray | None = None) -> Motion:
        """A :class:`..core.quality.Motion` of points and matrices read on ``frames`` (default: all the
        clip's), with the heels."""
        heels = quality.heel_points(self.body, self.heels, mats)
        rot = quality.local_rotations(mats, self.parents)
        return Motion(frames=self.frames if frames is None else frames,
                      points=np.concatenate([pts, heels], axis=1), rot=rot)


class _Restore:
    """Put the armature's action, slot and the scene's frame back on exit."""

    def __init__(self, arm: bpy.types.Object, scene: bpy.types.Scene) -> None:
        ad = arm.animation_data
        self.arm, self.scene = arm, scene
        self.action = ad.action if ad is not None else None
        self.slot = ad.action_slot if ad is not None and compat.HAS_SLOTTED_ACTIONS else None
        self.frame = (scene.frame_current, scene.frame_subframe)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        ad = self.arm.animation_data
        if self.action is None:
            if ad is not None:
                ad.action = None
        else:
            compat.assign_action(self.arm, self.action, self.slot)
        self.scene.frame_set(self.frame[0], subframe=self.frame[1])


def phases_of(scene: bpy.types.Scene, threat: str, result: bpy.types.Action, fps: float) -> dict[str, float]:
    """The phase frames from the threat's markers (with ``contact`` and ``release`` after a simulated
    impact); the hold's end from the bake's stored timing (else the paper's third of a second after the
    impact).  CheckError when a marker is missing."""
    marks = {m.name: float(m.frame) for m in scene.timeline_markers}
    out: dict[str, float] = {}
    for p in PHASES:
        name = f"{threat}:{p}"
        if name in marks:
            out[p] = marks[name]
        elif p != "startle":
            raise CheckError(f"the marker {name!r} is missing: bake the threat again")
    for p in ("contact", "release"):           # a simulated impact's (Section V-C), when there was one
        if f"{threat}:{p}" in marks:
            out[p] = marks[f"{threat}:{p}"]
    hold = None
    try:
        hold = json.loads(str(result[REPORT]))["timing"]["hold_end"] if result.get(REPORT) else None
    except (ValueError, KeyError, TypeError):
        hold = None
    out["hold_end"] = float(hold) if hold is not None else out["impact"] + fps / 3.0
    return out


def check_result(result: bpy.types.Action, scene: bpy.types.Scene, capture: Capture | None = None) -> dict:
    """Measure one bake result against its source (see :func:`..core.quality.evaluate`); ``capture``
    reuses a :class:`Capture` of the same armature and source.  CheckError on a result that cannot be
    read."""
    arm = result_armature(result)
    if arm is None or arm.type != "ARMATURE":
        raise CheckError(f"the armature of the bake result {result.name!r} is not in the file")
    source = result_source(result)
    if source is None:
        raise CheckError(f"the motion {result.name!r} was baked from is no longer in the file")
    threat = result_threat(result)
    threat_name = threat.name if threat is not None else str(result.get(RESULT_THREAT, ""))
    fps = scene.render.fps / scene.render.fps_base
    phases = phases_of(scene, threat_name, result, fps)
    if capture is None or capture.arm != arm or capture.source != source:
        capture = Capture(arm, source, str(result.get(SOURCE_SLOT, "")), scene)
    frames = capture.frames
    lo = np.searchsorted(frames, phases["recognize"] - quality.READ_PAD - 1e-6)
    hi = np.searchsorted(frames, phases["return"] + quality.READ_PAD + 1e-6)
    with _Restore(arm, scene):
        compat.assign_action(arm, result, None)
        pts, mats, ball = read_motion(arm, scene, frames[lo:hi], follow=result.get(RESULT_FLIGHT) or threat)
    motion = capture.motion_of(pts, mats, frames[lo:hi])
    pg = getattr(threat, "anticipation_threat", None)
    radius = float(pg.radius) if pg is not None else None
    head = pg is None or pg.target_region in ("head", "auto")
    try:
        rep = quality.evaluate(capture.motion, motion, capture.body, phases, fps, capture.metres_per_unit,
                               ball=ball, ball_radius_m=radius, head_threat=head, stature_m=capture.stature_m)
    except QualityError as exc:
        raise CheckError(f"bake result {result.name!r}: {exc}") from None
    rep.update({"result": result.name, "source": source.name, "armature": arm.name, "threat": threat_name})
    return rep


def check_file(threat: str | None) -> tuple[dict, list[str]]:
    """The ``check`` command on the open file: the report of ``threat``'s bake (or the only one) and its
    readout lines."""
    rep = check_result(find_result(threat), bpy.context.scene)
    head = (f"check {rep['result']!r} (threat {rep['threat']!r} on {rep['armature']!r}, "
            f"from {rep['source']!r})")
    return rep, [head, *quality.readout(rep)]
