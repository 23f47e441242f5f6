"""The non-destructive bake: a threat's anticipation written as a new action (Sections V-A and V-B).

For one threat Empty and its target armature, :func:`bake_threat` runs three stages: :func:`plan`
reads and computes (no data changes), :func:`apply` writes, :func:`report` sums up.  It

* reads the armature's **source** action (:func:`.source.source_of`: the user's own, whatever bake
  result or pose preview is shown), mapped and measured by :func:`.analysis.motion_analysis` (an
  unchanged source, already read by Add Threat, Aim or an earlier bake, is re-read only to check it);
* times the anticipation (:func:`..core.timing.timing`, Fig. 6) inside the clip, computes the key poses
  (:func:`.poses.threat_poses`: origination, startle and sustained pose with its balance, Sections III-B
  to IV) and synthesises the motion from recognition to return (:func:`..core.synthesis.synthesize`);
* writes a NEW action ``<source>.<threat>`` on the armature with one key per frame of the clip for every
  bone (the source's channels outside the window, the synthesised ones inside), makes it the active
  action (and slot), keeps the source with a fake user and never modifies its keys.  The startle and
  sustained key frames carry exactly the key poses and are typed ``'KEYFRAME'``; the synthesised frames
  between are ``'BREAKDOWN'`` (``'MOVING_HOLD'`` while the sustained pose is held);
* puts timeline markers ``<threat>:recognize``, ``:startle`` (when used), ``:sustain``, ``:impact`` and
  ``:return`` on the phases' frames;
* keys a new sphere Empty ``<threat>.flight`` (the bake's, beside the threat) along the threat's
  predicted ballistic path (Section III-A) from recognition to impact and on past it to the return (the
  kinematic bake hits nothing), in a new action ``<threat>.path``; its location at the impact frame is
  the collision point.  The threat Empty itself is never keyed: it stays the user's control, so a
  re-aim after a bake holds on every frame and the next bake uses it (the Bake panel says when the
  threat changed since the bake shown).

Each result records what it was made from and for as ID pointers (:mod:`.source`): the source action,
the armature, the threat, the flight object and the names of its markers, so a renamed armature or
threat is still found and a deleted threat's flight and markers still go.

The report (``BakeResult.report``, also stored as JSON on the result action) gives every phase's marker
frame, the Timing, the sustained pose's balance iterations and the wall-clock split (``time.perf_counter``)
into ``read`` (mapping and measuring the whole source clip), ``balance`` (the key poses: rules and the
Section IV balance search, :func:`..core.anticipation.anticipate`), ``synthesis`` (the window, with its
per-frame balance, :func:`..core.synthesis.synthesize`) and ``keys`` (writing the action with its key
types in one pass, markers, the flight's path, and the scene re-evaluated on the current frame), and
``read_reused``: whether the read found the source unchanged since an earlier reading and reused its
measurements (a "warm" bake) or measured it afresh ("cold").

Baking again replaces the previous result, markers and flight of the same threat instead of stacking them;
:func:`clear_bake` restores the source action and removes them all.  The dynamic response after the
impact is simulated with ``physics`` (:func:`.impact.apply_impact`, Section V-C): the ragdoll's response
keyed from the switch to the release, then blended back to the capture; kinematic by default.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import bpy
import numpy as np

from .. import compat
from ..core import threat as core_threat
from ..core.skeleton import PoseChannels
from ..core.synthesis import Synthesis, synthesize
from ..core.threat import Threat, clamp_ttc
from ..core.timing import Timing, TimingError, timing
from .action_io import write_action
from .analysis import Analysis, motion_analysis
from .impact import ImpactError, ImpactSettings, apply_impact
from .poses import PoseError, ThreatPoses, checked_threat, threat_poses
from .preview import end_preview, threat_inputs
from .rig_read import RigError, role_map_for, scene_fps
from .source import (
    ALL_MARKER_PHASES,
    PHASES,
    REPORT,
    RESULT_ARMATURE,
    RESULT_ARMATURE_ID,
    RESULT_FLIGHT,
    RESULT_INPUTS,
    RESULT_MARKERS,
    RESULT_THREAT,
    RESULT_THREAT_ID,
    SOURCE,
    SOURCE_FAKE_USER,
    SOURCE_ID,
    SOURCE_SLOT,
    Source,
    SourceError,
    assign,
    is_bake_result,
    is_previewing,
    marker_name,
    result_armature,
    result_source,
    result_threat,
    slot_identifier,
    source_of,
    stored_name,
)
from .threat_object import (
    COLLECTION_NAME,
    ThreatError,
    aim_object,
    is_threat,
    scene_threats,
    target_armature,
    threat_collection,
)

#: Custom properties on a threat's path action: PATH_OF its threat Empty (an ID pointer; the Empty's name
#: in files of earlier versions, which keyed the Empty itself and also wrote the other two).
PATH_OF = "anticipation_path_of"
PATH_LOCATION = "anticipation_path_location"    # earlier versions: the Empty's location before the path
PATH_PREVIOUS = "anticipation_path_previous"    # earlier versions: the Empty's own action before it
PATH_SUFFIX = ".path"
#: Custom property on the flight object: the threat Empty it flies for (ID pointer).
FLIGHT_OF = "anticipation_flight_of"
FLIGHT_SUFFIX = ".flight"



class BakeError(ValueError):
    """A bake that cannot be made; the message says why.  Nothing was changed."""


@dataclass
class BakeResult:
    """What :func:`bake_threat` made, and its report."""

    threat_obj: bpy.types.Object
    armature: bpy.types.Object
    source: bpy.types.Action
    action: bpy.types.Action
    path_action: bpy.types.Action
    flight: bpy.types.Object
    timing: Timing
    synthesis: Synthesis
    poses: ThreatPoses
    markers: dict[str, int]
    report: dict = field(default_factory=dict)

    @property
    def warnings(self) -> list[str]:
        return self.report.get("warnings", [])


# ---------------------------------------------------------------------------------------------------
# Source and results
# ---------------------------------------------------------------------------------------------------

def results_of(source: bpy.types.Action, armature: bpy.types.Object | None = None,
               threat_obj: bpy.types.Object | None = None) -> list[bpy.types.Action]:
    """The bake results made from ``source`` (on ``armature``, for ``threat_obj`` when given), found by
    their stored pointers whatever was renamed since."""
    out = []
    for act in bpy.data.actions:
        if not is_bake_result(act) or result_source(act) != source:
            continue
        arm = result_armature(act)
        if armature is not None and arm is not None and arm != armature:
            continue
        if threat_obj is not None and result_threat(act) != threat_obj:
            continue
        out.append(act)
    return out


# ---------------------------------------------------------------------------------------------------
# The threat Empty's path
# ---------------------------------------------------------------------------------------------------

def path_action_of(threat_obj: bpy.types.Object) -> bpy.types.Action | None:
    """The Empty's active action when it is a path an earlier version keyed on the Empty, else None."""
    ad = threat_obj.animation_data
    act = ad.action if ad is not None else None
    return act if act is not None and act.get(PATH_OF) is not None else None


