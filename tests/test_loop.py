"""The animator's loop through the operators, headless: bake, tweak the threat, preview, bake again.

A re-aim after a bake holds on every frame and is what the next bake uses; Preview Pose works on a
baked armature and End Preview gives the bake back; results, markers and flights are found by what they
are, whatever was renamed or deleted since; live preview follows every input the pose depends on;
handlers survive file loads; an operator that refuses leaves the user's data as it was.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import action_keys, import_clip  # noqa: E402
from test_bake import _panel_labels  # noqa: E402
from test_preview import _scene as preview_scene  # noqa: E402
from test_preview import _select  # noqa: E402

from anticipation_addon.adapters import bake as bake_mod  # noqa: E402
from anticipation_addon.adapters.source import SOURCE, is_previewing  # noqa: E402

CLIP = "eyesjapan_fighting-31-syotei-yokoyama"   # 30 fps
FRAME = 221


def _scene(**kw):
    """The clip with a threat made by Add Threat at FRAME; returns (armature, threat)."""
    return preview_scene(CLIP, FRAME, **kw)


def _bake(obj) -> set:
    _select(obj)
    return bpy.ops.anticipation.bake()


def _results() -> list:
    return [a for a in bpy.data.actions if SOURCE in a]


def _location(obj, frame: int) -> np.ndarray:
    bpy.context.scene.frame_set(frame)
    return np.array(obj.matrix_world.translation, float)


def _ours() -> dict[str, list[str]]:
    """Everything a bake leaves in the file: results, paths, flights, markers."""
    return {"results": sorted(a.name for a in _results()),
            "paths": sorted(a.name for a in bpy.data.actions if a.get(bake_mod.PATH_OF) is not None),
            "flights": sorted(o.name for o in bpy.data.objects if bake_mod.FLIGHT_OF in o),
            "markers": sorted(m.name for m in bpy.context.scene.timeline_markers)}


def test_a_reaim_after_a_bake_holds_on_every_frame_and_is_what_the_next_bake_uses(addon):
    arm, thr = _scene()
    scene = bpy.context.scene
    thr.anticipation_threat.physics = False      # the kinematic bake's flight ends on the aimed point
    assert _bake(thr) == {"FINISHED"}
    first = arm.animation_data.action
    assert "The threat changed since this bake: Bake again to use it" not in _panel_labels()

    thr.anticipation_threat.azimuth = math.radians(60.0)        # Keep Aimed re-aims it
    aimed = np.array(thr.matrix_world.translation, float)
    for frame in (FRAME - 20, FRAME - 5, FRAME, FRAME + 10):     # scrubbing keeps the new aim
        np.testing.assert_allclose(_location(thr, frame), aimed, atol=1e-6)
    _select(arm)
    assert "The threat changed since this bake: Bake again to use it" in _panel_labels()
    scene.frame_set(FRAME - 10)
    assert _bake(thr) == {"FINISHED"}
    second = arm.animation_data.action
    assert [a.name for a in _results()] == [second.name] and second != first
    (flight,) = (o for o in bpy.data.objects if bake_mod.FLIGHT_OF in o)
    np.testing.assert_allclose(_location(flight, FRAME), aimed, atol=1e-5)
    keys = action_keys(second, arm)

    # the reference: a threat added with that azimuth from the start, baked on the untouched clip
    _select(arm)
    assert bpy.ops.anticipation.clear_bake() == {"FINISHED"}
    bpy.data.objects.remove(thr)
    scene.frame_set(FRAME)
    _select(arm)
    assert bpy.ops.anticipation.add_threat(azimuth=math.radians(60.0)) == {"FINISHED"}
    fresh = bpy.context.active_object
    fresh.anticipation_threat.physics = False
    np.testing.assert_allclose(np.array(fresh.matrix_world.translation), aimed, atol=1e-6)
    assert _bake(fresh) == {"FINISHED"}
    ref = action_keys(arm.animation_data.action, arm)
    assert keys.keys() == ref.keys()
    for k in ref:
        np.testing.assert_allclose(keys[k], ref[k], atol=1e-5, err_msg=str(k))


def test_two_threats_baked_on_one_armature_both_survive_save_and_reload(addon, tmp_path):
    """The first threat's result is not the action shown after the second bake: it must still be saved."""
    arm = import_clip(CLIP)
    scene = bpy.context.scene
    first = bake_mod.create_threat(arm, scene, frame=FRAME, name="first")
    second = bake_mod.create_threat(arm, scene, frame=FRAME + 300, name="second")
    names = [bake_mod.bake_threat(t, scene).action.name for t in (first, second)]
    assert arm.animation_data.action.name == names[1]
    path = tmp_path / "two.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert sorted(a.name for a in _results()) == sorted(names)
    assert len(_ours()["markers"]) == 10


