"""The impact in the bake, physically (Section V-C, Fig. 6): simulate, key, blend on, deflect the ball.

:func:`apply_impact` takes what :func:`.bake.bake_threat` made and, for a threat that touches the body:

* simulates the impact with :func:`.ragdoll.simulate`, started from the result action at the impact
  (the anticipation's pose and velocities) or, with ``anticipation=False``, from the unmodified capture
  (the paper's with/without comparison);
* rewrites the result action (:func:`.action_io.write_action`, one key per frame as the bake keys): the
  simulated frames from the switch to physics to the release (keys typed ``'EXTREME'``), then the blend
  (keys ``'BREAKDOWN'``) after the release, by the transition:

  - ``'return'``: from the simulated state back to the capture (:mod:`..core.impact_blend`), sized so
    the blend's own bone speeds stay within the motion-quality bound;
  - ``'search'``: into the best-matching frame of the reaction library (:mod:`.reaction`, Zordan et
    al. 2005), aligned on the body's root and facing at the release; the reaction then plays on (keys
    ``'KEYFRAME'``) and its last pose is held to the clip's end;
  - ``'auto'``: ``'search'`` when the contact impulse exceeds the threshold (and a library is set),
    else ``'return'``;

  every frame before the switch keeps the bake's keys byte for byte (with ``anticipation=False``, the
  capture's).  The result keeps its name, its custom properties and its fake user; ``result.action``
  is the rewritten action;
* moves the ``<threat>:return`` marker to the blend's end when the return outlasts the kinematic one
  (the result is back on the capture there), or adds ``<threat>:reaction`` where the blend into the
  reaction ends (the ``return`` marker then stays where the kinematic bake put it); adds
  ``<threat>:contact`` and ``<threat>:release``;
* keys the ball's deflected flight onto the threat's path action: Bullet's ball from the contact to the
  release, then its free flight under gravity to the return.

A threat that touches nothing changes nothing (the bake's hold and return stay).  The user's source
action, the library's actions, scenes and rigid-body worlds are untouched (the simulation runs in a
scene of its own).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import bpy
import numpy as np

from .. import compat
from ..core.impact_blend import return_frames, return_offsets, rotation_offsets
from ..core.ragdoll import GRAVITY_VECTOR
from .action_io import pose_channels_from, sample_pose_channels, write_action
from .analysis import analyse
from .ragdoll import RagdollError, RagdollResult, simulate
from .reaction import DEFAULT_IMPULSE_THRESHOLD_N_S, Library, ReactionError, read_library
from .reaction import transition as transition_into
from .rig_read import RigError, scene_fps
from .source import marker_name

if TYPE_CHECKING:
    from .bake import BakeResult

#: Transitions after the physics: back to the capture, always into the reaction library, or into it when
#: the contact impulse exceeds the threshold (:data:`.reaction.DEFAULT_IMPULSE_THRESHOLD_N_S`).
TRANSITIONS: tuple[str, ...] = ("return", "search", "auto")
#: Key types of the physics and blend frames (Fig. 6's colours in the Dope Sheet).
PHYSICS_KEY = "EXTREME"
BLEND_KEY = "BREAKDOWN"
IMPACT_MARKERS: tuple[str, ...] = ("contact", "release", "reaction")


class ImpactError(ValueError):
    """An impact that cannot be simulated; the message says why.  Nothing was changed."""


@dataclass
class ImpactReport:
    """What :func:`apply_impact` did.  ``contact_frame`` None: the ball touched nothing, nothing changed.

    Attributes:
        first_touched: the role of the body part the ball touched first (e.g. ``'wrist_l'``).
        contact_frame, release_frame: scene frames of the first contact and of the release.
        impulse_n_s: (3,) the ball's momentum change over the contact, N s.
        ball_speed_m_s, ball_direction: the ball's speed and unit direction after the release.
        deflection_deg: the angle between the ball's direction before and after the contact.
        switch_frame: the first simulated frame; return_frame: the first frame back on the capture
            (None after a transition into a reaction: the result does not go back).
        anticipation: whether the simulation started from the anticipation (else the capture).
        transition: which transition happened after the release, ``'return'`` or ``'reaction'``;
        reaction: then the reaction's ``action``, matched ``frame`` (the action's frame number),
            match ``cost`` and ``blend_frames``, else None.
    """

    first_touched: str | None
    contact_frame: int | None
    release_frame: int | None
    impulse_n_s: list[float]
    ball_speed_m_s: float | None
    ball_direction: list[float] | None
    deflection_deg: float | None
    switch_frame: int
    return_frame: int | None
    anticipation: bool
    tension: float
    delay_s: float
    transition: str = "return"
    reaction: dict | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    #: The simulation itself (not part of the JSON report).
    simulation: RagdollResult | None = field(default=None, repr=False)

    def as_dict(self) -> dict:
        """The report's fields as plain JSON values (without the simulation)."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "simulation"}


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _keyed_types(action: bpy.types.Action, arm: bpy.types.Object, frames: np.ndarray) -> np.ndarray:
    """The key type (enum value) the result's first curve has on each of ``frames`` (one key a frame)."""
    enum = bpy.types.Keyframe.bl_rna.properties["type"].enum_items
    fc = compat.fcurves_of(action, arm)[0]
    n = len(fc.keyframe_points)
    co = np.empty(2 * n)
    fc.keyframe_points.foreach_get("co", co)
    types = np.empty(n, np.int32)
    try:
        fc.keyframe_points.foreach_get("type", types)
    except (TypeError, RuntimeError):
        types[:] = enum["KEYFRAME"].value
    out = np.full(len(frames), enum["KEYFRAME"].value, np.int32)
    at = np.searchsorted(co[0::2], frames - 1e-4)
    ok = (at < n) & (np.abs(co[0::2][np.minimum(at, n - 1)] - frames) < 1e-4)
    out[ok] = types[at[ok]]
    return out


