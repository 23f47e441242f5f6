"""The operator rows of the bad-input matrix (issue 13): each case through the operators an animator presses
(Map Rig, Check Map, Add Threat, Aim Threat, Bake, Clear Bake, Preview Pose), headless.

Each row asserts what the user sees (the operator's report: an ERROR report raises ``RuntimeError`` with
its text, WARNING and INFO reports are printed, and a greyed-out button's reason is the poll message)
and that nothing of the user's changed: a hash of the original action (every key, its handles and
interpolation), of the rig (pose bones, bone rest data, constraints, drivers, object transform), of
the user's other objects and of the scene's rigid-body world (settings, collection, cache frames).
Where a case is a documented choice rather than a refusal (a scaled armature, 29.97 fps), the row
asserts that the bake works and is right.  The CLI rows are in ``tests/test_cli_*.py``.
"""

from __future__ import annotations

import hashlib
import math
import re
import tempfile
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import action_keys, chain_armature, import_clip, other_rig_action, reset_blender  # noqa: E402

CLIP = "cmu_02_01_walk"          # 343 frames at 120 fps, CMU units
FRAME = 150


# ---------------------------------------------------------------------------------------------------------
# What must not change
# ---------------------------------------------------------------------------------------------------------

def _h(*parts) -> str:
    m = hashlib.sha256()
    for p in parts:
        m.update(np.asarray(p, dtype=np.float64).tobytes() if not isinstance(p, str) else p.encode())
    return m.hexdigest()


def _action_hash(action, obj) -> str:
    from anticipation_addon import compat

    m = hashlib.sha256(action.name.encode())
    for (path, index), co in sorted(action_keys(action, obj).items()):
        m.update(f"{path}[{index}]".encode() + co.tobytes())
    for fc in compat.fcurves_of(action, obj):
        for name in ("handle_left", "handle_right"):
            v = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
            fc.keyframe_points.foreach_get(name, v)
            m.update(v.tobytes())
        m.update("".join(k.interpolation for k in fc.keyframe_points).encode())
    return m.hexdigest()


def _rig_hash(arm) -> str:
    parts = [arm.name, np.array(arm.matrix_world), arm.parent.name if arm.parent else ""]
    for pb in arm.pose.bones:
        parts += [pb.name, pb.rotation_mode, np.array(pb.location), np.array(pb.rotation_quaternion),
                  np.array(pb.rotation_euler), np.array(pb.scale)]
        parts += [f"{c.type}:{c.name}:{c.influence}" for c in pb.constraints]
    for b in arm.data.bones:
        parts += [b.name, b.parent.name if b.parent else "", np.array(b.head_local), np.array(b.tail_local),
                  np.array(b.matrix_local)]
    ad = arm.animation_data
    if ad is not None:
        parts += [f"{d.data_path}[{d.array_index}]={d.driver.expression}" for d in ad.drivers]
    parts += [f"{c.type}:{c.name}" for c in arm.constraints]
    return _h(*parts)


def _rigid_body_hash(scene) -> str:
    rbw = scene.rigidbody_world
    if rbw is None:
        return "none"
    pc = rbw.point_cache
    coll = rbw.collection
    members = sorted(o.name for o in coll.objects) if coll else []
    return _h(str(rbw.enabled), coll.name if coll else "", *members, str(pc.frame_start), str(pc.frame_end),
              str(pc.is_baked), str(rbw.substeps_per_frame), str(rbw.time_scale))


def state(arm, action, *, with_threats: bool = True) -> dict:
    """Everything of the user's that a row must leave alone (threat Empties only with ``with_threats``;
    the flight objects a bake adds are the bake's own, not the user's)."""
    from anticipation_addon.adapters.bake import FLIGHT_OF
    from anticipation_addon.adapters.threat_object import is_threat

    scene = bpy.context.scene
    others = {o.name: _h(o.type, np.array(o.matrix_world), o.parent.name if o.parent else "")
              for o in bpy.data.objects
              if o != arm and FLIGHT_OF not in o and (with_threats or not is_threat(o))}
    out = {"rig": _rig_hash(arm), "objects": others, "rigid body": _rigid_body_hash(scene)}
    if action is not None:
        out["action"] = _action_hash(action, arm)
    if with_threats:
        out["actions"] = sorted(a.name for a in bpy.data.actions)
        out["assigned"] = arm.animation_data.action.name if arm.animation_data and arm.animation_data.action \
            else None
        out["frame"] = scene.frame_current
    return out