def _fcurve_location(action: bpy.types.Action, obj: bpy.types.Object, frame: float) -> np.ndarray | None:
    loc = np.full(3, np.nan)
    for fc in compat.fcurves_of(action, obj):
        if fc.data_path == "location" and 0 <= fc.array_index < 3:
            loc[fc.array_index] = fc.evaluate(frame)
    return None if np.isnan(loc).any() else loc


def _detach_path(threat_obj: bpy.types.Object, scene: bpy.types.Scene) -> tuple | None:
    """Unassign a path an earlier version keyed on the Empty and put the Empty back on its collision point.

    If the Empty was moved (re-aimed) since the path was last evaluated, its current location is kept:
    it is the new collision point.  Returns what :func:`_reattach_path` needs to undo this, or None.
    """
    action = path_action_of(threat_obj)
    if action is None:
        return None
    cur = np.array(threat_obj.location, float)
    keyed_now = _fcurve_location(action, threat_obj, scene.frame_current)
    stored = action.get(PATH_LOCATION)
    point = np.array(stored, float) if stored is not None else cur
    if keyed_now is not None and np.abs(keyed_now - cur).max() > 1e-5 * max(1.0, np.abs(cur).max()):
        point = cur  # moved by hand (or re-aimed) after the bake: that is where the threat is now
    slot = slot_identifier(threat_obj)
    previous = bpy.data.actions.get(str(action.get(PATH_PREVIOUS, "")))
    assign(threat_obj, previous)
    threat_obj.location = point.tolist()
    return (action, slot, cur)


def _reattach_path(threat_obj: bpy.types.Object, state: tuple | None) -> None:
    if state is None:
        return
    action, slot, loc = state
    assign(threat_obj, action, slot)
    threat_obj.location = loc.tolist()


def _legacy_paths(threat_name: str) -> list[bpy.types.Action]:
    """The path actions an earlier version keyed on the Empty named ``threat_name``."""
    return [a for a in bpy.data.actions if a.get(PATH_OF) == threat_name]


def _remove_legacy_paths(threat_name: str, threat_obj: bpy.types.Object | None) -> list[str]:
    """Remove the paths an earlier version keyed on a threat Empty (it keeps its current location)."""
    names = []
    for act in _legacy_paths(threat_name):
        ad = threat_obj.animation_data if threat_obj is not None else None
        if ad is not None and ad.action == act:
            assign(threat_obj, bpy.data.actions.get(str(act.get(PATH_PREVIOUS, ""))))
        names.append(act.name)
        bpy.data.actions.remove(act)
    return names


def _remove_flight(flight: bpy.types.Object | None) -> list[str]:
    """Remove a flight object and its path action; returns the action's name (none if it had none)."""
    if flight is None or FLIGHT_OF not in flight:
        return []
    ad = flight.animation_data
    act = ad.action if ad is not None else None
    bpy.data.objects.remove(flight)
    if act is not None and PATH_OF in act:
        name = act.name
        bpy.data.actions.remove(act)
        return [name]
    return []


def _remove_flights(threat_obj: bpy.types.Object, results: Iterable[bpy.types.Action] = ()) -> list[str]:
    """Remove the flight objects of ``threat_obj`` and of ``results`` (with their paths), and the paths
    an earlier version keyed on the Empty itself; returns the removed paths' names."""
    flights = {o for o in bpy.data.objects if FLIGHT_OF in o and o[FLIGHT_OF] == threat_obj}
    flights |= {r.get(RESULT_FLIGHT) for r in results} - {None}
    names = []
    for f in flights:
        names += _remove_flight(f)
    return names + _remove_legacy_paths(threat_obj.name, threat_obj)


def _new_flight(threat_obj: bpy.types.Object) -> bpy.types.Object:
    """A sphere Empty the size of the threat, beside it (same collections), that the bake keys."""
    flight = bpy.data.objects.new(threat_obj.name + FLIGHT_SUFFIX, None)
    flight.empty_display_type = "SPHERE"
    flight.empty_display_size = threat_obj.empty_display_size
    flight.scale = threat_obj.matrix_world.to_scale()
    flight[FLIGHT_OF] = threat_obj
    for coll in threat_obj.users_collection:
        coll.objects.link(flight)
    return flight


