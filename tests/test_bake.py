"""The non-destructive bake (Sections V-A and V-B) on real clips, with Blender's own evaluation.

A new action ``<original>.<threat>`` becomes the active one, the original keeps its keys byte for byte
(and a fake user), markers sit on the Timing's frames, the pose is back on the mocap at the return, the
key poses are keyed exactly, the threat Empty flies its ballistic path through the collision point,
re-baking replaces instead of stacking, Clear Bake and undo give the scene back.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import action_keys, import_clip  # noqa: E402

from anticipation_addon import compat  # noqa: E402
from anticipation_addon.adapters.action_io import read_pose_channels  # noqa: E402
from anticipation_addon.adapters.bake import (  # noqa: E402
    PHASES,
    SOURCE,
    BakeError,
    bake_all,
    bake_threat,
    clear_bake,
    create_threat,
)
from anticipation_addon.core.threat import GRAVITY_VECTOR  # noqa: E402
from anticipation_addon.core.timing import timing  # noqa: E402

CMU = "cmu_131_01_start_walk_stop_3dsmax"      # 120 fps, CMU units
EYES = "eyesjapan_fighting-01-provocation-takiguchi"  # 30 fps, inches
POSE_TOL = 1e-5   # of the character's height




def _assert_same_keys(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def _evaluate(obj, frames) -> np.ndarray:
    """(F, B, 4, 4) Blender's evaluated ``PoseBone.matrix`` of every bone on ``frames``."""
    scene = bpy.context.scene
    cur = scene.frame_current
    bones = obj.pose.bones
    buf = np.empty(len(bones) * 16, dtype=np.float32)
    out = np.empty((len(frames), len(bones), 4, 4))
    for k, f in enumerate(frames):
        scene.frame_set(int(f))
        bones.foreach_get("matrix", buf)
        out[k] = buf.reshape(-1, 4, 4).transpose(0, 2, 1)
    scene.frame_set(cur)
    return out


def _height(obj) -> float:
    pts = np.array([b.head_local for b in obj.data.bones] + [b.tail_local for b in obj.data.bones])
    return float(np.ptp(pts[:, 2]))


def _slot_id(obj) -> str:
    ad = obj.animation_data
    return ad.action_slot.identifier if compat.HAS_SLOTTED_ACTIONS and ad.action_slot else ""


def _world_location(obj, frame: int) -> np.ndarray:
    scene = bpy.context.scene
    cur = scene.frame_current
    scene.frame_set(frame)
    p = np.array(obj.matrix_world.translation, float)
    scene.frame_set(cur)
    return p


def _markers(scene, name: str) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for m in scene.timeline_markers:
        if m.name.startswith(name + ":"):
            out.setdefault(m.name.split(":", 1)[1], []).append(m.frame)
    return out


def _results() -> list:
    return [a for a in bpy.data.actions if a.get(SOURCE) is not None]


class _Layout:
    """Records what a panel draws; operators and icons must exist as Blender would require."""

    def __init__(self, log: list) -> None:
        self.log = log

    def _icon(self, icon: str) -> None:
        icons = bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items.keys()
        assert icon in icons, icon

    def row(self, **_kw):
        return _Layout(self.log)

    column = box = row

    def operator(self, idname, icon="NONE", **_kw):
        mod, op = idname.split(".")
        getattr(getattr(bpy.ops, mod), op).get_rna_type()    # KeyError if it is not registered
        self._icon(icon)
        self.log.append(("operator", idname))

    def label(self, text="", icon="NONE"):
        self._icon(icon)
        self.log.append(("label", text))

    def prop(self, data, name, **_kw):
        assert name in data.bl_rna.properties, name    # the property exists, as Blender would require
        self.log.append(("prop", name))


def _panel_labels() -> list[str]:
    from types import SimpleNamespace

    from anticipation_addon.panels.bake import ANTICIPATION_PT_bake as P

    log: list = []
    assert P.poll(bpy.context)
    P.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
    assert ("operator", "anticipation.bake") in log and ("operator", "anticipation.clear_bake") in log
    return [e[1] for e in log if e[0] == "label"]