def refused(op, match: str, **kw) -> str:
    """Run ``op`` expecting an ERROR report (or a poll message) matching ``match``; returns its text."""
    with pytest.raises(RuntimeError) as info:
        op(**kw)
    text = str(info.value)
    assert re.search(match, text), text
    assert "context is incorrect" not in text and "Traceback" not in text
    return text


def run(op, capfd, **kw) -> str:
    """Run ``op`` expecting it to finish; returns the reports it printed."""
    capfd.readouterr()
    assert op(**kw) == {"FINISHED"}
    return capfd.readouterr().out


# ---------------------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------------------

@pytest.fixture
def walk(addon):
    """The walk clip imported by Blender's BVH importer, its armature active, on frame FRAME."""
    arm = import_clip(CLIP)
    bpy.context.scene.frame_set(FRAME)
    return arm


def add_threat(arm, frame: int = FRAME, **kw):
    scene = bpy.context.scene
    scene.frame_set(frame)
    bpy.context.view_layer.objects.active = arm
    assert bpy.ops.anticipation.add_threat(**kw) == {"FINISHED"}
    return bpy.context.active_object


def _chain(names, name="Rig"):
    """An armature whose bones form one chain with ``names``, keyed on frames 1 and 40."""
    reset_blender()
    arm = chain_armature(name, list(names), start=(0.0, 0.0, 0.0), step=(0.0, 0.0, 0.2))
    for f in (1, 40):
        for pb in arm.pose.bones:
            pb.keyframe_insert("rotation_quaternion", frame=f)
    return arm


# ---------------------------------------------------------------------------------------------------------
# Rig rows: Map Rig and Check Map
# ---------------------------------------------------------------------------------------------------------

def test_map_rig_with_nothing_active_says_to_select_the_armature(addon):
    reset_blender()
    refused(bpy.ops.anticipation.map_rig, r"Select the character's armature")


def test_map_rig_on_a_mesh_names_it(addon):
    reset_blender()
    bpy.ops.mesh.primitive_cube_add()
    before = _h(np.array(bpy.context.active_object.matrix_world))
    refused(bpy.ops.anticipation.map_rig, r"Cube is not an armature")
    assert _h(np.array(bpy.context.active_object.matrix_world)) == before


def test_check_map_before_map_rig_says_to_map_it(walk):
    refused(bpy.ops.anticipation.check_rig, r"no role map yet: press Map Rig")


@pytest.mark.parametrize("names", [["Bone", "Bone.001", "Bone.002"], ["tail1", "tail2", "tail3", "tail4"]],
                         ids=["unmappable bones", "non-humanoid"])
def test_map_rig_on_a_rig_it_cannot_map_refuses_and_changes_nothing(addon, names):
    arm = _chain(names)
    before = state(arm, arm.animation_data.action)
    refused(bpy.ops.anticipation.map_rig, r"Map Rig: Rig: not a humanoid.*pick the bones by hand in the Rig "
                                          r"panel, then Check Map")
    assert state(arm, arm.animation_data.action) == before
    assert not arm.anticipation_rig.mapped


def test_map_rig_and_check_map_twice_give_the_same_map(walk, capfd):
    arm = walk
    action = arm.animation_data.action
    before = state(arm, action)
    out1 = run(bpy.ops.anticipation.map_rig, capfd)
    roles1 = [(r.role, r.bone, r.extra) for r in arm.anticipation_rig.roles]
    out2 = run(bpy.ops.anticipation.map_rig, capfd)
    assert [(r.role, r.bone, r.extra) for r in arm.anticipation_rig.roles] == roles1
    assert "roles mapped" in out1 and out1 == out2
    for _ in range(2):
        assert "role map is complete" in run(bpy.ops.anticipation.check_rig, capfd)
    assert state(arm, action) == before