def _replace_action(result: BakeResult, arm: bpy.types.Object, pose, changed: np.ndarray,
                    types: np.ndarray, skel, missing, base, sampled) -> bpy.types.Action:
    """Write ``pose`` as the result action in place of the old one (same name, properties, fake user)."""
    old = result.action
    name, props, fake = old.name, {k: old[k] for k in old.keys()}, old.use_fake_user
    new = write_action(arm, name + ".impact", pose, assign=True, key_types=types, skel=skel,
                       unkeyed=missing, source=base, source_values=sampled, changed=changed)
    bpy.data.actions.remove(old)
    new.name = name
    for k, v in props.items():
        new[k] = v
    new.use_fake_user = fake
    return new


def _key_ball(result: BakeResult, sim: RagdollResult, end: int) -> None:
    """Rewrite the path action's location keys: as baked before the contact, Bullet's ball from the
    contact to the release, then free flight under gravity to ``end``."""
    obj, action = result.flight, result.path_action
    curves = sorted((fc for fc in compat.fcurves_of(action, obj) if fc.data_path == "location"),
                    key=lambda fc: fc.array_index)
    n = len(curves[0].keyframe_points)
    co = np.empty(2 * n)
    curves[0].keyframe_points.foreach_get("co", co)
    first = int(round(co[0]))
    frames = np.arange(first, max(end, int(round(co[-2]))) + 1, dtype=float)
    loc = np.stack([[fc.evaluate(f) for f in frames] for fc in curves], axis=1)
    c = int(sim.contact_frame)
    i_c = int(np.searchsorted(sim.frames, c))
    sim_f = sim.frames[i_c:]
    world = np.empty((len(frames), 3))
    at = np.searchsorted(frames, sim_f)
    world[at] = sim.ball_position[i_c:]
    after = frames > sim.frames[-1]
    tau = (frames[after] - sim.frames[-1]) / sim.fps
    p0 = sim.ball_position[-1] * sim.metres_per_unit
    v0 = sim.ball_velocity[-1]
    world[after] = (p0 + v0 * tau[:, None] + 0.5 * GRAVITY_VECTOR * tau[:, None] ** 2) / sim.metres_per_unit
    mask = frames >= c
    loc[mask] = world[mask]          # the flight object has no parent: its location is the world point
    key = np.empty(2 * len(frames))
    key[0::2] = frames
    linear = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value
    for k, fc in enumerate(curves):
        fc.keyframe_points.clear()
        fc.keyframe_points.add(len(frames))
        key[1::2] = loc[:, k]
        fc.keyframe_points.foreach_set("co", key)
        fc.keyframe_points.foreach_set("interpolation", [linear] * len(frames))
        fc.update()