def test_preview_pose_after_a_bake_previews_the_source_and_end_preview_gives_the_bake_back(addon):
    arm, thr = _scene()
    names = [pb.name for pb in arm.pose.bones]

    def shown() -> np.ndarray:
        buf = np.empty(len(names) * 16, dtype=np.float32)
        arm.pose.bones.foreach_get("matrix", buf)
        return buf

    _select(thr)
    assert bpy.ops.anticipation.preview_pose() == {"FINISHED"}
    before_bake = shown()                                        # the preview of the untouched clip
    assert bpy.ops.anticipation.end_preview() == {"FINISHED"}
    assert _bake(thr) == {"FINISHED"}
    result = arm.animation_data.action
    result_keys = action_keys(result, arm)
    _select(thr)
    assert bpy.ops.anticipation.preview_pose() == {"FINISHED"}
    assert is_previewing(arm) and arm.animation_data.action != result
    np.testing.assert_allclose(shown(), before_bake, atol=1e-5)  # solved from the source, not the bake
    assert bpy.ops.anticipation.end_preview() == {"FINISHED"}
    assert arm.animation_data.action == result and not is_previewing(arm)
    assert action_keys(result, arm).keys() == result_keys.keys()
    for k, v in result_keys.items():
        assert np.array_equal(action_keys(result, arm)[k], v), k


def test_renamed_armature_and_threat_are_still_found_and_a_deleted_threat_leaves_nothing(addon):
    arm, thr = _scene()
    source = arm.animation_data.action
    assert _bake(thr) == {"FINISHED"}
    arm.name = "Hero"
    _select(arm)
    assert bpy.ops.anticipation.clear_bake.poll()
    assert _bake(thr) == {"FINISHED"}
    assert len(_results()) == 1                                  # replaced, not stacked

    thr.name = "Ball"
    assert _bake(thr) == {"FINISHED"}
    ours = _ours()
    assert len(ours["results"]) == 1 and ours["paths"] == ["Ball.path"] and ours["flights"] == ["Ball.flight"]
    assert ours["markers"] and all(m.startswith("Ball:") for m in ours["markers"])
    assert len(ours["markers"]) == len(set(ours["markers"]))

    bpy.data.objects.remove(thr)                                 # the threat is deleted
    _select(arm)
    assert bpy.ops.anticipation.clear_bake() == {"FINISHED"}
    assert _ours() == {"results": [], "paths": [], "flights": [], "markers": []}
    assert arm.animation_data.action == source


def test_a_file_baked_by_the_previous_version_still_clears(addon):
    """The previous version stored names (no pointers) and keyed the threat Empty itself."""
    arm, thr = _scene()
    scene = bpy.context.scene
    collision = np.array(thr.matrix_world.translation, float)
    assert _bake(thr) == {"FINISHED"}
    result = arm.animation_data.action
    flight = result[bake_mod.RESULT_FLIGHT]
    path = flight.animation_data.action
    for key in (bake_mod.SOURCE_ID, bake_mod.RESULT_THREAT_ID, bake_mod.RESULT_ARMATURE_ID,
                bake_mod.RESULT_FLIGHT, bake_mod.RESULT_MARKERS, bake_mod.RESULT_INPUTS):
        del result[key]
    bpy.data.objects.remove(flight)
    path[bake_mod.PATH_OF] = thr.name
    path[bake_mod.PATH_LOCATION] = list(collision)
    path[bake_mod.PATH_PREVIOUS] = ""
    from anticipation_addon import compat

    compat.assign_action(thr, path, path.slots[0] if compat.HAS_SLOTTED_ACTIONS else None)
    scene.frame_set(FRAME - 10)
    assert np.abs(np.array(thr.matrix_world.translation) - collision).max() > 1.0  # flying its path
    _select(arm)
    assert bpy.ops.anticipation.clear_bake() == {"FINISHED"}
    assert _ours() == {"results": [], "paths": [], "flights": [], "markers": []}
    assert thr.animation_data.action is None
    np.testing.assert_allclose(_location(thr, FRAME - 10), collision, atol=1e-5)