def test_check_map_after_a_bad_edit_names_the_role(walk):
    arm = walk
    assert bpy.ops.anticipation.map_rig() == {"FINISHED"}
    item = next(r for r in arm.anticipation_rig.roles if r.role == "head")
    item.bone = "NoSuchBone"
    refused(bpy.ops.anticipation.check_rig, r"Check Map: .*NoSuchBone.*; fix it in the Rig panel")


# ---------------------------------------------------------------------------------------------------------
# No action, NLA, slots, linked data
# ---------------------------------------------------------------------------------------------------------

def test_no_action_refuses_add_threat_and_says_what_to_do(walk):
    arm = walk
    arm.animation_data.action = None
    n = len(bpy.data.objects)
    refused(bpy.ops.anticipation.add_threat, r"has no action: import or assign")
    assert len(bpy.data.objects) == n


def test_an_armature_with_only_nla_strips_is_told_about_the_nla(walk):
    from anticipation_addon.adapters.rig_read import RigError, read_action

    arm = walk
    action = arm.animation_data.action
    track = arm.animation_data.nla_tracks.new()
    track.strips.new(action.name, 1, action)
    arm.animation_data.action = None
    before = state(arm, action)
    with pytest.raises(RigError, match=rf"only NLA strips \('{re.escape(action.name)}'\).*active action"):
        read_action(arm, bpy.context.scene)
    # Add Threat (through the source of the motion) says the same
    refused(bpy.ops.anticipation.add_threat, rf"only NLA strips \('{re.escape(action.name)}'\)")
    assert state(arm, action) == before


def test_an_action_on_another_slot_is_not_read_as_this_armatures_motion(walk):
    arm = walk
    ad = arm.animation_data
    if not hasattr(ad, "action_slot"):
        pytest.skip("action slots are Blender 4.4+")
    action = ad.action
    other = action.slots.new(id_type="OBJECT", name="Other")
    ad.action_slot = other
    before = state(arm, action)
    n = len(bpy.data.objects)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.anticipation.add_threat()
    assert len(bpy.data.objects) == n
    assert re.search(r"uses slot 'OBOther' .* no keys; its keys are on 'OBSlot': choose that slot",
                     str(info.value)), str(info.value)
    assert state(arm, action) == before


def test_map_rig_on_a_linked_armature_says_to_override_it(addon, capfd):
    """A library .blend with the clip, linked into a fresh file: its data cannot be edited."""
    with tempfile.TemporaryDirectory() as tmp:
        lib = Path(tmp) / "lib.blend"
        arm = import_clip(CLIP)
        name = arm.name
        bpy.ops.wm.save_as_mainfile(filepath=str(lib))
        reset_blender()
        with bpy.data.libraries.load(str(lib), link=True) as (src, dst):
            dst.objects = [name]
        linked = dst.objects[0]
        bpy.context.scene.collection.objects.link(linked)
        bpy.context.view_layer.objects.active = linked
        action = linked.animation_data.action
        before = state(linked, action)
        refused(bpy.ops.anticipation.map_rig, r"is linked from the library .*lib\.blend.* library override")
        assert state(linked, action) == before


# ---------------------------------------------------------------------------------------------------------
# Threat rows: the one check Add Threat, Aim Threat, the panel and Bake share
# ---------------------------------------------------------------------------------------------------------

def _bake_refused(thr, match: str) -> str:
    bpy.context.view_layer.objects.active = thr
    return refused(bpy.ops.anticipation.bake, match, threat=thr.name)


def test_add_threat_past_the_end_of_the_action_says_so_and_adds_nothing(walk):
    n = len(bpy.data.objects)
    before = state(walk, walk.animation_data.action)
    bpy.context.scene.frame_set(400)
    refused(bpy.ops.anticipation.add_threat, r"impact frame 400 is outside the action .* \(frames 1-343\)")
    assert len(bpy.data.objects) == n
    bpy.context.scene.frame_set(FRAME)
    assert state(walk, walk.animation_data.action) == before


@pytest.mark.parametrize("frame,ttc", [(20, 0.5), (100, 1.0)], ids=["impact at the clip's start",
                                                                    "TTC longer than the lead time"])