def test_bake_writes_a_new_action_and_leaves_the_original_byte_identical(addon):
    arm = import_clip(CMU)
    scene = bpy.context.scene
    original = arm.animation_data.action
    slot_before = _slot_id(arm)
    keys_before = action_keys(original, arm)
    frames_before = original.frame_range[:]
    fps = scene.render.fps / scene.render.fps_base
    thr = create_threat(arm, scene, frame=95, azimuth_deg=20.0, elevation_deg=5.0, speed=26.0, size=0.5,
                        ttc=0.5, startle=True, name="ball")
    collision = np.array(thr.matrix_world.translation, float)   # the convention: location at impact
    travel = np.array(thr.matrix_world.col[1][:3], float)
    travel /= np.linalg.norm(travel)
    assert not original.use_fake_user

    res = bake_threat(thr, scene)

    # the result: a new action <original>.<threat>, active (with its own slot on 5.0)
    action = arm.animation_data.action
    assert action.name == f"{original.name}.ball" == res.action.name
    assert action != original
    if compat.HAS_SLOTTED_ACTIONS:
        assert arm.animation_data.action_slot is not None
        assert arm.animation_data.action_slot.identifier in {s.identifier for s in action.slots}
    # the original: same keys, byte for byte, same range, kept with a fake user
    _assert_same_keys(keys_before, action_keys(original, arm))
    assert original.frame_range[:] == frames_before and original.use_fake_user
    if compat.HAS_SLOTTED_ACTIONS:
        assert slot_before in {s.identifier for s in original.slots}

    # one key per frame of the clip on every curve, every bone animated
    first, last = int(frames_before[0]), int(frames_before[1])
    curves = compat.fcurves_of(action, arm)
    assert {len(fc.keyframe_points) for fc in curves} == {last - first + 1}
    assert {fc.data_path.split('"')[1] for fc in curves} == {b.name for b in arm.pose.bones}
    # the same channels as the source: no constant scale or non-root location curves the clip never keyed
    result_keys = action_keys(action, arm)
    assert set(result_keys) == set(keys_before)

    # markers on the Timing's frames
    tm = timing(95, fps, 0.5, startle=True, first_frame=first, last_frame=last)
    marks = _markers(scene, "ball")
    assert set(marks) == set(PHASES) and all(len(v) == 1 for v in marks.values())
    assert marks["recognize"][0] == round(tm.recognize) == 35       # 0.5 s at 120 fps before 95
    assert marks["impact"][0] == 95
    assert abs(marks["sustain"][0] - tm.sustain) <= 0.5 and marks["sustain"][0] < 95
    assert abs(marks["startle"][0] - tm.startle) <= 0.5
    assert abs((marks["startle"][0] - marks["recognize"][0]) / fps - 0.150) < 1.0 / fps
    assert marks["return"][0] == math.ceil(tm.ret - 1e-9)
    assert res.report["frames"] == {k: v[0] for k, v in marks.items()}
    # outside the baked window every key is the source's own, byte for byte (frames and values)
    lo, hi = marks["recognize"][0], marks["return"][0]
    for path, co in result_keys.items():
        src, ours = keys_before[path].reshape(-1, 2), co.reshape(-1, 2)
        outside = (src[:, 0] < lo) | (src[:, 0] > hi)
        assert outside.sum() > 100 and np.array_equal(ours[outside], src[outside]), path

    # back on the mocap at the return (and outside the window); clearly not the mocap at the impact
    h = _height(arm)
    mpu = res.poses.analysis.model.metres_per_unit
    check = [marks["recognize"][0] - 1, marks["return"][0], marks["return"][0] + 1, marks["impact"][0]]
    baked = _evaluate(arm, check)
    compat.assign_action(arm, original, original.slots.get(slot_before) if slot_before else None)
    mocap = _evaluate(arm, check)
    compat.assign_action(arm, action, action.slots[0] if compat.HAS_SLOTTED_ACTIONS else None)
    for k in range(3):
        assert np.abs(baked[k, :, :3, 3] - mocap[k, :, :3, 3]).max() / h < POSE_TOL, check[k]
        assert np.abs(baked[k, :, :3, :3] - mocap[k, :, :3, :3]).max() < POSE_TOL, check[k]
    assert np.abs(baked[3, :, :3, 3] - mocap[3, :, :3, 3]).max() * mpu > 0.03   # the anticipation moved

    # the startle and sustained poses are keyed exactly on their frames, typed as key poses
    keyed, _ = read_pose_channels(arm, action, [marks["startle"][0], marks["sustain"][0]])
    for i, pose in enumerate([res.poses.poses.startle, res.poses.poses.sustained.pose]):
        dots = np.abs(np.sum(keyed.rotation[i] * pose.rotation[0], axis=-1))
        assert np.degrees(2 * np.arccos(np.clip(dots, 0, 1))).max() < 0.05
        assert np.abs(keyed.location[i] - pose.location[0]).max() * mpu < 1e-5
    items = bpy.types.Keyframe.bl_rna.properties["type"].enum_items
    kinds = np.empty(last - first + 1, dtype=np.int32)
    curves[0].keyframe_points.foreach_get("type", kinds)
    at = {f: kinds[f - first] for f in (marks["recognize"][0] - 1, marks["startle"][0],
                                        marks["startle"][0] + 1, marks["sustain"][0])}
    assert at[marks["startle"][0]] == at[marks["sustain"][0]] == items["KEYFRAME"].value
    assert at[marks["recognize"][0] - 1] == items["KEYFRAME"].value
    assert at[marks["startle"][0] + 1] == items["BREAKDOWN"].value

    # the flight: at the collision point at the impact, on the ballistic path before and after; the
    # threat Empty itself is not keyed and stays on the collision point
    fl = res.flight
    assert fl.name == "ball.flight" and fl.animation_data.action.name == "ball.path" == res.path_action.name
    assert thr.animation_data is None or thr.animation_data.action is None
    assert np.abs(_world_location(fl, 95) - collision).max() / h < 1e-6
    assert np.abs(_world_location(thr, marks["recognize"][0]) - collision).max() / h < 1e-6
    v = travel * 26.0
    for frame in (marks["recognize"][0], marks["return"][0]):
        s = (frame - 95) / fps                     # seconds after impact (negative before)
        expected_m = collision * mpu + v * s + 0.5 * GRAVITY_VECTOR * s * s
        assert np.abs(_world_location(fl, frame) * mpu - expected_m).max() < 1e-4, frame
    assert np.linalg.norm(_world_location(fl, marks["recognize"][0]) - collision) * mpu == \
        pytest.approx(26.0 * 0.5, rel=0.02)       # seen 13 m away