def write_path(threat_obj: bpy.types.Object, tp: ThreatPoses, t: Timing) -> tuple[bpy.types.Object,
                                                                                bpy.types.Action]:
    """Key a new flight object on the threat's predicted ballistic path (Section III-A), in a new action
    ``<threat>.path``; returns (flight object, action).

    One linear key per frame from the last frame before recognition to the first frame after the
    return: before the impact the path flown into the collision point, after it the same ballistic
    path continued (nothing is hit in the kinematic bake).  The key at the impact frame is the collision
    point.  The flight object has no parent, so its location is the path's world position.
    """
    threat = tp.threat
    first = int(math.floor(t.recognize + 1e-9))
    last = int(math.ceil(t.ret - 1e-9))
    frames = np.arange(first, max(last, int(round(t.impact))) + 1, dtype=float)
    tau = (t.impact - frames) / t.fps          # seconds before impact (negative after it)
    loc = threat.state_before(tau).position_units()
    flight = _new_flight(threat_obj)
    action = bpy.data.actions.new(threat_obj.name + PATH_SUFFIX)
    action[PATH_OF] = threat_obj
    writer = compat.FCurveWriter(action, flight)
    n = len(frames)
    co = np.empty(2 * n, dtype=np.float32)
    co[0::2] = frames
    linear = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value
    interp = np.full(n, linear, dtype=np.int32)
    for k in range(3):
        fc = writer.new("location", k, "Object Transforms")
        fc.keyframe_points.add(n)
        co[1::2] = loc[:, k]
        fc.keyframe_points.foreach_set("co", co)
        fc.keyframe_points.foreach_set("interpolation", interp)
        fc.update()
    compat.assign_action(flight, action, writer.slot)
    return flight, action


# ---------------------------------------------------------------------------------------------------
# Markers
# ---------------------------------------------------------------------------------------------------

def marker_frames(t: Timing, syn: Synthesis) -> dict[str, int]:
    """The integer frame of each phase's marker.

    recognize and impact: the nearest frame; startle and sustain: the frames their poses are keyed on;
    return: the first frame back on the mocap (``ceil`` of the return time).
    """
    out = {"recognize": int(round(t.recognize))}
    if "startle" in syn.key_frames:
        out["startle"] = int(syn.key_frames["startle"])
    out["sustain"] = int(syn.key_frames["sustained"])
    out["impact"] = int(round(t.impact))
    out["return"] = int(math.ceil(t.ret - 1e-9))
    return out


def remove_markers(scene: bpy.types.Scene, threat_name: str) -> int:
    """Remove the markers ``<threat>:<phase>`` of one threat; returns how many."""
    names = {marker_name(threat_name, p) for p in ALL_MARKER_PHASES}
    gone = [m for m in scene.timeline_markers if m.name in names]
    for m in gone:
        scene.timeline_markers.remove(m)
    return len(gone)


def put_markers(scene: bpy.types.Scene, threat_name: str, frames: dict[str, int]) -> None:
    remove_markers(scene, threat_name)
    for phase in PHASES:
        if phase in frames:
            scene.timeline_markers.new(marker_name(threat_name, phase), frame=int(frames[phase]))


# ---------------------------------------------------------------------------------------------------
# The bake
# ---------------------------------------------------------------------------------------------------

class _StartleOverride:
    """Temporarily set the Empty's startle flag (restored on exit); ``None`` leaves it alone."""

    def __init__(self, obj: bpy.types.Object, startle: bool | None) -> None:
        self.pg = obj.anticipation_threat
        self.value = startle
        self.saved = None

    def __enter__(self):
        if self.value is not None and bool(self.pg.startle) != bool(self.value):
            self.saved = bool(self.pg.startle)
            self.pg.startle = bool(self.value)
        return self

    def __exit__(self, *exc) -> None:
        if self.saved is not None:
            self.pg.startle = self.saved


def _clip_range(action: bpy.types.Action) -> tuple[float, float]:
    start, end = action.frame_range
    return float(math.ceil(start - 1e-4)), float(math.floor(end + 1e-4))


def _timing_of(threat_obj: bpy.types.Object, ttc: float, startle: bool, fps: float, first: float,
               last: float) -> Timing:
    frame = float(threat_obj.anticipation_threat.impact_frame)
    try:
        return timing(frame, fps, ttc, startle=startle, first_frame=first, last_frame=last)
    except TimingError as exc:
        raise BakeError(f"threat {threat_obj.name!r}: {exc}") from None


def _key_types(frames: np.ndarray, t: Timing, syn: Synthesis) -> np.ndarray:
    """Keyframe type per frame: 'KEYFRAME' outside the window and on the key poses, 'BREAKDOWN' on
    the synthesised frames, 'MOVING_HOLD' while the sustained pose is held."""
    items = bpy.types.Keyframe.bl_rna.properties["type"].enum_items
    key, brk, hold = (items[k].value for k in ("KEYFRAME", "BREAKDOWN", "MOVING_HOLD"))
    out = np.full(len(frames), key, dtype=np.int32)
    inside = (frames > t.recognize + 1e-6) & (frames < t.ret - 1e-6)
    out[inside] = brk
    sus = syn.key_frames["sustained"]
    out[inside & (frames > sus) & (frames <= t.hold_end + 1e-6)] = hold
    for f in syn.key_frames.values():
        out[np.abs(frames - f) < 1e-6] = key
    return out


