"""Rig analysis of an armature's motion: role map, scale, COM, planted feet and support margins.

What ``python -m anticipation_addon rig`` prints and ``make demo`` shows (Sections III-B and IV).
"""

from __future__ import annotations

import dataclasses
from contextlib import contextmanager
from dataclasses import dataclass

import bpy
import numpy as np

from ..core.caches import remember
from ..core.fk import ClipWorld
from ..core.rig import RigModel, Support
from ..core.roles import LABELS, ROLES, RoleMap
from ..core.skeleton import Skeleton, contents_key
from .action_io import SampledChannels
from .armature import skeleton_from_armature
from .rig import (
    ActionData,
    RigError,
    action_data,
    missing_channels_warning,
    require_armature,
    rig_model,
    rig_settings,
    role_map_for,
    sample_action,
    scene_fps,
)


@dataclass
class Analysis:
    """An armature's motion read and measured: what every later stage starts from."""

    obj: bpy.types.Object
    model: RigModel
    data: ActionData
    world: ClipWorld       # (F, B, 4, 4) world matrices, computed where first read
    support: Support
    warnings: list[str]

    @property
    def fps(self) -> float:
        return self.data.fps


def analyse(obj: bpy.types.Object, scene: bpy.types.Scene, frames: np.ndarray | None = None,
            action: bpy.types.Action | None = None, unkeyed: str | None = None) -> Analysis:
    """Map, read and measure ``obj``'s ``action`` (default: its active action; every frame by default).

    ``unkeyed``: see :func:`.rig.read_action`.  RigError on bad input.
    """
    skel, role_map, action, sampled = _sample(obj, frames, action, unkeyed)
    return _measure(obj, skel, role_map, action_data(action, sampled, skel, scene))


def _sample(obj: bpy.types.Object, frames: np.ndarray | None, action: bpy.types.Action | None,
            unkeyed: str | None) -> tuple[Skeleton, RoleMap, bpy.types.Action, SampledChannels]:
    """The skeleton, role map, action and its sampled channels :func:`analyse` starts from."""
    require_armature(obj)
    skel = skeleton_from_armature(obj)
    role_map = role_map_for(obj, skel=skel)  # fails early with the missing roles
    action, sampled = sample_action(obj, frames, action, unkeyed, skel)
    if len(sampled.frames) == 0:
        raise RigError(f"the action {action.name!r} of {obj.name!r} has no frames")
    return skel, role_map, action, sampled


def _measure(obj: bpy.types.Object, skel: Skeleton, role_map: RoleMap, data: ActionData) -> Analysis:
    """World matrices, rig model and support of the channels read (Sections III-B and IV)."""
    world = ClipWorld(skel, data.pose)   # computed where read: a bake reads a window and the feet
    step = max(1, len(world) // 60)
    model = rig_model(obj, reference=world[::step], skel=skel, role_map=role_map)
    support = model.support(world, data.fps)
    warnings = []
    w = missing_channels_warning(data.missing, model.role_map)
    if w:
        warnings.append(w)
    return Analysis(obj=obj, model=model, data=data, world=world, support=support, warnings=warnings)


@dataclass
class _Reading:
    """What an :class:`Analysis` in :data:`_SOURCES` was computed from."""

    pointers: tuple[int, int]   # the armature's and the action's, at the time
    skel: Skeleton
    role_map: RoleMap
    settings: tuple[float, float]
    fps: float
    sampled: SampledChannels
    analysis: Analysis


#: (armature, action) ``session_uid`` -> the last :func:`analyse_reusing` of that action on that armature.
#: Session ids are never reused within a Blender session (a pointer can be, after a file load); an entry
#: also needs the same pointers, so a stale Python reference to freed data is never touched.
_SOURCES: dict[tuple[int, int], _Reading] = {}
_SOURCES_MAX = 4


def analyse_reusing(obj: bpy.types.Object, scene: bpy.types.Scene, action: bpy.types.Action | None = None,
                    unkeyed: str | None = None) -> tuple[Analysis, bool]:
    """(:func:`analyse` of ``obj``'s whole ``action``, whether it was reused): the bake's read.

    The action is read every time (:func:`.action_io.read_pose_channels`, every channel of every bone on
    every frame); the world matrices, rig model and support (most of :func:`analyse`'s time) are reused
    from the last call for the same armature and action when everything they are computed from is
    unchanged: the channels read (so an edited key value, an added or removed key, a changed frame
    range or interpolation between keys all count), the unkeyed channels, the skeleton (rest pose,
    rotation modes, object transform), the role map, the character height and mass, and the frame rate.
    A different action is another entry.  RigError on bad input, as :func:`analyse`.
    """
    skel, role_map, action, sampled = _sample(obj, None, action, unkeyed)
    settings, fps = rig_settings(obj), scene_fps(scene)
    key = (obj.session_uid, action.session_uid)
    pointers = (obj.as_pointer(), action.as_pointer())
    hit = _SOURCES.get(key)
    if (hit is not None and hit.pointers == pointers and hit.settings == settings and hit.fps == fps
            and hit.role_map == role_map and contents_key(hit.skel) == contents_key(skel)
            and hit.sampled.same(sampled)):
        # The same data, seen through this call's Python objects (an undo or a file load makes new ones).
        data = dataclasses.replace(hit.analysis.data, action=action)
        return dataclasses.replace(hit.analysis, obj=obj, data=data), True
    analysis = _measure(obj, skel, role_map, action_data(action, sampled, skel, scene))
    remember(_SOURCES, key, _Reading(pointers=pointers, skel=skel, role_map=role_map, settings=settings,
                                     fps=fps, sampled=sampled, analysis=analysis), _SOURCES_MAX)
    return analysis, False


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) index pairs (end exclusive) of the True runs of ``mask``."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(int)))
    return list(zip(d[::2].tolist(), d[1::2].tolist(), strict=True))