def test_rebake_replaces_its_result_and_bakes_from_the_source(addon):
    from anticipation_addon.adapters.threat_object import aim_object

    arm = import_clip(CMU)
    scene = bpy.context.scene
    original = arm.animation_data.action
    thr = create_threat(arm, scene, frame=95, startle=False, name="ball")
    first = bake_threat(thr, scene)
    keys_first = action_keys(first.action, arm)
    scene.frame_set(60)                      # anywhere: the path animation moves the Empty
    second = bake_threat(thr, scene)         # the active action is now the first result
    assert second.source == original
    assert [a.name for a in _results()] == [f"{original.name}.ball"]
    assert [a.name for a in bpy.data.actions if a.name.endswith(".path")] == ["ball.path"]
    assert all(len(v) == 1 for v in _markers(scene, "ball").values())
    assert "startle" not in _markers(scene, "ball")
    for k, co in keys_first.items():           # same input, same result: not baked on top of the first
        np.testing.assert_allclose(action_keys(second.action, arm)[k], co, atol=1e-5, err_msg=str(k))

    # re-aimed after the bake (at a frame where the path had moved it): the new aim is baked
    old = _world_location(thr, 95)
    scene.frame_set(60)
    thr.anticipation_threat.keep_aimed = False
    thr.anticipation_threat.azimuth = math.radians(60.0)
    aim_object(thr, scene)
    new = np.array(thr.matrix_world.translation, float)
    mpu = second.poses.analysis.model.metres_per_unit
    assert np.linalg.norm(new - old) * mpu > 0.05
    third = bake_threat(thr, scene)
    assert np.abs(_world_location(thr, 95) - new).max() * mpu < 1e-6
    assert np.abs(third.poses.threat.collision_point - new).max() * mpu < 1e-6
    assert len(_results()) == 1