def _compose(clip: PoseChannels, syn: Synthesis, tp: ThreatPoses) -> tuple[PoseChannels, dict[str, float]]:
    """The clip's channels with the synthesised window in place, and the key poses exactly on their
    key frames.  Returns the channels and, per key pose, how far (rotation, degrees; location, metres)
    the synthesis had left it (the balance and the feet's root shift move it slightly)."""
    frames = np.asarray(clip.frames, float)
    loc, rot, scl = clip.location.copy(), clip.rotation.copy(), clip.scale.copy()
    idx = np.searchsorted(frames, syn.frames - 1e-6)
    if not np.all(np.abs(frames[np.clip(idx, 0, len(frames) - 1)] - syn.frames) < 1e-6):
        raise BakeError("the synthesised window is not on the clip's frames")
    loc[idx], rot[idx], scl[idx] = syn.pose.location, syn.pose.rotation, syn.pose.scale
    mpu = tp.analysis.model.metres_per_unit
    drift = {}
    keys = {"sustained": tp.poses.sustained.pose, "startle": tp.poses.startle}
    for name, frame in syn.key_frames.items():
        pose = keys.get(name)
        if pose is None:
            continue
        i = int(np.argmin(np.abs(frames - frame)))
        dots = np.abs(np.sum(rot[i] * pose.rotation[0], axis=-1)).clip(0.0, 1.0)
        drift[f"{name}_deg"] = float(np.degrees(2 * np.arccos(dots)).max())
        drift[f"{name}_m"] = float(np.abs(loc[i] - pose.location[0]).max() * mpu)
        loc[i], rot[i], scl[i] = pose.location[0], pose.rotation[0], pose.scale[0]
    return PoseChannels(frames.copy(), loc, rot, scl), drift


def _check_threat(threat_obj: bpy.types.Object | None, scene: bpy.types.Scene) -> bpy.types.Object:
    if not is_threat(threat_obj):
        name = getattr(threat_obj, "name", None)
        raise BakeError(f"{name!r} is not a threat (an Empty made by Add Threat)")
    if scene.objects.get(threat_obj.name) is not threat_obj:
        raise BakeError(f"threat {threat_obj.name!r} is not in scene {scene.name!r}")
    try:
        arm = target_armature(threat_obj, scene)
    except ThreatError as exc:
        raise BakeError(str(exc)) from None
    try:
        role_map_for(arm)
    except RigError as exc:
        raise BakeError(str(exc)) from None
    return arm


def _bake_source(arm: bpy.types.Object) -> Source:
    """:func:`.source.source_of` ``arm``, as a BakeError."""
    try:
        return source_of(arm)
    except SourceError as exc:
        raise BakeError(str(exc)) from None


class _SourceShown:
    """Within, the armature shows its source action and the threat Empty stands on its collision point
    (a path an earlier version keyed on it detached) on the current frame.  If the block raises, both are
    put back as they were; otherwise they stay so for :func:`apply`, which writes on that state."""

    def __init__(self, arm: bpy.types.Object, source: Source, threat_obj: bpy.types.Object,
                 scene: bpy.types.Scene) -> None:
        self.arm, self.source, self.threat_obj, self.scene = arm, source, threat_obj, scene

    def __enter__(self):
        ad = self.arm.animation_data
        self.before = (ad.action if ad is not None else None, slot_identifier(self.arm))
        self.frame = (self.scene.frame_current, self.scene.frame_subframe)
        self.path_state = _show_source(self.arm, self.source, self.threat_obj, self.scene)
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is not None:
            _reattach_path(self.threat_obj, self.path_state)
            assign(self.arm, *self.before)
            self.scene.frame_set(self.frame[0], subframe=self.frame[1])


def _show_source(arm: bpy.types.Object, source: Source, threat_obj: bpy.types.Object,
                scene: bpy.types.Scene) -> tuple | None:
    """Show ``source`` on ``arm`` and put the threat Empty on its collision point, evaluated on the current
    frame; returns what :func:`_reattach_path` needs to put the Empty's path back."""
    frame = (scene.frame_current, scene.frame_subframe)
    assign(arm, source.action, source.slot)
    state = _detach_path(threat_obj, scene)
    scene.frame_set(frame[0], subframe=frame[1])
    return state


@dataclass
class BakePlan:
    """What :func:`plan` read and computed for one bake: the source's analysis, the Fig. 6 timing, the
    key poses (Sections III-B to IV), the synthesised window (Sections V-A and V-B) and the channels of
    the whole result.  Nothing of it is in the scene yet."""

    threat_obj: bpy.types.Object
    armature: bpy.types.Object
    source: Source
    analysis: Analysis
    reused: bool          # the analysis was the cached one of the unchanged source
    timing: Timing
    poses: ThreatPoses
    synthesis: Synthesis
    pose: PoseChannels    # the result's channels on every frame of the clip
    drift: dict[str, float]
    warnings: list[str]
    clock: dict[str, float]   # time.perf_counter() at the start and after reading, balance and synthesis


@dataclass
class Written:
    """What :func:`apply` put in the scene."""

    action: bpy.types.Action
    path_action: bpy.types.Action
    flight: bpy.types.Object
    markers: dict[str, int]
    warnings: list[str]
    end: float            # time.perf_counter() when it was done