def analyze(obj: bpy.types.Object, scene: bpy.types.Scene) -> dict:
    """A JSON-ready report of :func:`analyse`: roles, scale, COM margin statistics, planted feet."""
    a = analyse(obj, scene)
    model, sup, frames = a.model, a.support, a.data.frames
    margin = sup.margin_m
    ok = np.isfinite(margin)
    com_m = (sup.com - np.array([0.0, 0.0, sup.ground])) * model.metres_per_unit  # heights above the floor
    planted = {}
    for s, mask in sup.planted.items():
        runs = _runs(mask)
        planted[s] = {
            "fraction": float(np.mean(mask)),
            "phases": [[float(frames[i]), float(frames[j - 1])] for i, j in runs],
        }
    both = sup.planted["l"] & sup.planted["r"]
    return {
        "armature": obj.name,
        "action": a.data.action.name,
        "fps": a.fps,
        "frames": [float(frames[0]), float(frames[-1])],
        "roles": {r: model.role_map[r] for r in ROLES if r in model.role_map},
        "metres_per_unit": model.metres_per_unit,
        "character_height_m": model.height_m,
        "total_mass_kg": model.total_mass,
        "ground_m": sup.ground * model.metres_per_unit,
        "com_height_m": {"min": float(com_m[:, 2].min()), "mean": float(com_m[:, 2].mean()),
                         "max": float(com_m[:, 2].max())},
        "support_margin_m": {
            "min": float(np.min(margin[ok])) if ok.any() else None,
            "median": float(np.median(margin[ok])) if ok.any() else None,
            "max": float(np.max(margin[ok])) if ok.any() else None,
            "inside_fraction": float(np.mean(margin[ok] > 0)) if ok.any() else 0.0,
            "frames_without_support": int(np.sum(~ok)),
        },
        "planted": planted,
        "double_support_fraction": float(np.mean(both)),
        "warnings": a.warnings,
    }


def format_report(report: dict) -> str:
    """The human-readable form of :func:`analyze`'s report."""
    lines = [f"armature {report['armature']!r}, action {report['action']!r}, "
             f"frames {report['frames'][0]:g}-{report['frames'][1]:g} at {report['fps']:.6g} fps",
             "role map:"]
    for role, bones in report["roles"].items():
        extra = f"  (+ {', '.join(bones[1:])})" if len(bones) > 1 else ""
        lines.append(f"  {LABELS[role]:<11} {bones[0]}{extra}")
    lines.append(f"scale: 1 unit = {report['metres_per_unit']:.6g} m (character height "
                 f"{report['character_height_m']:.3g} m), mass {report['total_mass_kg']:g} kg")
    c, m = report["com_height_m"], report["support_margin_m"]
    lines.append(f"COM height above the floor: min {c['min']:.3f} m, mean {c['mean']:.3f} m, "
                 f"max {c['max']:.3f} m")
    if m["min"] is not None:
        lines.append(f"COM support margin: min {m['min'] * 100:+.1f} cm, median {m['median'] * 100:+.1f} cm, "
                     f"max {m['max'] * 100:+.1f} cm; inside on {m['inside_fraction'] * 100:.0f}% of the "
                     f"supported frames; {m['frames_without_support']} frames with no foot planted")
    for s, name in (("l", "left"), ("r", "right")):
        p = report["planted"][s]
        phases = ", ".join(f"{a:g}-{b:g}" for a, b in p["phases"][:8])
        more = f" (+{len(p['phases']) - 8} more)" if len(p["phases"]) > 8 else ""
        lines.append(f"{name} foot planted {p['fraction'] * 100:.0f}% of frames: {phases}{more}")
    lines.append(f"both feet planted on {report['double_support_fraction'] * 100:.0f}% of frames")
    return "\n".join(lines)