def test_clear_bake_gives_the_scene_back(addon):
    arm = import_clip(EYES)
    scene = bpy.context.scene
    original = arm.animation_data.action
    slot = _slot_id(arm)
    keys = action_keys(original, arm)
    thr = create_threat(arm, scene, frame=300, name="ball")
    collision = np.array(thr.matrix_world.translation, float)
    bake_threat(thr, scene)
    bake_threat(thr, scene, startle=False)
    bpy.context.view_layer.objects.active = arm
    labels = _panel_labels()
    assert "Impact: frame 300" in labels and "Recognize: frame 285" in labels
    assert not any(t.startswith("Startle") for t in labels)
    out = clear_bake(arm, scene)
    assert "Not baked" in _panel_labels()
    assert out["removed"] == [f"{original.name}.ball"]
    assert arm.animation_data.action == original and _slot_id(arm) == slot
    assert not original.use_fake_user                       # as it was before the bake
    _assert_same_keys(keys, action_keys(original, arm))
    assert not _results() and not _markers(scene, "ball")
    assert thr.animation_data is None or thr.animation_data.action is None
    assert not [a for a in bpy.data.actions if a.name.endswith(".path")]
    assert not [o for o in bpy.data.objects if o.name.endswith(".flight")]
    scene.frame_set(1)
    assert np.abs(np.array(thr.matrix_world.translation) - collision).max() < 1e-5
    with pytest.raises(BakeError, match="no baked anticipation"):
        clear_bake(arm, scene)


def test_operator_bakes_every_threat_of_the_armature_without_ui(addon):
    arm = import_clip(EYES)
    scene = bpy.context.scene
    original = arm.animation_data.action
    for t in (create_threat(arm, scene, frame=300, name="front"),
              create_threat(arm, scene, frame=500, azimuth_deg=90.0, name="left")):
        t.anticipation_threat.physics = False      # the kinematic bake's markers (physics adds two)
    for o in bpy.context.selected_objects:
        o.select_set(False)
    bpy.context.view_layer.objects.active = arm
    assert bpy.ops.anticipation.bake.poll()
    assert bpy.ops.anticipation.bake() == {"FINISHED"}
    names = sorted(a.name for a in _results())
    assert names == [f"{original.name}.front", f"{original.name}.left"]
    assert arm.animation_data.action.name == f"{original.name}.left"     # the last baked is active
    assert set(_markers(scene, "front")) == set(_markers(scene, "left")) == set(PHASES)
    assert _markers(scene, "front")["impact"] == [300] and _markers(scene, "left")["impact"] == [500]
    # a bad threat: an error, and nothing changes
    bad = create_threat(arm, scene, frame=20, name="early")     # 0.63 s after the start, TTC 0.5 s: fine
    bad.anticipation_threat.ttc = 1.0
    before = sorted(a.name for a in bpy.data.actions)
    with pytest.raises(RuntimeError, match=r"leaves only 0\.633 s"):
        bpy.ops.anticipation.bake(threat="early")
    assert sorted(a.name for a in bpy.data.actions) == before and not _markers(scene, "early")
    assert arm.animation_data.action.name == f"{original.name}.left"
    assert bpy.ops.anticipation.clear_bake() == {"FINISHED"}
    assert arm.animation_data.action == original and not _results()