def _put_markers(scene: bpy.types.Scene, threat_name: str, frames: dict[str, int]) -> None:
    for phase, frame in frames.items():
        name = marker_name(threat_name, phase)
        for m in [m for m in scene.timeline_markers if m.name == name]:
            scene.timeline_markers.remove(m)
        scene.timeline_markers.new(name, frame=int(frame))


def _simulated(sim: RagdollResult, model, base, frames: np.ndarray, then: str):
    """(``base`` with the simulated frames in, the simulation's channels, index of the switch, of the
    release: the last simulated frame); ImpactError when no frame is left after the release for what
    comes ``then`` (a phrase: "return to the capture")."""
    sim_pose = sim.pose_channels(model)
    pose = base.copy()
    i_s = int(np.searchsorted(frames, sim.frames[0]))
    i_r = i_s + len(sim.frames) - 1
    if i_r >= len(frames) - 1:
        raise ImpactError(f"the impact leaves no frames after the release (frame {int(sim.frames[-1])}) "
                          f"to {then} before the clip ends (frame {int(frames[-1])})")
    pose.rotation[i_s:i_r + 1] = sim_pose.rotation
    pose.location[i_s:i_r + 1] = sim_pose.location
    return pose, sim_pose, i_s, i_r


def _response_pose(sim: RagdollResult, model, base, capture, frames: np.ndarray, ret: int,
                   result: BakeResult):
    """(the result's channels with the simulation and the blend in, index of the switch, of the release,
    of the first frame back on the capture, warnings)."""
    pose, sim_pose, i_s, i_r = _simulated(sim, model, base, frames, "return to the capture")
    warnings = []
    offsets = rotation_offsets(sim_pose.rotation[-1], capture.rotation[i_r])
    angle = float(np.linalg.norm(offsets, axis=-1).max())
    least = max(ret - int(sim.frames[-1]), int(math.ceil(result.timing.ret - result.timing.hold_end)))
    length = return_frames(angle, sim.fps, least)
    if i_r + length >= len(frames):
        length = len(frames) - 1 - i_r
        warnings.append(f"the return after the impact is cut short by the clip's end "
                        f"(frame {int(frames[-1])})")
    span = slice(i_r - 1, i_r + length + 1)
    rot, loc = return_offsets(sim_pose.rotation[-1], sim_pose.rotation[-2], capture.rotation[span],
                              sim_pose.location[-1], sim_pose.location[-2], capture.location[span], length)
    end = i_r + 1 + length                     # the first frame back on the capture
    pose.rotation[i_r + 1:end], pose.location[i_r + 1:end] = rot, loc
    pose.rotation[end:] = capture.rotation[end:]
    pose.location[end:] = capture.location[end:]
    pose.scale[i_s:] = capture.scale[i_s:]
    return pose, i_s, i_r, end, warnings


def _check(result: BakeResult, transition: str, threshold: float) -> None:
    if transition not in TRANSITIONS:
        raise ImpactError(f"the transition must be one of {', '.join(TRANSITIONS)}, not {transition!r}")
    if not (math.isfinite(threshold) and threshold >= 0.0):
        raise ImpactError(f"the impulse threshold must be a number of N s >= 0, not {threshold}")
    for name in ("impact", "return"):
        if name not in result.markers:
            raise ImpactError(f"the bake of {result.threat_obj.name!r} has no {name} frame: bake it again")