_CACHE: dict[tuple, Analysis] = {}


def _signature(obj: bpy.types.Object, scene: bpy.types.Scene) -> tuple:
    """A cheap fingerprint of what :func:`analyse` reads: the object, its action, its keys and rig settings.

    Keys are summarised by each F-Curve's key count and first/last key; an edit that changes only an
    inner key's value is not seen (call :func:`clear_cache` after such edits).
    """
    from .action_io import action_fcurves

    ad = obj.animation_data
    action = ad.action if ad else None
    keys: tuple = ()
    if action is not None:
        parts = []
        for fc in action_fcurves(action, obj):
            kp = fc.keyframe_points
            n = len(kp)
            ends = (tuple(kp[0].co), tuple(kp[-1].co)) if n else ()
            parts.append((fc.data_path, fc.array_index, n, ends))
        keys = tuple(parts)
    props = getattr(obj, "anticipation_rig", None)
    rig = ()
    if props is not None:
        rig = (props.character_height, props.total_mass, props.mapped,
               tuple((r.role, r.bone, r.extra) for r in props.roles))
    matrix = tuple(np.array(obj.matrix_world, float).ravel().round(9))
    return (obj.as_pointer(), obj.name, action.as_pointer() if action else 0, keys, rig, matrix,
            scene.render.fps, scene.render.fps_base)


#: armature pointer -> the analysis :func:`using` holds for it (a caller that has just read it).
_IN_USE: dict[int, Analysis] = {}


@contextmanager
def using(analysis: Analysis):
    """Within, :func:`cached_analysis` of ``analysis.obj`` is ``analysis``: a caller that has just read
    the armature's motion (the bake, whose checks ask the threat layer's hooks for the rig's scale and
    floor) gives them that reading instead of a fingerprint of every F-Curve per question."""
    key = analysis.obj.as_pointer()
    before = _IN_USE.get(key)
    _IN_USE[key] = analysis
    try:
        yield analysis
    finally:
        if before is None:
            _IN_USE.pop(key, None)
        else:
            _IN_USE[key] = before


def cached_analysis(obj: bpy.types.Object, scene: bpy.types.Scene) -> Analysis:
    """:func:`analyse` of ``obj``, reused while its action, rig settings and transform are unchanged
    (or the analysis :func:`using` holds for it)."""
    from .preview import analysis_for, is_previewing  # here: the preview module imports this one

    held = _IN_USE.get(obj.as_pointer())
    if held is not None and held.obj == obj:
        return held
    if is_previewing(obj):  # the active action is a pose preview: read the user's own action
        return analysis_for(obj, scene)
    source = _bake_source(obj)  # the active action is a bake result: read the motion it was baked from
    key = _signature(obj, scene) + (source.as_pointer() if source is not None else 0,)
    hit = _CACHE.get(key)
    if hit is None:
        if len(_CACHE) > 8:
            _CACHE.clear()
        hit = _CACHE[key] = analyse(obj, scene, action=source)
    return hit


def _bake_source(obj: bpy.types.Object) -> bpy.types.Action | None:
    """The source action of ``obj``'s active action when that is a bake result (adapters.bake), else None."""
    ad = obj.animation_data
    action = ad.action if ad else None
    name = action.get("anticipation_source") if action is not None else None
    return bpy.data.actions.get(str(name)) if name else None


def clear_cache() -> None:
    """Forget every cached analysis (:func:`cached_analysis` and :func:`analyse_reusing`)."""
    _CACHE.clear()
    _SOURCES.clear()


@bpy.app.handlers.persistent
def _on_load_pre(*_args) -> None:
    """A file is about to load: nothing cached from this one may be used with the next."""
    clear_cache()


def register_handlers() -> None:
    """Clear the caches before every file load (``load_pre``)."""
    if _on_load_pre not in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.append(_on_load_pre)


def unregister_handlers() -> None:
    """Remove the handler (and copies left by an earlier load of this module); clear the caches."""
    for h in list(bpy.app.handlers.load_pre):
        if h is _on_load_pre or (getattr(h, "__name__", "") == _on_load_pre.__name__
                                 and getattr(h, "__module__", "") == __name__):
            bpy.app.handlers.load_pre.remove(h)
    clear_cache()