def _read(threat_obj: bpy.types.Object, arm: bpy.types.Object, scene: bpy.types.Scene, source: Source,
          analysis: Analysis | None) -> tuple[Analysis, bool, Threat]:
    """(the source's analysis, whether it was reused, the checked threat): ``analysis`` when it is of
    this armature's source, else the cached :func:`.analysis.motion_analysis`."""
    reused = analysis is not None and analysis.obj == arm and analysis.data.action == source.action
    try:
        if not reused:
            analysis, reused = motion_analysis(arm, scene)
        threat, _ = checked_threat(threat_obj, scene, analysis)
    except (PoseError, RigError) as exc:
        raise BakeError(str(exc)) from None
    return analysis, reused, threat


def plan(threat_obj: bpy.types.Object, scene: bpy.types.Scene,
         startle: bool | None = None, analysis: Analysis | None = None) -> BakePlan:
    """Read the source motion and compute the bake (BakeError on bad input, the scene as it was).

    No data is changed; what is shown is: the armature shows its source and the threat Empty stands on
    its collision point, the state :func:`apply` writes on (reading the user's motion needs it shown).

    The stages of the paper: the source's analysis (Section III-B), the timing of the anticipation
    inside the clip (Fig. 6), the key poses (rules and balance, Sections III-C and IV), the synthesised
    motion from recognition to return (Sections V-A and V-B), and the clip's channels with the window in.
    """
    clock = {"start": time.perf_counter()}
    arm = _check_threat(threat_obj, scene)
    source = _bake_source(arm)
    fps = scene_fps(scene)
    first, last = _clip_range(source.action)
    pg = threat_obj.anticipation_threat
    use_startle = bool(pg.startle) if startle is None else bool(startle)
    _timing_of(threat_obj, clamp_ttc(pg.ttc)[0], use_startle, fps, first, last)  # the cheap check first

    with _SourceShown(arm, source, threat_obj, scene), _StartleOverride(threat_obj, startle):
        analysis, reused, threat = _read(threat_obj, arm, scene, source, analysis)
        clock["read"] = time.perf_counter()
        frames = analysis.data.frames
        tm = _timing_of(threat_obj, threat.ttc, use_startle, analysis.fps, float(frames[0]),
                        float(frames[-1]))
        try:
            tp = threat_poses(threat_obj, scene, analysis)
        except PoseError as exc:
            raise BakeError(str(exc)) from None
        clock["balance"] = time.perf_counter()
        syn = synthesize(analysis.model, analysis.data.pose, analysis.world, analysis.fps, tp.poses, tm,
                         analysis.support.planted, analysis.support.ground)
        clock["synthesis"] = time.perf_counter()
        pose, drift = _compose(analysis.data.pose, syn, tp)
    warnings = []
    if use_startle and "startle" not in syn.key_frames:
        warnings.append("no room for a startle between recognition and the sustained pose: none keyed")
    return BakePlan(threat_obj=threat_obj, armature=arm, source=source, analysis=analysis, reused=reused,
                    timing=tm, poses=tp, synthesis=syn, pose=pose, drift=drift, warnings=warnings,
                    clock=clock)


def apply(p: BakePlan, scene: bpy.types.Scene) -> Written:
    """Write a :class:`BakePlan` into the scene, right after :func:`plan`: the only stage that changes data.

    The previous result, markers and flight of the same threat (found by pointer, whatever was renamed)
    are replaced; a pose preview of the armature is ended; the source keeps a fake user and its keys.
    """
    arm, threat_obj, source = p.armature, p.threat_obj, p.source
    frame = (scene.frame_current, scene.frame_subframe)
    if is_previewing(arm):
        end_preview(arm)
        assign(arm, source.action, source.slot)
    old = results_of(source.action, arm, threat_obj)
    _remove_flights(threat_obj, old)
    for r in old:
        _remove_result_markers(scene, r)
        bpy.data.actions.remove(r)
    name = f"{source.action.name}.{threat_obj.name}"
    action = _write_result(arm, name, p.pose, p.timing, p.synthesis, p.analysis)
    _record(action, source, arm, threat_obj)
    # Kept when saved though another threat's result is the one shown (Clear Bake removes it).
    action.use_fake_user = True
    warnings = []
    if action.name != name:
        warnings.append(f"an action named {name!r} that is not a bake result exists: the result is "
                        f"{action.name!r}")
    source.action.use_fake_user = True
    markers = marker_frames(p.timing, p.synthesis)
    put_markers(scene, threat_obj.name, markers)
    action[RESULT_MARKERS] = [marker_name(threat_obj.name, ph) for ph in PHASES if ph in markers]
    flight, path = write_path(threat_obj, p.poses, p.timing)
    action[RESULT_FLIGHT] = flight
    scene.frame_set(frame[0], subframe=frame[1])
    return Written(action=action, path_action=path, flight=flight, markers=markers, warnings=warnings,
                   end=time.perf_counter())


def _record(action: bpy.types.Action, source: Source, arm: bpy.types.Object,
            threat_obj: bpy.types.Object) -> None:
    """Store on a result what it was made from and for: pointers, and the names earlier versions read."""
    action[SOURCE] = source.action.name
    action[SOURCE_ID] = source.action
    action[SOURCE_SLOT] = source.slot
    action[SOURCE_FAKE_USER] = source.fake_user
    action[RESULT_THREAT] = threat_obj.name
    action[RESULT_THREAT_ID] = threat_obj
    action[RESULT_ARMATURE] = arm.name
    action[RESULT_ARMATURE_ID] = arm
    action[RESULT_INPUTS] = threat_inputs(threat_obj)