def test_bad_input_changes_nothing(addon):
    arm = import_clip(CMU)
    scene = bpy.context.scene
    original = arm.animation_data.action
    keys = action_keys(original, arm)
    thr = create_threat(arm, scene, frame=40, name="early")
    with pytest.raises(BakeError, match=r"leaves only 0\.325 s after the clip's start .*\(TTC\) is 0\.500 s"):
        bake_threat(thr, scene)
    assert arm.animation_data.action == original and not original.use_fake_user and not _results()
    assert not _markers(scene, "early") and thr.animation_data is None
    _assert_same_keys(keys, action_keys(original, arm))
    with pytest.raises(BakeError, match="outside the clip"):
        create_threat(arm, scene, frame=5000)
    with pytest.raises(BakeError, match="not a threat"):
        bake_all(scene, threats=[arm.name])
    # physics on: the impact is simulated and reported (tests/test_impact.py checks what it does)
    thr.anticipation_threat.impact_frame = 95
    res = bake_threat(thr, scene, physics=True)
    assert res.report["physics"] is True and res.report["impact"]["switch_frame"] <= 95
    assert arm.animation_data.action == res.action


def test_bake_ends_a_pose_preview_first(addon):
    from anticipation_addon.adapters.preview import is_previewing, preview_pose

    arm = import_clip(EYES)
    scene = bpy.context.scene
    original = arm.animation_data.action
    thr = create_threat(arm, scene, frame=300, name="ball")
    preview_pose(thr, scene)
    assert is_previewing(arm) and arm.animation_data.action != original
    res = bake_threat(thr, scene)
    assert not is_previewing(arm) and res.source == original
    assert arm.animation_data.action == res.action
    assert sorted(a.name for a in bpy.data.actions) == sorted([original.name, res.action.name, "ball.path"])
    clear_bake(arm, scene)
    assert arm.animation_data.action == original and not original.use_fake_user


def test_undo_after_the_operator_restores_the_scene(addon):
    """Undo works in background once the undo system is started (``ed.undo_push``) and the operator is
    called with ``undo=True``, as the UI calls it."""
    arm = import_clip(EYES)
    scene = bpy.context.scene
    arm_name, original = arm.name, arm.animation_data.action.name
    create_threat(arm, scene, frame=300, name="ball")
    bpy.context.view_layer.objects.active = arm
    bpy.ops.ed.undo_push(message="before the bake")
    assert bpy.ops.anticipation.bake("EXEC_DEFAULT", True) == {"FINISHED"}
    assert bpy.data.objects[arm_name].animation_data.action.name == f"{original}.ball"
    assert bpy.ops.ed.undo() == {"FINISHED"}
    arm = bpy.data.objects[arm_name]                 # undo reloads the data: fetch again
    assert arm.animation_data.action.name == original
    assert not bpy.data.actions[original].use_fake_user
    assert sorted(a.name for a in bpy.data.actions) == [original]
    assert not _markers(bpy.context.scene, "ball")
    thr = bpy.data.objects["ball"]
    assert thr.animation_data is None or thr.animation_data.action is None
    assert bpy.ops.ed.redo() == {"FINISHED"}
    assert bpy.data.objects[arm_name].animation_data.action.name == f"{original}.ball"


def _aim(thr, scene, azimuth_deg: float) -> None:
    from anticipation_addon.adapters.threat_object import aim_object

    thr.anticipation_threat.keep_aimed = False
    thr.anticipation_threat.azimuth = math.radians(azimuth_deg)
    aim_object(thr, scene)


def _curve(action, obj, path: str, index: int):
    return next(fc for fc in compat.fcurves_of(action, obj)
                if fc.data_path == path and fc.array_index == index)