# ------------------------------------------------------------------------------------------------------------
# Live preview


@pytest.fixture
def live(addon, monkeypatch):
    from anticipation_addon.adapters import preview

    monkeypatch.setattr(preview, "LIVE_IN_BACKGROUND", True)
    yield preview
    bpy.context.scene.anticipation_live = False


def _pose(arm) -> np.ndarray:
    """Blender's evaluated pose-bone matrices of ``arm``."""
    bpy.context.view_layer.update()
    buf = np.empty(len(arm.pose.bones) * 16, dtype=np.float32)
    arm.pose.bones.foreach_get("matrix", buf)
    return buf.reshape(-1, 4, 4).astype(float)


def _fresh_preview(arm, thr) -> np.ndarray:
    """What Preview Pose shows for the threat as it is now (the reference for a live update)."""
    _select(thr)
    assert bpy.ops.anticipation.preview_pose() == {"FINISHED"}
    return _pose(arm)


@pytest.mark.parametrize("name,value", [("speed", 5.0), ("brace_offset", 0.3), ("size", 0.9),
                                        ("preset", "medicine_ball"), ("target_region", "chest")])
def test_live_preview_follows_every_input_the_pose_depends_on(live, name, value):
    arm, thr = _scene()
    pg = thr.anticipation_threat
    pg.keep_aimed = False                     # the Empty stays put: only the parameter changes
    shown_before = _fresh_preview(arm, thr)
    bpy.context.scene.anticipation_live = True
    setattr(pg, name, value)
    live_shown = _pose(arm)                   # the depsgraph handler ran on this evaluation
    reference = _fresh_preview(arm, thr)
    assert np.abs(reference - shown_before).max() > 1e-3, "this input does not change the pose"
    np.testing.assert_allclose(live_shown, reference, atol=1e-4)


def test_live_updates_skip_reading_an_untouched_action_and_read_an_edited_one(live, monkeypatch):
    from anticipation_addon import compat
    from anticipation_addon.adapters import analysis

    arm, thr = _scene()
    _fresh_preview(arm, thr)
    bpy.context.scene.anticipation_live = True
    reads, inside = [], []                    # the clip's reads made by live updates (not by the aim)
    real_read, real_live = analysis._sampled, live.live_update

    def live_update(*a, **k):
        inside.append(1)
        try:
            return real_live(*a, **k)
        finally:
            inside.pop()

    monkeypatch.setattr(live, "live_update", live_update)
    monkeypatch.setattr(analysis, "_sampled", lambda *a, **k: (reads.append(1) if inside else None)
                        or real_read(*a, **k))
    for az in (10.0, 20.0, 30.0):             # a drag: the clip is not read again
        thr.anticipation_threat.azimuth = math.radians(az)
        _pose(arm)
    assert live.last_solve(arm)["error"] == "" and not reads

    source = arm[live.PREVIEW_OF]             # the user's action, under the preview
    curve = next(fc for fc in compat.fcurves_of(source, arm) if "rotation" in fc.data_path)
    for kp in curve.keyframe_points:          # the user edits the motion while previewing
        kp.co[1] += 0.3
    thr.anticipation_threat.azimuth = math.radians(35.0)
    live_shown = _pose(arm)
    assert reads                              # the edit was seen
    reference = _fresh_preview(arm, thr)
    np.testing.assert_allclose(live_shown, reference, atol=1e-4)