def test_the_lead_time_rule_gives_one_message_to_add_threat_and_bake(walk, capfd, frame, ttc):
    """Add Threat warns and Bake refuses with the same words (the timing's rule, in the shared check)."""
    arm = walk
    capfd.readouterr()
    thr = add_threat(arm, frame)
    thr.anticipation_threat.ttc = ttc
    assert bpy.ops.anticipation.aim_threat() == {"FINISHED"}
    warned = capfd.readouterr().out
    m = re.search(r"Warning: \S+: (the impact at frame .*)", warned)
    assert m, warned
    before = state(arm, arm.animation_data.action)
    text = _bake_refused(thr, r"leaves only")
    assert m.group(1).strip() in text
    assert state(arm, arm.animation_data.action) == before


def test_an_impact_on_the_last_frames_warns_that_the_return_is_cut(walk, capfd):
    from anticipation_addon.adapters.threat_object import check_object

    thr = add_threat(walk, 330)
    c = check_object(thr)
    assert c.ok and any("is cut short at frame 343" in w for w in c.warnings), c.warnings
    thr.anticipation_threat.impact_frame = 343
    c = check_object(thr)
    assert any("ends 0.00 s after the impact" in w for w in c.warnings), c.warnings
    thr.anticipation_threat.impact_frame = 200
    assert not [w for w in check_object(thr).warnings if "cut short" in w]


@pytest.mark.parametrize("case, match", [
    ("search without a library", r"needs a reaction library"),
    ("a library naming no action", r"no action is in the reaction library 'falls'"),
    ("an empty library", r"the reaction library 'falls' is empty"),
    ("a library on another rig", r"the reaction action 'Other.*' \(library 'falls'\) is for another rig"),
])
def test_a_reaction_library_that_cannot_be_used_refuses_the_bake_and_changes_nothing(walk, case, match):
    """Bake with the threat's Transition Search (or Auto with a library) checks the library before
    anything is baked: one line saying what is wrong, and nothing of the user's changed."""
    thr = add_threat(walk)
    pg = thr.anticipation_threat
    assert pg.physics and pg.transition == "return"          # a new threat: physics on, back to the capture
    pg.transition = "search" if case == "search without a library" else "auto"
    pg.reaction_library = "" if case == "search without a library" else "falls"
    if case == "an empty library":
        bpy.data.actions.new("empty fall")["anticipation_reaction"] = "falls"
    elif case == "a library on another rig":
        other_rig_action()["anticipation_reaction"] = "falls"
    before = state(walk, walk.animation_data.action)
    text = _bake_refused(thr, match)
    assert len(text.strip().splitlines()) == 1, text
    assert state(walk, walk.animation_data.action) == before


def _move(obj, point):
    m = obj.matrix_world.copy()
    m.translation = point
    obj.matrix_world = m
    bpy.context.view_layer.update()


def test_distance_zero_is_inside_the_head_and_refused_by_the_panels_check(walk):
    from anticipation_addon.adapters.threat_object import check_object

    thr = add_threat(walk, distance=0.0)
    c = check_object(thr)
    assert not c.ok and "inside the character's head" in c.errors[0]
    before = state(walk, walk.animation_data.action)
    _bake_refused(thr, r"inside the character's head")
    assert state(walk, walk.animation_data.action) == before


def test_a_threat_below_the_floor_is_refused(walk):
    thr = add_threat(walk)
    p = thr.matrix_world.translation.copy()
    p.z = -5.0
    _move(thr, p)
    before = state(walk, walk.animation_data.action)
    _bake_refused(thr, r"below the floor.*move it up")
    assert state(walk, walk.animation_data.action) == before


@pytest.mark.parametrize("how", ["turned around", "from behind through the head"])
def test_a_threat_flying_away_from_the_character_is_refused(walk, how):
    from anticipation_addon.adapters.threat_object import check_object

    thr = add_threat(walk)
    m = np.array(thr.matrix_world)
    if how == "turned around":     # in front, travelling forward: it leaves the character
        m[:3, 0] *= -1.0
        m[:3, 1] *= -1.0
    else:                          # in front, arrow pointing away: it came through the head from behind
        m[:3, :3] = m[:3, :3] @ np.diag([-1.0, -1.0, 1.0])
    from mathutils import Matrix
    thr.matrix_world = Matrix(m.tolist())
    bpy.context.view_layer.update()
    c = check_object(thr)
    assert not c.ok and "flies away from the character" in c.errors[0] and "Aim Threat" in c.errors[0]
    before = state(walk, walk.animation_data.action)
    _bake_refused(thr, r"flies away from the character")
    assert state(walk, walk.animation_data.action) == before
    assert bpy.ops.anticipation.aim_threat() == {"FINISHED"}      # Aim Threat fixes it
    assert check_object(thr).ok


