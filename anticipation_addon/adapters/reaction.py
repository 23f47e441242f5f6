"""The reaction library in Blender: the actions a user marked as reactions, read once (Section V-C, [34]).

An action is a reaction of the library ``NAME`` when its custom property ``anticipation_reaction``
(:data:`REACTION_PROPERTY`, Action Properties > Custom Properties) is the string ``NAME``; the threat's
Reaction Library (the Bake panel) or ``bake --reaction-library NAME`` chooses the library.  A library's
actions animate the same rig as the baked armature (its mapped bones, by name).

:func:`check_library` says, before anything is baked, why a library cannot be used (no name, no action
of that name, no keys, another rig); :func:`read_library` reads every library action once
(:func:`.analysis.analyse`: the action's channels sampled on its frames and its world matrices) and
computes each frame's features (:mod:`..core.reaction`); :func:`transition` matches the simulated body
at the release against every frame and gives the result's channels after the release.

Nothing is written: the library actions are only read.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import bpy
import numpy as np

from .. import compat
from ..core import reaction as core
from ..core.fk import channels_from_pose_matrices
from ..core.frame import character_frame
from ..core.rig import RigModel
from ..core.roles import REQUIRED
from ..core.skeleton import PoseChannels
from ..core.vec import affine_inverse
from .action_io import _bone_property
from .analysis import analyse
from .rig_read import RigError

#: The custom property that puts an action in a reaction library (its value: the library's name).
REACTION_PROPERTY = "anticipation_reaction"
#: The contact impulse (N s) above which the ``auto`` transition goes into the reaction library.
#: Measured on ``cmu_131_01_start_walk_stop_3dsmax`` (frontal head threats at frames 150 and 250, bpy
#: 5.0.1): a volleyball at 26 m/s imparts 6.7-7.8 N s, a 5 kg medicine ball at 30 m/s 56-61 N s.
DEFAULT_IMPULSE_THRESHOLD_N_S: float = 30.0


class ReactionError(ValueError):
    """A reaction library that cannot be used; the message says why.  Nothing was changed."""


def library_actions(name: str) -> list[bpy.types.Action]:
    """The actions of the library ``name`` (marked with :data:`REACTION_PROPERTY` = ``name``), by name."""
    return sorted((a for a in bpy.data.actions if str(a.get(REACTION_PROPERTY, "")) == name and name),
                  key=lambda a: a.name)


def _keyed_bones(action: bpy.types.Action, arm: bpy.types.Object) -> set[str]:
    out = set()
    for fc in compat.fcurves_of(action, arm):
        channel = _bone_property(fc.data_path)
        if channel is not None and len(fc.keyframe_points):
            out.add(channel[0])
    return out


def _frame_span(action: bpy.types.Action) -> int:
    first, last = action.frame_range
    return int(round(last)) - int(round(first)) + 1


def check_library(arm: bpy.types.Object, name: str, role_map: dict[str, list[str]] | None = None
                  ) -> list[bpy.types.Action]:
    """The library's usable actions for ``arm``; ReactionError (one line) when there is none: no name,
    no action marked with it, no action with keys on two frames or more, or actions of another rig
    (keying none, or not all, of the bones of ``arm``'s required roles)."""
    if not name:
        raise ReactionError("the transition into a reaction needs a reaction library: mark the reaction "
                            f"actions with the custom property {REACTION_PROPERTY} = NAME and choose NAME")
    actions = library_actions(name)
    if not actions:
        marked = sorted({str(a[REACTION_PROPERTY]) for a in bpy.data.actions if REACTION_PROPERTY in a})
        known = f" (the libraries in the file: {', '.join(map(repr, marked))})" if marked else ""
        raise ReactionError(f"no action is in the reaction library {name!r}: give the reaction actions the "
                            f"custom property {REACTION_PROPERTY} = {name!r}{known}")
    keyed = {a.name: _keyed_bones(a, arm) for a in actions}
    full = [a for a in actions if keyed[a.name] and _frame_span(a) >= 2]
    if not full:
        raise ReactionError(f"the reaction library {name!r} is empty: its actions "
                            f"({', '.join(a.name for a in actions)}) key no bone on two frames or more")
    if role_map is None:
        from .rig_read import role_map_for

        try:
            role_map = role_map_for(arm)
        except RigError as exc:
            raise ReactionError(str(exc)) from None
    needed = [role_map[r][0] for r in REQUIRED if role_map.get(r)]
    for a in full:
        missing = [b for b in needed if b not in keyed[a.name]]
        if missing:
            bones = arm.pose.bones
            strange = sorted(b for b in keyed[a.name] if bones.get(b) is None)
            why = (f"it keys bones {arm.name!r} does not have ({', '.join(strange[:4])}"
                   f"{', ...' if len(strange) > 4 else ''})" if strange else
                   f"it does not key {', '.join(missing[:4])}{', ...' if len(missing) > 4 else ''}")
            raise ReactionError(f"the reaction action {a.name!r} (library {name!r}) is for another rig: "
                                f"{why}; a reaction must animate the bones of {arm.name!r}")
    return full


@dataclass
class Clip:
    """One library action read on its frames: channels, world matrices (rig units) and facing."""

    action: bpy.types.Action
    frames: np.ndarray
    pose: PoseChannels
    world: np.ndarray
    facing: np.ndarray
    features: np.ndarray


@dataclass
class Library:
    """A reaction library read for one armature (:func:`read_library`)."""

    name: str
    clips: list[Clip]
    spec: core.FeatureSpec
    warnings: list[str] = field(default_factory=list)


def facings(model: RigModel, world: np.ndarray) -> np.ndarray:
    """(F, 3) the character's facing on each frame of ``world`` (F, B, 4, 4), each frame on its own
    (:func:`..core.frame.character_frame`), so that one frame's facing never depends on the others."""
    pts = model.points(world)
    return np.stack([character_frame({k: v[i] for k, v in pts.items()})[0] for i in range(len(world))])


def feature_spec(model: RigModel, fps: float) -> core.FeatureSpec:
    """The features' bones (every mapped bone), parents and root (the pelvis) for ``model``'s rig."""
    skel = model.skeleton
    bones = sorted({skel.index(b) for names in model.role_map.values() for b in names})
    return core.FeatureSpec(bones=tuple(bones), parents=tuple(int(p) for p in skel.parents),
                            root=skel.index(model.role_map["pelvis"][0]),
                            metres_per_unit=float(model.metres_per_unit), fps=float(fps))


def read_library(arm: bpy.types.Object, scene: bpy.types.Scene, name: str, model: RigModel,
                 fps: float) -> Library:
    """Every action of the library ``name`` read once on ``arm`` (:func:`check_library` first)."""
    actions = check_library(arm, name, model.role_map)
    spec = feature_spec(model, fps)
    clips = []
    for action in actions:
        try:
            a = analyse(arm, scene, action=action, unkeyed="rest")
        except RigError as exc:
            raise ReactionError(f"the reaction action {action.name!r}: {exc}") from None
        world = np.asarray(a.world, float)
        facing = facings(model, world)
        clips.append(Clip(action=action, frames=np.asarray(a.data.frames, float), pose=a.data.pose,
                          world=world, facing=facing, features=core.features(world, facing, spec)))
    return Library(name=name, clips=clips, spec=spec)


@dataclass
class Transition:
    """The reaction chosen for a simulated release and the result's channels after the release."""

    clip: Clip
    match: core.Match
    align: np.ndarray
    blend: core.Blend

    def as_dict(self) -> dict:
        return {"action": self.clip.action.name, "frame": float(self.clip.frames[self.match.frame]),
                "cost": float(self.match.cost), "blend_frames": int(self.blend.length)}


def aligned_clip(clip: Clip, model: RigModel, align: np.ndarray) -> PoseChannels:
    """The clip's channels with its root bones moved by the world transform ``align`` (the other bones'
    channels are the clip's own)."""
    skel = model.skeleton
    roots = np.flatnonzero(np.asarray(skel.parents) < 0)
    obj = np.asarray(skel.object_matrix, float)
    arm_space = affine_inverse(obj)[None, None] @ align[None, None] @ clip.world
    conv = channels_from_pose_matrices(skel, arm_space, clip.frames, bones=roots)
    out = clip.pose.copy()
    out.location[:, roots] = conv.location[:, roots]
    out.rotation[:, roots] = conv.rotation[:, roots]
    return out


def transition(lib: Library, model: RigModel, sim_world: np.ndarray, sim_pose: PoseChannels,
               n_after: int) -> Transition:
    """Match the simulated body's last two frames (``sim_world`` (F, B, 4, 4), world, rig units) against
    every library frame, align the best clip on the release and blend into it (``n_after`` frames)."""
    spec = lib.spec
    facing = facings(model, sim_world[-2:])
    query = core.features(sim_world[-2:], facing, spec)[0]
    match = core.best_match(query, [c.features for c in lib.clips])
    clip = lib.clips[match.clip]
    r, m = spec.root, match.frame
    align = core.alignment(clip.world[m, r, :3, 3], clip.facing[m], sim_world[-1, r, :3, 3], facing[-1])
    pose = aligned_clip(clip, model, align)
    blend = core.blend_into(sim_pose.rotation[-2:], sim_pose.location[-2:], pose.rotation, pose.location,
                            pose.scale, m, n_after, spec.fps)
    return Transition(clip=clip, match=match, align=align, blend=blend)