# ------------------------------------------------------------------------------------------------------------
# Handlers across file loads


def _our_handlers() -> dict[str, int]:
    """How many of the add-on's functions each handler list holds."""
    out = {}
    for name in ("depsgraph_update_post", "load_pre", "undo_post", "redo_post"):
        fns = getattr(bpy.app.handlers, name)
        out[name] = sum(1 for h in fns if getattr(h, "__module__", "").startswith("anticipation_addon"))
    return out


def test_handlers_survive_three_file_loads_once_each_and_live_preview_still_follows(live, tmp_path):
    arm, thr = _scene()
    _fresh_preview(arm, thr)
    bpy.context.scene.anticipation_live = True
    counts = _our_handlers()
    assert counts == {"depsgraph_update_post": 2, "load_pre": 2, "undo_post": 1, "redo_post": 1}
    paths = []
    for k in range(3):
        thr.anticipation_threat.azimuth = math.radians(10.0 * k)
        paths.append(str(tmp_path / f"loop{k}.blend"))
        bpy.ops.wm.save_as_mainfile(filepath=paths[-1], copy=True)
    for k, path in enumerate(paths):
        bpy.ops.wm.open_mainfile(filepath=path)
        assert _our_handlers() == counts
        scene = bpy.context.scene
        assert scene.anticipation_live
        arm = next(o for o in scene.objects if o.type == "ARMATURE")
        thr = next(o for o in scene.objects if o.anticipation_threat.is_threat)
        thr.anticipation_threat.speed = 8.0 + 4.0 * k          # live preview follows in the loaded file
        live_shown = _pose(arm)
        assert live.last_solve(arm)["error"] == ""
        np.testing.assert_allclose(live_shown, _fresh_preview(arm, thr), atol=1e-4)


# ------------------------------------------------------------------------------------------------------------
# Undo: one step per operator in the UI; headless, what can be checked


def test_every_operator_is_one_undo_step_with_a_poll(addon):
    from anticipation_addon import operators

    assert operators.CLASSES
    for cls in operators.CLASSES:
        assert {"REGISTER", "UNDO"} <= set(cls.bl_options), cls.__name__
        assert "poll" in vars(cls), cls.__name__              # its own poll, not the default
        assert not {"invoke", "modal"} & set(vars(cls)), cls.__name__   # all changes happen in execute


def _user_data() -> str:
    """A hash of what the user has: actions (keys, flags, properties), objects (transforms, poses,
    animation, properties, threat settings), collections, markers and the current frame."""
    import hashlib

    from test_preview import _all_fcurves

    def props(idb) -> str:   # the add-on's registered groups are read through RNA below (4.2 lists them
        return repr(sorted((k, v.name if isinstance(v, bpy.types.ID) else repr(v))   # once read)
                           for k, v in idb.items() if k not in ("anticipation_rig", "anticipation_threat")))

    h = hashlib.sha256()
    for a in sorted(bpy.data.actions, key=lambda a: a.name):
        h.update(f"{a.name}{a.use_fake_user}{props(a)}".encode())
        for fc in _all_fcurves(a):
            co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
            fc.keyframe_points.foreach_get("co", co)
            h.update(f"{fc.data_path}{fc.array_index}".encode() + co.tobytes())
    for o in sorted(bpy.data.objects, key=lambda o: o.name):
        ad = o.animation_data
        h.update(f"{o.name}{o.type}{list(map(tuple, o.matrix_basis))}{props(o)}"
                 f"{ad.action.name if ad and ad.action else None}".encode())
        if o.type == "ARMATURE":
            h.update(repr([tuple(map(tuple, pb.matrix_basis)) for pb in o.pose.bones]).encode())
            rig = o.anticipation_rig
            h.update(repr([rig.character_height, rig.total_mass, rig.mapped,
                           [(r.role, r.bone, r.extra) for r in rig.roles]]).encode())
        pg = o.anticipation_threat
        keys = [k for k in pg.bl_rna.properties.keys() if k not in ("rna_type", "target")]
        h.update(repr([getattr(pg, k) for k in keys]).encode())
    h.update(repr(sorted(c.name for c in bpy.data.collections)).encode())
    scene = bpy.context.scene
    h.update(repr(sorted((m.name, m.frame) for m in scene.timeline_markers)).encode())
    h.update(f"{scene.frame_current}".encode())
    return h.hexdigest()