def test_zero_speed_is_refused(walk):
    thr = add_threat(walk)
    thr.anticipation_threat.speed = 0.0
    before = state(walk, walk.animation_data.action)
    _bake_refused(thr, r"speed 0 m/s: a threat must move")
    assert state(walk, walk.animation_data.action) == before


def test_a_huge_speed_stops_at_the_fields_limit_and_bakes(walk, capfd):
    """The speed field cannot go past 100 m/s (a value typed beyond is held there); that bakes."""
    thr = add_threat(walk)
    thr.anticipation_threat.speed = 1000.0
    assert thr.anticipation_threat.speed == pytest.approx(100.0)
    action = walk.animation_data.action
    keys = _action_hash(action, walk)
    _bake_ok(thr, capfd)
    assert _action_hash(action, walk) == keys


def test_a_deleted_target_is_refused_by_aim_and_bake(walk):
    thr = add_threat(walk)
    where = np.array(thr.matrix_world)
    bpy.data.objects.remove(walk)
    bpy.context.view_layer.objects.active = thr
    refused(bpy.ops.anticipation.aim_threat, r"no target armature: pick one")
    _bake_refused(thr, r"no target armature")
    np.testing.assert_array_equal(np.array(thr.matrix_world), where)


# ---------------------------------------------------------------------------------------------------------
# Rows that work: the choice is asserted to be right
# ---------------------------------------------------------------------------------------------------------

def _marker(scene, thr, phase: str) -> int:
    return next(m.frame for m in scene.timeline_markers if m.name == f"{thr.name}:{phase}")


def _bake_ok(thr, capfd) -> str:
    bpy.context.view_layer.objects.active = thr
    return run(bpy.ops.anticipation.bake, capfd, threat=thr.name)


@pytest.mark.parametrize("fps,base", [(24, 1.0), (25, 1.0), (30000, 1001.0), (30, 1.0), (60, 1.0), (120, 1.0),
                                      (120, 1.001)],
                         ids=["24", "25", "29.97", "30", "60", "120", "120/1.001"])
def test_any_frame_rate_bakes_its_recognition_ttc_seconds_before_the_impact(walk, capfd, fps, base):
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = fps, base
    thr = add_threat(walk, 200)
    thr.anticipation_threat.ttc = 0.5
    action = walk.animation_data.action
    keys = _action_hash(action, walk)
    _bake_ok(thr, capfd)
    rate = fps / base
    assert _marker(scene, thr, "impact") == 200
    assert abs(_marker(scene, thr, "recognize") - (200 - 0.5 * rate)) <= 1.0
    assert _action_hash(action, walk) == keys


@pytest.mark.parametrize("how", ["scaled", "rotated", "parented"])
def test_a_transformed_armature_bakes_and_its_threat_is_in_metres(walk, capfd, how):
    arm = walk
    if how == "scaled":
        arm.scale = (2.0, 2.0, 2.0)
    elif how == "rotated":
        arm.rotation_euler = (0.0, 0.0, math.radians(70.0))
    else:
        parent = bpy.data.objects.new("Carrier", None)
        bpy.context.scene.collection.objects.link(parent)
        parent.location = (3.0, -2.0, 0.0)
        arm.parent = parent
    bpy.context.view_layer.update()
    thr = add_threat(arm)
    from anticipation_addon.adapters.threat_object import rig_analysis, target_point

    an = rig_analysis(arm, bpy.context.scene)
    head, _ = target_point(an, FRAME, "head")
    dist = np.linalg.norm(np.array(thr.matrix_world.translation) - head) * an.model.metres_per_unit
    assert dist == pytest.approx(0.25, rel=1e-4)
    action = arm.animation_data.action
    before = state(arm, action, with_threats=False)
    _bake_ok(thr, capfd)
    assert _marker(bpy.context.scene, thr, "impact") == FRAME
    after = state(arm, action, with_threats=False)
    assert after["action"] == before["action"] and after["objects"] == before["objects"]