def _remove_result_markers(scene: bpy.types.Scene, result: bpy.types.Action) -> None:
    """Remove the markers of a result's threat: the names its bake put, and every phase's marker under
    the threat's name then and now (earlier versions stored no names)."""
    names = {str(n) for n in result.get(RESULT_MARKERS, [])}
    threat = result_threat(result)
    for tname in {stored_name(result, RESULT_THREAT), threat.name if threat is not None else ""} - {""}:
        names |= {marker_name(tname, ph) for ph in ALL_MARKER_PHASES}
    for m in [m for m in scene.timeline_markers if m.name in names]:
        scene.timeline_markers.remove(m)


def is_out_of_date(result: bpy.types.Action) -> bool:
    """Whether the threat of a bake result was changed (moved, re-aimed, edited) since it was baked."""
    threat = result_threat(result)
    if threat is None or RESULT_INPUTS not in result:
        return False
    return str(result[RESULT_INPUTS]) != threat_inputs(threat)


def report(p: BakePlan, w: Written) -> dict:
    """The bake's report: phases, timing, balance, drift of the key poses, wall-clock split, warnings."""
    tm, syn, tp, fps = p.timing, p.synthesis, p.poses, p.analysis.fps
    lo, hi = tm.window
    c = p.clock
    compute = w.end - c["start"]
    rep = {
        "name": p.threat_obj.name,
        "armature": p.armature.name,
        "source_action": p.source.action.name,
        "action": w.action.name,
        "path_action": w.path_action.name,
        "fps": float(fps),
        "physics": False,
        "startle": "startle" in syn.key_frames,
        "frames": {ph: w.markers.get(ph) for ph in PHASES},
        "timing": {k: (None if v is None else float(v)) for k, v in tm.as_dict().items()},
        "window": [int(lo), int(hi)],
        "key_frames": {k: int(v) for k, v in syn.key_frames.items()},
        "support_side": syn.support_side,
        "balance": {"iterations": int(tp.poses.sustained.balance.iterations),
                    "converged": bool(tp.poses.sustained.balance.success),
                    "margin_after_m": float(tp.poses.sustained.margin_after_m),
                    "synthesis_margin_min_m": _nanmin(syn.margin_m),
                    **{k: float(v) for k, v in syn.stats.items()}},
        "key_pose_drift": p.drift,
        "timings_s": {"read": c["read"] - c["start"], "balance": c["balance"] - c["read"],
                      "synthesis": c["synthesis"] - c["balance"], "keys": w.end - c["synthesis"],
                      "total": compute},
        # Whether the read reused the cached analysis of the unchanged source (a "warm" bake: the keys
        # are re-read only to check them); a "cold" one measured the clip afresh.
        "read_reused": bool(p.reused),
        # Clip seconds of the baked window per compute second: the whole bake, and without reading the clip.
        "realtime_factor": _rate((hi - lo + 1) / fps, compute),
        "realtime_factor_without_read": _rate((hi - lo + 1) / fps, w.end - c["read"]),
        "warnings": tp.warnings + p.warnings + w.warnings,
    }
    return _finite(rep)


def bake_threat(threat_obj: bpy.types.Object, scene: bpy.types.Scene,
                physics: bool | ImpactSettings = False, startle: bool | None = None,
                analysis: Analysis | None = None) -> BakeResult:
    """Bake one threat's anticipation onto its target armature (Sections V-A and V-B): :func:`plan`,
    :func:`apply`, :func:`report`.

    Args:
        threat_obj: the threat Empty (its target armature is the character).
        scene: the scene (frame rate, markers).
        physics: simulate the impact after the anticipation (Section V-C): True with the default
            :class:`.impact.ImpactSettings`, or the settings; False keeps the bake kinematic.
        startle: force the startle on or off; ``None`` uses the threat's own setting.
        analysis: the :func:`.analysis.motion_analysis` of the armature's source when the caller has it.

    Raises BakeError (nothing changed) on a bad threat or rig, or an impact too close to the clip's start
    for the TTC (the message says how much time there is).
    """
    p = plan(threat_obj, scene, startle=startle, analysis=analysis)
    w = apply(p, scene)
    rep = report(p, w)
    result = BakeResult(threat_obj=threat_obj, armature=p.armature, source=p.source.action, action=w.action,
                        path_action=w.path_action, flight=w.flight, timing=p.timing, synthesis=p.synthesis,
                        poses=p.poses, markers=w.markers, report=rep)
    if physics:
        _simulate_impact(result, scene, physics if isinstance(physics, ImpactSettings) else ImpactSettings())
    result.action[REPORT] = json.dumps(_finite(rep))
    return result


def _simulate_impact(result: BakeResult, scene: bpy.types.Scene, settings: ImpactSettings) -> None:
    """The dynamic response (Section V-C) on a written bake, added to its report; BakeError when the
    simulation cannot run (the kinematic bake stays)."""
    try:
        imp = apply_impact(result, scene, tension=settings.tension, delay_s=settings.delay_s,
                           transition=settings.transition, anticipation=settings.anticipation,
                           reaction_library=settings.reaction_library,
                           impulse_threshold_n_s=settings.impulse_threshold_n_s)
    except ImpactError as exc:
        raise BakeError(f"threat {result.threat_obj.name!r}: {exc}") from None
    rep = result.report
    rep.update(physics=True, impact=_finite(imp.as_dict()), action=result.action.name,
               warnings=rep["warnings"] + imp.warnings)
    rep["frames"].update({k: result.markers.get(k) for k in ("contact", "release", "reaction", "return")})


def _rate(seconds: float, compute: float) -> float | None:
    return seconds / compute if compute > 0 else None