def _reaction_pose(sim: RagdollResult, model, base, frames: np.ndarray, lib: Library):
    """(the result's channels with the simulation and the blend into the reaction in, index of the
    switch, of the release, of the first frame on the reaction, warnings, the transition).

    After the reaction clip's last frame its last pose is held to the result's end."""
    pose, sim_pose, i_s, i_r = _simulated(sim, model, base, frames, "blend into the reaction")
    n_after = len(frames) - 1 - i_r
    tr = transition_into(lib, model, sim.bone_world, sim_pose, n_after)
    pose.rotation[i_r + 1:], pose.location[i_r + 1:] = tr.blend.rotation, tr.blend.location
    pose.scale[i_s:i_r + 1] = base.scale[i_s:i_r + 1]
    pose.scale[i_r + 1:] = tr.blend.scale
    end = i_r + 1 + tr.blend.length
    warnings = []
    if end >= len(frames):
        warnings.append(f"the blend into the reaction is cut short by the clip's end "
                        f"(frame {int(frames[-1])})")
    left = len(tr.clip.frames) - 1 - tr.match.frame
    if left < n_after:
        warnings.append(f"the reaction {tr.clip.action.name!r} ends {left} frames after its matched frame; "
                        f"its last pose is held for the {n_after - left} frames after it")
    return pose, i_s, i_r, end, warnings, tr


@dataclass(frozen=True)
class ImpactSettings:
    """How the impact is simulated (:func:`apply_impact`'s options; the Bake panel and ``bake``)."""

    tension: float = 0.5
    delay_s: float = 0.05
    transition: str = "return"
    anticipation: bool = True
    reaction_library: str = ""
    impulse_threshold_n_s: float = DEFAULT_IMPULSE_THRESHOLD_N_S


def _library(result: BakeResult, scene: bpy.types.Scene, transition: str, name: str,
             base_action) -> Library | None:
    """The reaction library read (before the simulation, so a bad one changes nothing), or None when the
    transition cannot use one."""
    if transition == "return" or (transition == "auto" and not name):
        return None
    arm = result.armature
    try:
        model = analyse(arm, scene, frames=np.array([float(result.markers["impact"])]),
                        action=base_action).model
        return read_library(arm, scene, name, model, scene_fps(scene))
    except (ReactionError, RigError) as exc:
        raise ImpactError(str(exc)) from None


def _chosen(transition: str, lib: Library | None, impulse: float, threshold: float) -> tuple[bool, list[str]]:
    """(whether the result goes into the reaction library, warnings)."""
    if transition == "search":
        return True, []
    if transition == "auto" and impulse > threshold:
        if lib is None:
            return False, [f"the contact impulse {impulse:.1f} N s exceeds the threshold {threshold:g} N s "
                           "but no reaction library is set: the result returns to the capture"]
        return True, []
    return False, []