def _refuses(op, match: str) -> None:
    """``op`` reports an error with ``match`` in it and the user's data is as it was."""
    before = _user_data()
    with pytest.raises(RuntimeError, match=match):
        op()
    assert _user_data() == before


def test_each_operator_that_refuses_leaves_the_users_data_as_it_was(addon):
    arm = import_clip(CLIP)
    scene = bpy.context.scene
    scene.frame_set(FRAME)
    _select(arm)                                               # Add Threat on an armature without motion:
    action = arm.animation_data.action                         # no threat and no threats' collection left
    arm.animation_data.action = None
    _refuses(bpy.ops.anticipation.add_threat, "no action")
    arm.animation_data.action = action
    assert bpy.ops.anticipation.add_threat() == {"FINISHED"}
    thr = bpy.context.active_object

    thr.anticipation_threat.impact_frame = 2                   # too early for the recognition time
    _select(thr)
    _refuses(bpy.ops.anticipation.bake, "Bake Anticipation")
    thr.anticipation_threat.impact_frame = FRAME

    thr.anticipation_threat.speed = 0.0
    _refuses(bpy.ops.anticipation.preview_pose, "speed 0")
    thr.anticipation_threat.speed = 25.0

    assert bpy.ops.anticipation.preview_pose() == {"FINISHED"}
    bpy.data.actions.remove(arm["anticipation_preview_of"])   # deleted while previewing
    _refuses(bpy.ops.anticipation.end_preview, "deleted while previewing")

    _select(thr)
    scene.collection.objects.unlink(arm)                       # the target is taken out of the scene
    _refuses(bpy.ops.anticipation.aim_threat, "not in scene")
    scene.collection.objects.link(arm)

    stick = bpy.data.objects.new("stick", bpy.data.armatures.new("stick"))
    scene.collection.objects.link(stick)
    _select(stick)
    bpy.ops.object.mode_set(mode="EDIT")
    stick.data.edit_bones.new("only").tail = (0.0, 0.0, 1.0)
    bpy.ops.object.mode_set(mode="OBJECT")
    _refuses(bpy.ops.anticipation.map_rig, "stick")            # one bone: no humanoid to map

    _select(arm)
    assert bpy.ops.anticipation.map_rig() == {"FINISHED"}
    arm.anticipation_rig.roles[0].bone = "no such bone"
    _refuses(bpy.ops.anticipation.check_rig, "no such bone")


def test_the_bake_operator_simulates_the_impact_when_the_threat_asks_for_physics(addon):
    """The Bake panel's Physics, Tension and Delay are the threat's own: Bake simulates the impact then,
    marks the contact and the release, and the report says which body part the ball hit."""
    arm, thr = _scene()
    pg = thr.anticipation_threat
    pg.physics, pg.tension, pg.physics_delay = True, 0.8, 0.05
    assert _bake(thr) == {"FINISHED"}
    rep = bake_mod.last_report(arm.animation_data.action)
    assert rep["physics"] is True and rep["impact"]["tension"] == pytest.approx(0.8)
    names = {m.name for m in bpy.context.scene.timeline_markers}
    assert rep["impact"]["first_touched"] in {"elbow_l", "elbow_r", "wrist_l", "wrist_r"}, rep["impact"]
    assert {f"{thr.name}:contact", f"{thr.name}:release"} <= names
    assert rep["frames"]["contact"] <= rep["frames"]["release"] < rep["frames"]["return"]
    pg.physics = False
    assert _bake(thr) == {"FINISHED"}
    assert bake_mod.last_report(arm.animation_data.action)["physics"] is False
    left = {m.name for m in bpy.context.scene.timeline_markers}
    assert not {f"{thr.name}:contact", f"{thr.name}:release"} & left