def _finite(value):
    """``value`` (nested dicts and lists) with non-finite floats as None, for JSON and ID properties."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _nanmin(a: np.ndarray) -> float | None:
    a = np.asarray(a, float)
    return float(np.nanmin(a)) if np.isfinite(a).any() else None


def _write_result(arm: bpy.types.Object, name: str, pose: PoseChannels, tm: Timing,
                  syn: Synthesis, analysis: Analysis) -> bpy.types.Action:
    """The result action, keyed in one pass: values, linear interpolation and key types per frame.

    It animates what the source action animates and what the anticipation changes: a channel the
    source does not key and the bake leaves as it was is not written (:func:`.action_io.write_action`).
    """
    frames = np.asarray(pose.frames, float)
    types = _key_types(frames, tm, syn)
    # The frames _compose changed: the synthesised window's and the key poses'.
    changed = np.concatenate([np.searchsorted(frames, syn.frames - 1e-6),
                              [int(np.argmin(np.abs(frames - f))) for f in syn.key_frames.values()]])
    return write_action(arm, name, pose, assign=True, key_types=types, skel=analysis.model.skeleton,
                        unkeyed=analysis.data.missing, source=analysis.data.pose,
                        source_values=analysis.data.sampled, changed=changed.astype(int))


def _resolve_threats(scene: bpy.types.Scene, armature: bpy.types.Object | None,
                     threats: Iterable | None) -> list[bpy.types.Object]:
    if threats is None:
        found = [t for t in scene_threats(scene)
                 if armature is None or t.anticipation_threat.target == armature]
        if not found:
            where = f" aimed at {armature.name!r}" if armature is not None else ""
            raise BakeError(f"no threat{where} in scene {scene.name!r}: add one with Add Threat")
        return sorted(found, key=lambda o: o.name)
    out = []
    for t in threats:
        obj = bpy.data.objects.get(t) if isinstance(t, str) else t
        if obj is None:
            raise BakeError(f"no object named {t!r} in the file")
        if not is_threat(obj):
            raise BakeError(f"{obj.name!r} is not a threat (an Empty made by Add Threat)")
        if armature is not None and obj.anticipation_threat.target != armature:
            tgt = obj.anticipation_threat.target
            raise BakeError(f"threat {obj.name!r} aims at {getattr(tgt, 'name', None)!r}, not at "
                            f"{armature.name!r}")
        if obj not in out:
            out.append(obj)
    if not out:
        raise BakeError("no threat to bake")
    return out


def _physics_of(threat_obj: bpy.types.Object) -> ImpactSettings | bool:
    """The threat's own physics settings (the Bake panel's Physics, Tension, Delay, Transition, Reaction
    Library and Impulse Threshold)."""
    pg = threat_obj.anticipation_threat
    if not pg.physics:
        return False
    return ImpactSettings(tension=float(pg.tension), delay_s=float(pg.physics_delay),
                          transition=str(pg.transition), reaction_library=str(pg.reaction_library),
                          impulse_threshold_n_s=float(pg.impulse_threshold))


def bake_all(scene: bpy.types.Scene, armature: bpy.types.Object | None = None,
             threats: Iterable | None = None, physics: bool | ImpactSettings | None = False,
             startle: bool | None = None,
             progress: Callable[[int, int], None] | None = None) -> list[BakeResult]:
    """Bake several threats (Empties or names); by default every threat of ``scene`` (aimed at
    ``armature`` when given), in name order.  ``progress(done, total)`` is called after each threat.
    ``physics``: as :func:`bake_threat`'s for every threat, or None for each threat's own settings.

    Every threat is checked (target, rig, timing) before the first is baked, so a bad one changes
    nothing.  Threats on the same armature each get their own result action from the same source; the
    last one baked is the active action.
    """
    objs = _resolve_threats(scene, armature, threats)
    fps = scene_fps(scene)
    for obj in objs:
        arm = _check_threat(obj, scene)
        source = _bake_source(arm).action
        pg = obj.anticipation_threat
        use_startle = bool(pg.startle) if startle is None else bool(startle)
        _timing_of(obj, clamp_ttc(pg.ttc)[0], use_startle, fps, *_clip_range(source))
    results: list[BakeResult] = []
    cache: dict[int, Analysis] = {}
    for k, obj in enumerate(objs):
        arm = obj.anticipation_threat.target
        res = bake_threat(obj, scene, physics=_physics_of(obj) if physics is None else physics,
                          startle=startle, analysis=cache.get(arm.as_pointer()))
        cache[arm.as_pointer()] = res.poses.analysis
        results.append(res)
        if progress is not None:
            progress(k + 1, len(objs))
    by_arm: dict[str, list[BakeResult]] = {}
    for r in results:
        by_arm.setdefault(r.armature.name, []).append(r)
    for arm_name, mine in by_arm.items():
        if len(mine) > 1:
            names = ", ".join(r.threat_obj.name for r in mine)
            note = (f"{len(mine)} threats were baked on {arm_name!r} ({names}), each into its own action "
                    f"from {mine[-1].source.name!r}; the active one is {mine[-1].action.name!r}")
            for r in mine:
                r.report["warnings"].append(note)
    return results


# ---------------------------------------------------------------------------------------------------
# New threats (the CLI's --new-threat)
# ---------------------------------------------------------------------------------------------------

def create_threat(arm: bpy.types.Object, scene: bpy.types.Scene, *, frame: int, target: str = "head",
                  azimuth_deg: float = 0.0, elevation_deg: float = 0.0, speed: float | None = None,
                  size: float | None = None, ttc: float | None = None, startle: bool = True,
                  name: str = "threat") -> bpy.types.Object:
    """A new threat Empty aimed at ``arm`` as Add Threat makes it (Section III-A), named ``name``
    (``threat``, ``threat.001``, ...) in the "Anticipation Threats" collection.

    ``frame`` is the impact frame; azimuth and elevation (degrees) are relative to the character's
    facing at that frame as read from its source action (0 = from straight in front, +90 = from its
    left); ``speed`` m/s, ``size`` 0..1 (sets radius and mass), ``ttc`` s.  BakeError (nothing
    created) when the frame is outside the clip or the threat cannot be aimed.
    """
    source, slot, _ = _bake_source(arm)
    first, last = _clip_range(source)
    if not first <= frame <= last:
        raise BakeError(f"frame={frame} is outside the clip {source.name!r} of {arm.name!r} "
                        f"(frames {first:g}-{last:g})")
    ad = arm.animation_data
    before = (ad.action if ad is not None else None, slot_identifier(arm))
    cur = (scene.frame_current, scene.frame_subframe)
    collection = collection_state(scene)
    assign(arm, source, slot)  # aim relative to the user's motion, not a previous bake
    obj = bpy.data.objects.new(name, None)
    obj.empty_display_type = "SPHERE"
    threat_collection(scene).objects.link(obj)
    try:
        pg = obj.anticipation_threat
        pg.target = arm
        if size is not None:
            pg.size = float(size)
        pg.speed = core_threat.DEFAULT_SPEED if speed is None else float(speed)
        pg.ttc = core_threat.DEFAULT_TTC if ttc is None else float(ttc)
        pg.startle = bool(startle)
        pg.target_region = target
        pg.impact_frame = int(frame)
        pg.azimuth, pg.elevation = math.radians(azimuth_deg), math.radians(elevation_deg)
        pg.is_threat = True  # last, so that the update callbacks do not re-aim on every assignment
        pg.status = aim_object(obj, scene)
    except (ThreatError, ValueError, TypeError) as exc:
        discard_new_threat(obj, scene, collection)
        raise BakeError(f"cannot aim the new threat: {exc}") from None
    finally:
        assign(arm, *before)
        scene.frame_set(cur[0], subframe=cur[1])
    return obj


def collection_state(scene: bpy.types.Scene) -> tuple[bpy.types.Collection | None, bool]:
    """The threats' collection before a new threat is made, and whether ``scene`` shows it."""
    coll = bpy.data.collections.get(COLLECTION_NAME)
    return coll, coll is not None and coll in set(scene.collection.children_recursive)