def apply_impact(result: BakeResult, scene: bpy.types.Scene, *, tension: float = 0.5, delay_s: float = 0.05,
                 transition: str = "return", anticipation: bool = True, reaction_library: str = "",
                 impulse_threshold_n_s: float = DEFAULT_IMPULSE_THRESHOLD_N_S) -> ImpactReport:
    """Make the impact of ``result``'s threat physical (Section V-C); see the module's docstring.

    Args:
        result: what :func:`.bake.bake_threat` returned (its action is rewritten, ``result.action``
            then names the new one).
        tension: the controller's tension, 0 (relaxed) to 1 (tense); delay_s: the least time
            simulated after the contact.
        transition: ``'return'`` (blend back to the capture), ``'search'`` (blend into the best frame
            of the reaction library, Zordan et al. 2005) or ``'auto'`` (into the library when the contact
            impulse exceeds ``impulse_threshold_n_s``, else back to the capture).
        anticipation: False simulates the same threat on the unmodified capture, and the result is then
            the capture with the simulated impact.
        reaction_library: the library's name (:mod:`.reaction`); needed by ``'search'``.

    ImpactError (nothing changed) on bad input or a simulation that cannot run.
    """
    _check(result, transition, impulse_threshold_n_s)
    arm = result.armature
    base_action = result.action if anticipation else result.source
    lib = _library(result, scene, transition, reaction_library, base_action)
    impact = int(result.markers["impact"])
    frame = (scene.frame_current, scene.frame_subframe)
    try:
        sim = simulate(arm, scene, base_action, result.poses.threat, impact, tension=tension,
                       delay_s=delay_s)
    except RagdollError as exc:
        raise ImpactError(str(exc)) from None
    common = dict(switch_frame=int(sim.switch_frame), anticipation=bool(anticipation), tension=float(tension),
                  delay_s=float(delay_s), timings_s=dict(sim.timings_s), simulation=sim)
    if sim.contact_frame is None:
        return ImpactReport(first_touched=None, contact_frame=None, release_frame=None,
                            impulse_n_s=[0.0, 0.0, 0.0], ball_speed_m_s=None, ball_direction=None,
                            deflection_deg=None, return_frame=int(result.markers["return"]), **common)
    try:
        model = analyse(arm, scene, frames=np.array([float(impact)]), action=base_action).model
    except RigError as exc:
        raise ImpactError(str(exc)) from None
    into, warnings = _chosen(transition, lib, float(np.linalg.norm(sim.impulse)), impulse_threshold_n_s)
    out = _rewrite(result, scene, sim, model, base_action, anticipation, lib if into else None)
    scene.frame_set(frame[0], subframe=frame[1])
    v_out = sim.ball_velocity[-1]
    speed = float(np.linalg.norm(v_out))
    return ImpactReport(first_touched=sim.first_touched, contact_frame=int(sim.contact_frame),
                        release_frame=int(sim.release_frame), impulse_n_s=[float(v) for v in sim.impulse],
                        ball_speed_m_s=speed, ball_direction=[float(v) for v in v_out / max(speed, 1e-12)],
                        deflection_deg=_angle_deg(result.poses.threat.velocity, v_out),
                        return_frame=out["return_frame"], warnings=warnings + out["warnings"],
                        transition="reaction" if into else "return", reaction=out["reaction"], **common)


def _rewrite(result: BakeResult, scene: bpy.types.Scene, sim: RagdollResult, model, base_action,
             anticipation: bool, lib: Library | None) -> dict:
    """Key the response into the result action, the ball's flight and the markers; a dict of the
    report's ``return_frame``, ``reaction`` and ``warnings``."""
    arm, skel = result.armature, model.skeleton
    ret = int(result.markers["return"])
    first, last = (int(round(v)) for v in result.source.frame_range)
    frames = np.arange(first, last + 1, dtype=float)
    sampled = sample_pose_channels(arm, base_action, frames, "current", skel)
    base, missing = pose_channels_from(sampled, skel)
    tr = None
    if lib is None:
        capture = base if not anticipation else pose_channels_from(
            sample_pose_channels(arm, result.source, frames, "current", skel), skel)[0]
        pose, i_s, i_r, end, warnings = _response_pose(sim, model, base, capture, frames, ret, result)
    else:
        pose, i_s, i_r, end, warnings, tr = _reaction_pose(sim, model, base, frames, lib)
    enum = bpy.types.Keyframe.bl_rna.properties["type"].enum_items
    types = _keyed_types(result.action, arm, frames) if anticipation else np.full(
        len(frames), enum["KEYFRAME"].value, np.int32)
    types[i_s:i_r + 1] = enum[PHYSICS_KEY].value
    types[i_r + 1:end] = enum[BLEND_KEY].value
    if tr is not None:
        types[end:] = enum["KEYFRAME"].value
    changed = np.arange(i_s, len(frames))
    result.action = _replace_action(result, arm, pose, changed, types, skel, missing, base, sampled)
    end_frame = int(frames[min(end, len(frames) - 1)])
    _key_ball(result, sim, max(end_frame, ret))
    marks = {"contact": int(sim.contact_frame), "release": int(sim.release_frame)}
    if tr is not None:
        marks["reaction"] = end_frame
    elif end_frame > ret:
        marks["return"] = end_frame
    _put_markers(scene, result.threat_obj.name, marks)
    result.markers.update(marks)
    return {"return_frame": None if tr is not None else max(end_frame, ret),
            "reaction": None if tr is None else tr.as_dict(), "warnings": warnings}