def test_constraints_and_drivers_on_the_rig_are_kept_by_a_bake(walk, capfd):
    arm = walk
    pb = arm.pose.bones[0]
    pb.constraints.new("LIMIT_ROTATION")
    fc = arm.driver_add("color", 0)
    fc.driver.expression = "frame / 1000"
    thr = add_threat(arm)
    action = arm.animation_data.action
    before = state(arm, action, with_threats=False)
    _bake_ok(thr, capfd)
    after = state(arm, action, with_threats=False)
    assert after["action"] == before["action"]
    assert [c.type for c in arm.pose.bones[0].constraints] == ["LIMIT_ROTATION"]
    assert [d.driver.expression for d in arm.animation_data.drivers] == ["frame / 1000"]


@pytest.mark.parametrize("size", [0.0, 1.0])
def test_size_zero_and_one_bake(walk, capfd, size):
    thr = add_threat(walk)
    thr.anticipation_threat.size = size
    assert bpy.ops.anticipation.aim_threat() == {"FINISHED"}
    action = walk.animation_data.action
    keys = _action_hash(action, walk)
    _bake_ok(thr, capfd)
    assert _action_hash(action, walk) == keys


def test_two_threats_at_the_same_frame_each_get_their_own_result(walk, capfd):
    a = add_threat(walk)
    b = add_threat(walk, azimuth=math.radians(90.0))
    action = walk.animation_data.action
    keys = _action_hash(action, walk)
    _bake_ok(a, capfd)
    _bake_ok(b, capfd)
    scene = bpy.context.scene
    assert _marker(scene, a, "impact") == _marker(scene, b, "impact") == FRAME
    assert _action_hash(action, walk) == keys


def test_a_scene_with_its_own_rigid_body_world_and_baked_cache_keeps_it(walk, capfd):
    scene = bpy.context.scene
    bpy.ops.mesh.primitive_cube_add(location=(5.0, 0.0, 2.0))
    cube = bpy.context.active_object
    bpy.ops.rigidbody.object_add()
    rbw = scene.rigidbody_world
    rbw.point_cache.frame_start, rbw.point_cache.frame_end = 1, 30
    bpy.ops.ptcache.bake_all(bake=True)
    assert rbw.point_cache.is_baked
    thr = add_threat(walk)
    action = walk.animation_data.action
    before = state(walk, action, with_threats=False)
    _bake_ok(thr, capfd)
    after = state(walk, action, with_threats=False)
    assert after["rigid body"] == before["rigid body"] and rbw.point_cache.is_baked
    assert after["objects"][cube.name] == before["objects"][cube.name]
    assert after["action"] == before["action"]


def test_every_operator_twice(walk, capfd):
    """Bake twice keeps one result; Clear Bake twice: the second is greyed out with its reason."""
    thr = add_threat(walk)
    action = walk.animation_data.action
    keys = _action_hash(action, walk)
    for _ in range(2):
        assert bpy.ops.anticipation.aim_threat() == {"FINISHED"}
    for _ in range(2):
        _bake_ok(thr, capfd)
    results = [a for a in bpy.data.actions if a.name.startswith(action.name + ".")]
    assert len(results) == 1, [a.name for a in results]
    assert run(bpy.ops.anticipation.clear_bake, capfd)
    refused(bpy.ops.anticipation.clear_bake, r"has no baked anticipation")
    assert walk.animation_data.action == action and _action_hash(action, walk) == keys


def test_a_file_saved_mid_preview_reloads_and_ends_the_preview(walk, capfd):
    add_threat(walk)
    action = walk.animation_data.action
    name, keys = action.name, _action_hash(action, walk)
    bpy.context.view_layer.objects.active = walk
    run(bpy.ops.anticipation.preview_pose, capfd)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mid.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(path))
        bpy.ops.wm.open_mainfile(filepath=str(path))
        arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
        bpy.context.view_layer.objects.active = arm
        run(bpy.ops.anticipation.end_preview, capfd)
        assert arm.animation_data.action.name == name
        assert _action_hash(arm.animation_data.action, arm) == keys