def discard_new_threat(obj: bpy.types.Object, scene: bpy.types.Scene,
                       before: tuple[bpy.types.Collection | None, bool]) -> None:
    """Remove a new threat Empty that could not be aimed, and the collection made or linked for it
    (``before``: :func:`collection_state` before it was made): a refused Add Threat leaves nothing."""
    bpy.data.objects.remove(obj)
    coll = bpy.data.collections.get(COLLECTION_NAME)
    if coll is None:
        return
    if before[0] is None and not coll.objects and not coll.children:
        bpy.data.collections.remove(coll)
    elif not before[1] and scene.collection.children.get(coll.name) == coll:
        scene.collection.children.unlink(coll)


# ---------------------------------------------------------------------------------------------------
# Clear
# ---------------------------------------------------------------------------------------------------

def clear_bake(arm: bpy.types.Object, scene: bpy.types.Scene) -> dict:
    """Undo the bakes on ``arm``: the source action (and slot, fake-user flag) back as the active action,
    every result made from it on ``arm`` removed, with their markers, flight objects and paths (found by
    pointer, so renamed or deleted threats leave nothing behind; the Empties of files baked by earlier
    versions go back to their collision points).  BakeError when there is nothing to clear."""
    if arm is None or arm.type != "ARMATURE":
        raise BakeError(f"{getattr(arm, 'name', None)!r} is not an armature")
    source, slot, fake_user = _bake_source(arm)
    results = results_of(source, arm)
    if not results:
        raise BakeError(f"armature {arm.name!r} has no baked anticipation (from action {source.name!r})")
    if is_previewing(arm):
        end_preview(arm)
    active = arm.animation_data.action if arm.animation_data else None
    if is_bake_result(active):
        assign(arm, source, slot)
    source.use_fake_user = fake_user
    threats = sorted({stored_name(r, RESULT_THREAT) for r in results} - {""})
    names = [r.name for r in results]
    paths = []
    for r in results:
        _remove_result_markers(scene, r)
        obj = result_threat(r)
        if obj is not None:
            _detach_path(obj, scene)  # an earlier version's path on the Empty: back on its collision point
            paths += _remove_flights(obj, [r])
        else:
            paths += _remove_flight(r.get(RESULT_FLIGHT))
            paths += _remove_legacy_paths(str(r.get(RESULT_THREAT, "")), None)
        bpy.data.actions.remove(r)
    scene.frame_set(scene.frame_current, subframe=scene.frame_subframe)
    return {"armature": arm.name, "action": source.name, "removed": names, "threats": threats,
            "paths": paths}


def last_report(action: bpy.types.Action | None) -> dict | None:
    """The report stored on a bake result action (None for any other action)."""
    if not is_bake_result(action) or action.get(REPORT) is None:
        return None
    try:
        return json.loads(str(action[REPORT]))
    except ValueError:
        return None


__all__ = ["BakeError", "BakePlan", "BakeResult", "Written", "apply", "bake_all", "bake_threat", "clear_bake",
           "collection_state", "create_threat", "discard_new_threat", "is_out_of_date", "last_report",
           "marker_frames", "plan", "report", "results_of", "write_path"]