def test_rebake_reuses_the_read_only_while_the_source_is_unchanged(addon):
    """The bake after Add Threat, and a re-bake after moving the threat, reuse the analysis of the unchanged
    source that aiming read (``read_reused``) and give exactly the keys of a bake that reads it afresh; an
    edited key value, a key added past the end,
    a changed character height or another action assigned are all seen by the next bake."""
    from anticipation_addon.adapters.analysis import clear_cache

    arm = import_clip(CMU)
    scene = bpy.context.scene
    original = arm.animation_data.action
    first_frame, last_frame = (int(f) for f in original.frame_range)
    thr = create_threat(arm, scene, frame=95, startle=False, name="ball")
    assert bake_threat(thr, scene).report["read_reused"] is True      # aiming the new threat read it
    _aim(thr, scene, 40.0)
    warm = bake_threat(thr, scene)
    assert warm.report["read_reused"] is True
    keys_warm = action_keys(warm.action, arm)
    clear_cache()
    cold = bake_threat(thr, scene)
    assert cold.report["read_reused"] is False
    _assert_same_keys(keys_warm, action_keys(cold.action, arm))

    # an inner key of the source edited (outside the window): the next bake reads it
    path = 'pose.bones["Hips"].location'
    frame = 600
    assert not cold.report["window"][0] <= frame <= cold.report["window"][1]
    point = _curve(original, arm, path, 2).keyframe_points[frame - first_frame]
    assert point.co[0] == frame
    point.co[1] += 1.0
    edited = float(point.co[1])
    res = bake_threat(thr, scene)
    baked = _curve(res.action, arm, path, 2).keyframe_points[frame - first_frame]
    assert baked.co[0] == frame and baked.co[1] == pytest.approx(edited, abs=1e-5)
    assert res.report["read_reused"] is False
    assert bake_threat(thr, scene).report["read_reused"] is True     # and nothing changed since

    # a key added past the end: the clip is one frame longer
    _curve(original, arm, path, 2).keyframe_points.insert(last_frame + 1, edited)
    res = bake_threat(thr, scene)
    assert {len(fc.keyframe_points) for fc in compat.fcurves_of(res.action, arm)} == \
        {last_frame - first_frame + 2}
    assert res.report["read_reused"] is False

    # the character's height (its scale) changed
    mpu = res.poses.analysis.model.metres_per_unit
    arm.anticipation_rig.character_height *= 0.9
    res = bake_threat(thr, scene)
    assert res.poses.analysis.model.metres_per_unit == pytest.approx(0.9 * mpu, rel=1e-6)
    assert res.report["read_reused"] is False

    # another action assigned: it is the source now
    other = original.copy()
    other.name = "other"
    compat.assign_action(arm, other)
    res = bake_threat(thr, scene)
    assert res.source == other and res.action.name == "other.ball"
    assert res.report["read_reused"] is False


def test_bake_again_after_undo(addon):
    """Undo reloads the data; a bake afterwards (reusing nothing stale) gives the same keys as before."""
    arm = import_clip(EYES)
    scene = bpy.context.scene
    arm_name = arm.name
    create_threat(arm, scene, frame=300, name="ball")
    bpy.context.view_layer.objects.active = arm
    bpy.ops.ed.undo_push(message="before the bake")
    assert bpy.ops.anticipation.bake("EXEC_DEFAULT", True) == {"FINISHED"}
    arm = bpy.data.objects[arm_name]
    keys = action_keys(arm.animation_data.action, arm)
    assert bpy.ops.ed.undo() == {"FINISHED"}
    arm = bpy.data.objects[arm_name]
    assert arm.animation_data.action.get(SOURCE) is None
    bpy.context.view_layer.objects.active = arm
    assert bpy.ops.anticipation.bake("EXEC_DEFAULT", True) == {"FINISHED"}
    arm = bpy.data.objects[arm_name]
    _assert_same_keys(keys, action_keys(arm.animation_data.action, arm))


def test_loading_a_file_forgets_the_cached_analyses(addon, tmp_path):
    """An analysis kept for re-baking belongs to its file: loading another file (or the same one again)
    clears the cache, so the next bake reads afresh instead of reusing data of the closed file."""
    from anticipation_addon.adapters import analysis

    arm = import_clip(CMU)
    scene = bpy.context.scene
    thr = create_threat(arm, scene, frame=95, startle=False, name="ball")
    bake_threat(thr, scene)
    assert analysis._READINGS, "a bake keeps its analysis for the next one"
    path = tmp_path / "baked.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert not analysis._READINGS
    thr = bpy.data.objects["ball"]
    assert bake_threat(thr, bpy.context.scene).report["read_reused"] is False
